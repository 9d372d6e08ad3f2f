"""The evaluation as a Foxglove scene: what was sent, what was matched, right or wrong.

``python -m acoid_jax.evaluate --checkpoint RUN --data DATASET --mcap FILE`` writes an
MCAP log with one time slot per pair of the evaluated split (``PAIR_SECONDS`` each, in
dataset order). In each slot:

* ``/tf`` (``foxglove.FrameTransforms``): ``world`` -> ``ego`` and ``world`` ->
  ``collaborator``, the two vehicles' ground-truth poses (at the slot's start and again
  just before its end, so Foxglove never interpolates between two pairs);
* ``/coid/ego``, ``/coid/collaborator``: the vehicle's current-frame detections as boxes
  in its own frame (solid: covisible, the other vehicle sees the object too; faded:
  not), an arrow and a label at the vehicle;
* ``/coid/round/<r>``: the nodes sent in round r (r = 1..R; the collaborator sends in
  odd rounds, the ego in even ones), a sphere above each sent box, from the round's
  moment in the slot on;
* ``/coid/matches/col_to_ego``, ``/coid/matches/ego_to_col``: after the last round, in
  ``world``, a line from each received node to the receiver's node it was matched to,
  green = right, red = wrong; yellow = a true correspondence that was missed (not sent,
  or sent and matched elsewhere or not at all);
* ``/coid/info``: a text above the pair, pair index, run, frame and right / wrong /
  missed per direction.

Every topic but ``/tf`` is ``foxglove.SceneUpdate``; the schemas are
``foxglove.SCHEMAS`` (the official layout). The MCAP metadata record ``coid`` holds the
operating point (policy, budgets, τ, matcher) and the split.

Host side only: ``scene_messages`` turns PairData plus the protocol's sets and matches
(NumPy) into messages; ``acoid_jax.io.coid_outcome.protocol_outcome`` computes those sets
and matches from a model with ``acoid_jax.sharing`` / ``matching`` exactly as the
evaluation does.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator

import numpy as np

from acoid_jax.data import DataError
from acoid_jax.io import foxglove as fx
from acoid_jax.io.coid_outcome import (  # noqa: F401 (pair_counts: re-exported)
    DIRECTIONS,
    Outcome,
    pair_counts,
    pair_links,
    protocol_outcome,
)

PAIR_SECONDS = 2.0  # timeline seconds per pair
NS = 1_000_000_000
WORLD, EGO, COL = "world", "ego", "collaborator"
RGB = {
    EGO: (0.25, 0.6, 1.0),
    COL: (1.0, 0.55, 0.15),
    "right": (0.1, 0.9, 0.25),
    "wrong": (1.0, 0.15, 0.1),
    "missed": (1.0, 0.85, 0.0),
}


# --------------------------------------------------------------------------- messages


def _duration(ns: int) -> dict:
    return {"sec": int(ns // NS), "nsec": int(ns % NS)}


def _entity(ns: int, ident: str, frame: str, life_ns: int, **prims) -> dict:
    e = fx.entity(ns, ident, frame, **prims)
    e["lifetime"] = _duration(life_ns)
    return e


def _color(rgb, a: float = 1.0) -> dict:
    return {"r": float(rgb[0]), "g": float(rgb[1]), "b": float(rgb[2]), "a": float(a)}


def _point(x) -> dict:
    return {"x": round(float(x[0]), 3), "y": round(float(x[1]), 3), "z": round(float(x[2]), 3)}


def _to_world(pose: np.ndarray, local: np.ndarray) -> np.ndarray:
    """[n, 3] points of a vehicle frame (x forward, y left) in world coordinates."""
    c, s = math.cos(pose[3]), math.sin(pose[3])
    x, y = local[:, 0], local[:, 1]
    return np.stack([pose[0] + c * x - s * y, pose[1] + s * x + c * y, pose[2] + local[:, 2]], 1)


def _transform(ns: int, child: str, pose: np.ndarray) -> dict:
    q = fx.pose(0.0, 0.0, 0.0, float(pose[3]))["orientation"]
    return {
        "timestamp": fx.stamp(ns),
        "parent_frame_id": WORLD,
        "child_frame_id": child,
        "translation": {"x": float(pose[0]), "y": float(pose[1]), "z": float(pose[2])},
        "rotation": q,
    }


def box_sizes(feat: np.ndarray, features: str) -> np.ndarray:
    """[..., 3] box sizes (l, w, h) from node features (their last 3 are log1p sizes with
    ``appearance+class+size``); 1-m cubes without size features."""
    if features == "appearance+class+size":
        return np.maximum(np.expm1(feat[..., -3:].astype(np.float64)), 0.2)
    return np.ones((*feat.shape[:-1], 3))


def _boxes(pos, size, covis, rgb) -> list:
    out = []
    for q, sz, cv in zip(pos, size, covis, strict=True):
        out.append(
            {
                "pose": fx.pose(float(q[0]), float(q[1]), float(max(q[2], sz[2] / 2)), 0.0),
                "size": {
                    "x": round(float(sz[0]), 2),
                    "y": round(float(sz[1]), 2),
                    "z": round(float(sz[2]), 2),
                },
                "color": _color(rgb, 0.85 if cv else 0.3),
            }
        )
    return out


def _vehicle_marker(name: str, rgb) -> dict:
    arrow = {
        "pose": fx.pose(0.0, 0.0, 1.5, 0.0),
        "shaft_length": 3.0,
        "shaft_diameter": 0.5,
        "head_length": 1.5,
        "head_diameter": 1.2,
        "color": _color(rgb),
    }
    text = {
        "pose": fx.pose(0.0, 0.0, 4.0, 0.0),
        "billboard": True,
        "font_size": 14.0,
        "scale_invariant": True,
        "color": _color(rgb),
        "text": name,
    }
    return {"arrows": [arrow], "texts": [text]}


def _lines(points: list, rgb) -> dict:
    return {
        "type": 2,  # LINE_LIST: pairs of points
        "pose": fx.pose(0.0, 0.0, 0.0, 0.0),
        "thickness": 3.0,
        "scale_invariant": True,
        "points": points,
        "color": _color(rgb),
        "colors": [],
        "indices": [],
    }


def scene_messages(
    data,
    out: Outcome,
    *,
    features: str = "appearance+class+size",
    pair_seconds: float = PAIR_SECONDS,
) -> Iterator[tuple[str, int, dict]]:
    """(topic, log time ns, message) of every pair of PairData ``data`` (with poses) and
    its protocol ``out``; see the module docstring for the topics."""
    if data.ego_pose is None or data.col_pose is None:
        raise DataError(
            "the dataset has no vehicle poses (it was built before they were saved): "
            "delete its folder and build it again to draw it"
        )
    rounds = out.sent_col.shape[1]
    slot = int(pair_seconds * NS)
    step = slot // (rounds + 2)
    for p in range(data.size):
        t0 = p * slot
        end = t0 + slot - 1
        poses = {EGO: data.ego_pose[p], COL: data.col_pose[p]}
        yield "/tf", t0, {"transforms": [_transform(t0, k, v) for k, v in poses.items()]}
        yield "/tf", end, {"transforms": [_transform(end, k, v) for k, v in poses.items()]}
        side = {EGO: data.ego, COL: data.collab}
        ok = {k: g.mask[p, -1] for k, g in side.items()}
        obj = {k: g.obj[p, -1] for k, g in side.items()}
        pos = {k: g.pos[p, -1].astype(np.float64) for k, g in side.items()}
        size = {k: box_sizes(g.feat[p, -1], features) for k, g in side.items()}
        for k, other in ((EGO, COL), (COL, EGO)):
            seen = set(obj[other][ok[other] & (obj[other] >= 0)].tolist())
            covis = np.array([o in seen for o in obj[k]])
            idx = np.flatnonzero(ok[k])
            ent = _entity(
                t0,
                k,
                k,
                slot,
                cubes=_boxes(pos[k][idx], size[k][idx], covis[idx], RGB[k]),
                **_vehicle_marker(k, RGB[k]),
            )
            yield f"/coid/{k}", t0, {"deletions": [], "entities": [ent]}
        prev = {COL: np.zeros_like(ok[COL]), EGO: np.zeros_like(ok[EGO])}
        for r in range(rounds):
            sender = COL if r % 2 == 0 else EGO
            held = (out.sent_col if sender == COL else out.sent_ego)[p, r]
            new = np.flatnonzero(held & ~prev[sender] & ok[sender])
            prev[sender] = held
            t = t0 + (r + 1) * step
            spheres = [
                {
                    "pose": fx.pose(
                        float(pos[sender][j, 0]),
                        float(pos[sender][j, 1]),
                        float(
                            max(pos[sender][j, 2], size[sender][j, 2] / 2)
                            + size[sender][j, 2] / 2
                            + 0.8
                        ),
                        0.0,
                    ),
                    "size": {"x": 0.8, "y": 0.8, "z": 0.8},
                    "color": _color(RGB[sender]),
                }
                for j in new
            ]
            ent = _entity(t, f"round {r + 1}", sender, t0 + slot - t, spheres=spheres)
            ent["metadata"] = [
                {"key": "sender", "value": sender},
                {"key": "nodes", "value": str(len(new))},
            ]
            yield f"/coid/round/{r + 1}", t, {"deletions": [], "entities": [ent]}
        t = t0 + (rounds + 1) * step
        world = {k: _to_world(poses[k], pos[k]) + np.array([0.0, 0.0, 1.0]) for k in side}
        summary = []
        for d in DIRECTIONS:
            recv, send = (EGO, COL) if d == "col_to_ego" else (COL, EGO)
            groups = pair_links(data, out, p, d)
            lines = []
            for name, links in zip(("right", "wrong", "missed"), groups, strict=True):
                pts = [
                    _point(world[x][i if x == recv else j]) for i, j in links for x in (recv, send)
                ]
                if pts:
                    lines.append(_lines(pts, RGB[name]))
            right, wrong, missed = (len(g) for g in groups)
            summary.append(f"{d}: {right} right, {wrong} wrong, {missed} missed")
            ent = _entity(t, d, WORLD, t0 + slot - t, lines=lines)
            ent["metadata"] = [
                {"key": "right", "value": str(right)},
                {"key": "wrong", "value": str(wrong)},
                {"key": "missed", "value": str(missed)},
            ]
            yield f"/coid/matches/{d}", t, {"deletions": [], "entities": [ent]}
        mid = (poses[EGO][:3] + poses[COL][:3]) / 2 + np.array([0.0, 0.0, 8.0])
        label = (
            f"pair {p + 1}/{data.size}  run {int(data.run[p])}  frame {int(data.step[p])}\n"
            + "\n".join(summary)
        )
        text = {
            "pose": fx.pose(float(mid[0]), float(mid[1]), float(mid[2]), 0.0),
            "billboard": True,
            "font_size": 16.0,
            "scale_invariant": True,
            "color": _color((1.0, 1.0, 1.0)),
            "text": label,
        }
        yield (
            "/coid/info",
            t0,
            {"deletions": [], "entities": [_entity(t0, "info", WORLD, slot, texts=[text])]},
        )


# --------------------------------------------------------------------------- MCAP


def schema_name(topic: str) -> str:
    return "foxglove.FrameTransforms" if topic == "/tf" else "foxglove.SceneUpdate"


def write_mcap(path, messages, metadata: dict | None = None) -> dict[str, int]:
    """Write (topic, ns, message) tuples to an MCAP file (``PATH.tmp``, renamed when
    finished; removed on failure); {topic: message count}."""
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    counts: dict[str, int] = {}
    try:
        _write(tmp, messages, metadata, counts)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    os.replace(tmp, path)
    return counts


def _write(tmp: str, messages, metadata: dict | None, counts: dict) -> None:
    from mcap.writer import CompressionType, Writer

    with open(tmp, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD, enable_crcs=True, enable_data_crcs=True)
        w.start(profile="", library="acoid_jax coid_scene")
        schemas, channels = {}, {}
        try:
            if metadata:
                w.add_metadata("coid", {"json": json.dumps(metadata, sort_keys=True)})
            for topic, ns, msg in messages:
                if topic not in channels:
                    name = schema_name(topic)
                    if name not in schemas:
                        doc = json.dumps(fx.SCHEMAS[name]).encode()
                        schemas[name] = w.register_schema(name, "jsonschema", doc)
                    channels[topic] = w.register_channel(topic, "json", schemas[name])
                data = json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()
                w.add_message(channels[topic], log_time=ns, publish_time=ns, data=data)
                counts[topic] = counts.get(topic, 0) + 1
        finally:
            w.finish()


def write_evaluation(
    path,
    cfg,
    params,
    data,
    doc: dict,
    *,
    budgets=None,
    seed: int = 0,
    batch: int = 64,
    scale: float | None = None,
    dustbin: float = 1.0,
    log=print,
) -> dict[str, int]:
    """The scene of a ``coid_eval.report`` ``doc`` (its τ and budgets, the policy
    ``cfg.sharing.policy``) on PairData ``data`` (the evaluated split) -> MCAP ``path``."""
    from acoid_jax.coid_eval import match_options
    from acoid_jax.embedding import embed_split

    if data.ego_pose is None or data.col_pose is None:
        raise DataError(
            f"--mcap: the dataset has no vehicle poses (built before they were saved); "
            f"delete its folder and build it again to draw it (wrote nothing to {path})"
        )
    policy = (
        cfg.sharing.policy if cfg.sharing.policy in doc["policies"] else next(iter(doc["policies"]))
    )
    b = np.asarray(doc["budgets"] if budgets is None else budgets, np.int32)
    kw = match_options(cfg.eval.matcher, cfg.eval.scale if scale is None else scale, dustbin)
    pairs = embed_split(params, cfg.model, data, batch)
    out = protocol_outcome(
        pairs,
        b,
        float(doc["tau"]),
        policy=policy,
        seed=seed,
        k_max=cfg.sharing.k_max,
        lam=cfg.sharing.lam,
        **kw,
    )
    meta = {
        "split": doc["split"],
        "pairs": data.size,
        "policy": policy,
        "budgets": b.tolist(),
        "tau": float(doc["tau"]),
        "matcher": cfg.eval.matcher,
        "pair_seconds": PAIR_SECONDS,
    }
    counts = write_mcap(path, scene_messages(data, out, features=cfg.data.features), meta)
    log(
        f"wrote {path}: {data.size} pairs x {PAIR_SECONDS:g} s, policy {policy} "
        "(open it in Foxglove, display frame 'world'; docs/sharing.md)"
    )
    return counts
