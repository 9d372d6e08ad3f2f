"""Moving SUMO agents (vehicles and persons) as oriented boxes with global object ids."""

from __future__ import annotations

from itertools import chain

import numpy as np

from acoid_jax.sim.sensor import CLS

_VCLASS = {
    "truck": "truck",
    "trailer": "truck",
    "delivery": "truck",
    "bus": "bus",
    "coach": "bus",
    "bicycle": "bicycle",
    "moped": "bicycle",
    "motorcycle": "bicycle",
}


class Agents:
    """Moving SUMO agents -> global object ids (in order of first appearance) and boxes."""

    def __init__(self, first_id: int):
        self.first = self.next = first_id
        self.oid: dict[str, int] = {}  # sumo id -> object id
        self.cls: list[int] = []  # per object id - first
        self.size: list[tuple] = []
        self.front: list[bool] = []  # SUMO position is the front bumper (vehicles)
        self.new: list[tuple[int, str, int]] = []
        # The same per-object values as arrays (rows = object id - first), grown once per
        # frame with new agents: rebuilding them from the lists every frame cost more
        # than SUMO's own step late in a crowded run.
        self._cls = np.zeros(0, dtype=np.int64)
        self._size = np.zeros((0, 3))
        self._shift = np.zeros(0)  # centre = position - shift along the heading

    def _register(self, dom, a: str, is_person: bool) -> int:
        if is_person:
            cls = CLS["pedestrian"]
        else:
            cls = CLS[_VCLASS.get(dom.getVehicleClass(a), "car")]
        o = self.next
        self.next += 1
        self.oid[a] = o
        self.cls.append(cls)
        self.size.append((dom.getLength(a), dom.getWidth(a), dom.getHeight(a)))
        self.front.append(not is_person)
        self.new.append((o, a, cls))
        return o

    def _grow(self) -> None:
        old = len(self._cls)
        cls = np.array(self.cls[old:], dtype=np.int64)
        size = np.array(self.size[old:], dtype=np.float64).reshape(-1, 3)
        shift = np.where(np.array(self.front[old:], dtype=bool), size[:, 0] / 2.0, 0.0)
        self._cls = np.concatenate([self._cls, cls])
        self._size = np.concatenate([self._size, size])
        self._shift = np.concatenate([self._shift, shift])

    def boxes(self, ls) -> tuple:
        """Current (sumo ids, oid[M], cls[M], xy[M,2], yaw[M], size[M,3]) of cars and walkers.

        Two libsumo getters per agent (position, angle) are the floor: libsumo's
        subscription results cost more to convert than the direct calls."""
        names, oids, pos, angs = [], [], [], []
        low = getattr(ls, "_libsumo", None)  # the SWIG functions, minus a wrapper call each
        known = self.oid
        for dom, is_person in ((ls.vehicle, False), (ls.person, True)):
            kind = "person" if is_person else "vehicle"
            get_pos = getattr(low, f"{kind}_getPosition", dom.getPosition)
            get_ang = getattr(low, f"{kind}_getAngle", dom.getAngle)
            ids = dom.getIDList()
            n = len(ids)
            p = np.fromiter(chain.from_iterable(map(get_pos, ids)), np.float64, 2 * n)
            p = p.reshape(n, 2)
            off = np.abs(p[:, 0]) > 1e6  # teleporting: not on the network
            if off.any():
                on = np.flatnonzero(~off)
                ids, p = [ids[i] for i in on.tolist()], p[on]
            o = list(map(known.get, ids))
            if None in o:
                o = [
                    self._register(dom, a, is_person) if k is None else k
                    for a, k in zip(ids, o, strict=True)
                ]
            names.extend(ids)
            oids.extend(o)
            pos.append(p)
            angs.append(np.fromiter(map(get_ang, ids), np.float64, len(ids)))
        if len(self._cls) < len(self.cls):
            self._grow()
        oid = np.array(oids, dtype=np.int64)
        row = oid - self.first
        cls = self._cls[row]
        size = self._size[row]
        yaw = np.radians(90.0 - np.concatenate(angs))  # compass degrees -> radians CCW
        shift = self._shift[row]
        xy = np.concatenate(pos) - shift[:, None] * np.column_stack([np.cos(yaw), np.sin(yaw)])
        return names, oid, cls, xy, yaw, size
