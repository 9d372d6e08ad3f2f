"""One simulation run: SUMO (libsumo) loop -> sensor model -> MCAP log + summary.

``run_scenario`` is a function of its inputs: the same arguments give the same log, byte
for byte (SUMO, randomTrips, static objects, routes, sensor noise and appearance all
draw from seeds derived from ``seed``). It imports libsumo inside, never JAX, so it runs
in a fresh ``spawn`` worker. libsumo holds one simulation per process.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import tempfile
import time as _time

import numpy as np

from acoid_jax.io import foxglove, jsontext
from acoid_jax.io.schemas import LOG_FORMAT, LOG_VERSION, detections_topic, encode_f16, encode_f32
from acoid_jax.io.writer import encode
from acoid_jax.sim import perception, sumo_proc
from acoid_jax.sim.appearance import AppearanceConfig, AppearanceTable
from acoid_jax.sim.scenarios import SimError, resolve
from acoid_jax.sim.sensor import CLASS_NAMES, CLS, SENSOR_PRESETS, Scene, SensorConfig, new_tracker
from acoid_jax.sim.static import place_static
from acoid_jax.sim.summary import RunStats


def _r(a, nd: int = 3) -> list:
    return np.round(np.asarray(a, dtype=np.float64), nd).tolist()


def check_out_dir(out_dir: str) -> None:
    try:
        os.makedirs(out_dir, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out_dir, prefix=".write-test-"):
            pass
    except OSError as exc:
        raise SimError(f"cannot write to output folder {out_dir}: {exc.strerror or exc}") from None


class _Moving:
    """The moving agents as the parent sees them: the SUMO side's registrations (ids from
    0) shifted by the number of static objects, with per-object class and size arrays
    (rows = object id - first) grown once per frame with new agents."""

    def __init__(self, first: int):
        self.first = self.next = first
        self.oid: dict[str, int] = {}  # sumo id -> object id
        self.cls = np.zeros(0, dtype=np.int64)
        self.size = np.zeros((0, 3))

    def add(self, new: list) -> list:
        """Register ``(oid - first, sumo id, cls, size)`` rows; ``(oid, sumo id, cls)``."""
        out = [(o + self.first, a, c) for o, a, c, _ in new]
        self.oid.update((a, o) for o, a, _ in out)
        self.cls = np.concatenate([self.cls, np.array([c for _, _, c in out], dtype=np.int64)])
        size = np.array([sz for *_, sz in new], dtype=np.float64).reshape(-1, 3)
        self.size = np.concatenate([self.size, size])
        self.next = self.first + len(self.cls)
        return out


def run_scenario(
    name_or_spec,
    seconds: float,
    seed: int,
    out_dir: str,
    *,
    equipped: int | None = None,
    sensor: str | SensorConfig = "camera",
    hz: float = 10.0,
    warmup: float | None = None,
    scene_hz: float = 1.0,
    appearance: AppearanceConfig | None = None,
    comm_range: float = 100.0,
    name: str | None = None,
    progress=None,
    pipeline: bool = False,
) -> dict:
    """Simulate, sense and record one run; returns the summary (also written as JSON).

    Writes ``out_dir/NAME.mcap`` (NAME = ``{scenario}_s{seed}`` unless given) and
    ``NAME.summary.json``. ``progress(k)`` is called after every recorded frame.
    Raises ``SimError`` on bad input or a SUMO failure.

    ``pipeline``: True runs SUMO in a ``spawn`` child process that steps and reads the
    agents while this one senses, encodes and writes (two cores busy instead of one);
    False (default) runs everything here. Opt-in, because ``spawn`` re-imports the
    caller's main module in the child: a script or notebook cell calling this without an
    ``if __name__ == "__main__":`` guard would run again there (``python -m
    acoid_jax.simulate`` opts in where two cores are free). Where no child can be
    started (inside a daemonic ``multiprocessing.Pool`` worker, or the start fails) it
    runs in-process. Either way the log is the same, byte for byte;
    ``summary["pipeline"]`` says which ran.
    """
    t_wall = _time.perf_counter()
    spec = resolve(name_or_spec)
    if not seconds > 0 or not hz > 0:
        raise SimError(f"seconds and hz must be positive (got {seconds}, {hz})")
    if isinstance(sensor, str):
        if sensor not in SENSOR_PRESETS:
            raise SimError(f"unknown sensor {sensor!r}; choose one of {', '.join(SENSOR_PRESETS)}")
        sensor = SENSOR_PRESETS[sensor]
    app_cfg = appearance or AppearanceConfig()
    n_eq = spec.equipped if equipped is None else int(equipped)
    warm = spec.warmup if warmup is None else float(warmup)
    stride = max(1, round(10.0 / hz))  # SUMO steps of <= 0.1 s per recorded frame
    step_length = 1.0 / (hz * stride)
    n_frames = round(seconds * hz)
    warm_steps = round(warm / step_length)
    check_out_dir(out_dir)
    stem = name or f"{spec.name}_s{seed}"
    path = os.path.join(out_dir, stem + ".mcap")
    if getattr(multiprocessing.current_process(), "_inheriting", False):
        raise SimError(
            "run_scenario was called while a spawned process imported the main module: "
            "put the calling code under `if __name__ == '__main__':`"
        )
    use_pipe = bool(pipeline)
    if use_pipe and sumo_proc.can_start_child() is not None:
        use_pipe = False

    with tempfile.TemporaryDirectory(prefix="acoid-sim-") as work:
        job = dict(
            spec=spec,
            seed=seed,
            seconds=seconds,
            warm=warm,
            step_length=step_length,
            stride=stride,
            n_eq=n_eq,
            work=work,
        )
        child = local = None
        if use_pipe:
            child = sumo_proc.SumoProcess(job, n_frames)
            try:
                child.start()
            except (OSError, RuntimeError, AssertionError, ValueError):
                child, use_pipe = None, False  # no child here: run SUMO in this process
        if child is None:
            local = sumo_proc.SumoSide(**job)
        clock = _time.perf_counter
        writer = None
        try:
            info = (child or local).open()
            net, net_file = info["net"], info["net_file"]
            timing = {"setup_s": clock() - t_wall, "sense_s": 0.0}
            if child is not None:
                frames = child.frames()  # the child warms up and steps meanwhile
            else:
                local.warm_up()
                frames = (local.frame() for _ in range(n_frames))
            static = place_static(net, spec.static, seed)
            vids = [f"ego{i}" for i in range(n_eq)]

            s_n = len(static.name)
            agents = _Moving(first=s_n)
            table = AppearanceTable(app_cfg, seed)
            table.ensure(np.arange(s_n), static.cls)
            trackers = {v: new_tracker() for v in vids}
            rng = np.random.default_rng([seed, 2])
            stats = RunStats(net["focus"], comm_range)
            scene_every = max(1, round(hz / scene_hz)) if scene_hz > 0 else 0
            meta = _metadata(
                spec,
                seed,
                seconds,
                hz,
                step_length,
                warm,
                n_frames,
                sensor,
                app_cfg,
                vids,
                net,
                comm_range,
                net_file,
                s_n,
                scene_hz,
                info["sumo_version"],
            )
            from acoid_jax.io import LogWriter

            writer = LogWriter(path)
            step0 = warm_steps
            ns0 = round(step0 * step_length * 1e9)
            writer.write_metadata(ns0, meta)
            st = {"step": 0, "time": round(step0 * step_length, 6)}
            writer.write(
                "/ground_truth/static",
                ns0,
                {
                    **st,
                    "object_id": list(range(s_n)),
                    "cls": static.cls.tolist(),
                    "pos": _r(np.column_stack([static.xy, static.size[:, 2] / 2])),
                    "size": _r(static.size),
                    "yaw": _r(static.yaw, 4),
                },
            )
            writer.write(
                "/ground_truth/object_info",
                ns0,
                {
                    **st,
                    "object_id": list(range(s_n)),
                    "name": static.name,
                    "cls": static.cls.tolist(),
                    "static": [True] * s_n,
                    "palette": table.palette_id[:s_n].tolist(),
                    "size": _r(static.size),
                },
            )
            k = -1
            for k, (row_m, xy, yaw, new) in enumerate(frames):
                t1 = clock()
                sim_step = warm_steps + (k + 1) * stride
                ns = round(sim_step * step_length * 1e9)
                st = {"step": k, "time": round(sim_step * step_length, 6)}
                if new:
                    sizes = _r([sz for _, _, _, sz in new])
                    new = agents.add(new)
                    ids = np.array([o for o, _, _ in new])
                    table.ensure(ids, np.array([c for _, _, c in new]))
                    writer.write(
                        "/ground_truth/object_info",
                        ns,
                        {
                            **st,
                            "object_id": ids.tolist(),
                            "name": [a for _, a, _ in new],
                            "cls": [c for _, _, c in new],
                            "static": [False] * len(new),
                            "palette": table.palette_id[ids].tolist(),
                            "size": sizes,
                        },
                    )
                oid = row_m + s_n
                cls = agents.cls[row_m]
                size = agents.size[row_m]
                scene = Scene(
                    oid=np.concatenate([np.arange(s_n), oid]),
                    cls=np.concatenate([static.cls, cls]),
                    xy=np.concatenate([static.xy, xy]),
                    yaw=np.concatenate([static.yaw, yaw]),
                    size=np.concatenate([static.size, size]),
                )
                where = np.full(agents.next, -1, dtype=np.int64)  # object id -> scene row
                where[oid] = s_n + np.arange(len(oid))
                row = {v: int(where[o]) for v in vids if (o := agents.oid.get(v)) is not None}
                present = [v for v in vids if row.get(v, -1) >= 0]
                poses = np.array(
                    [[*scene.xy[row[v]], 0.0, scene.yaw[row[v]]] for v in present]
                ).reshape(-1, 4)
                writer.write(
                    "/ground_truth/poses", ns, {**st, "vehicle": present, "pose": _r(poses, 4)}
                )
                dets, new_tr = perception.sense_all(
                    scene,
                    poses,
                    np.array([row[v] for v in present], dtype=np.int64),
                    sensor,
                    table,
                    [trackers[v] for v in present],
                    k,
                    rng,
                )
                timing["sense_s"] += clock() - t1
                for v, t in zip(present, new_tr, strict=True):
                    trackers[v] = t
                for v, m in zip(present, _detections_json(st, present, dets), strict=True):
                    writer.write(detections_topic(v), ns, m)
                writer.write("/ground_truth/objects", ns, _objects_json(st, oid, xy, yaw, size))
                stats.add_frame(present, poses, dets)
                if scene_every and k % scene_every == 0:
                    full = k % (scene_every * 10) == 0  # static objects every 10th scene
                    writer.write(
                        "/scene",
                        ns,
                        _scene(ns, scene, s_n, table, dets, poses, present, sensor, full),
                    )
                if progress is not None:
                    progress(1)
            if k != n_frames - 1:  # pragma: no cover - the SUMO side ends early
                raise SimError(f"SUMO gave {k + 1} of {n_frames} frames")
            moving = agents.cls.tolist()
            summary = {
                "scenario": spec.name,
                "seed": int(seed),
                "seconds": float(seconds),
                "hz": float(hz),
                "sensor": sensor.name,
                "equipped": n_eq,
                "vehicles": sum(1 for c in moving if c != CLS["pedestrian"]),
                "pedestrians": sum(1 for c in moving if c == CLS["pedestrian"]),
                "static_objects": s_n,
                "objects": s_n + len(moving),
                **stats.result(),
                "messages": dict(sorted(writer.counts.items())),
            }
            writer.finish(summary)
            writer = None
        finally:
            if writer is not None:
                writer.abort()
            if child is not None:
                child.close()  # stops a child still running (a failure here)
            if local is not None:
                local.close()
    wall = _time.perf_counter() - t_wall
    if child is not None:
        # Two processes: the parent's wall = setup + wait + sense + record; "sumo_s"
        # is the child's time in SUMO steps and state queries, concurrent with them.
        timing["sumo_s"] = child.child_timing.get("sumo_s", 0.0)
        timing["send_s"] = child.child_timing.get("send_s", 0.0)
        timing["wait_s"] = child.wait_s
        busy = timing["setup_s"] + timing["wait_s"] + timing["sense_s"]
    else:
        timing["sumo_s"] = local.sumo_s
        busy = timing["setup_s"] + timing["sumo_s"] + timing["sense_s"]
    timing["record_s"] = wall - busy  # encoding, writing, statistics (this process)
    timing = {k: round(v, 3) for k, v in timing.items()}
    summary = {
        **summary,
        "path": path,
        "wall_s": round(wall, 3),
        "pipeline": use_pipe,
        "timing": timing,
    }
    with open(os.path.join(out_dir, stem + ".summary.json"), "w") as f:
        json.dump(summary, f, indent=2, sort_keys=True)
    return summary


def _metadata(
    spec,
    seed,
    seconds,
    hz,
    step_length,
    warm,
    n_frames,
    sensor,
    app_cfg,
    vids,
    net,
    comm_range,
    net_file,
    s_n,
    scene_hz,
    sumo_version,
) -> dict:
    """The /metadata message (schema ``acoid.Metadata``)."""
    return {
        "format": LOG_FORMAT,
        "version": LOG_VERSION,
        "scenario": spec.name,
        "description": spec.description,
        "seed": int(seed),
        "seconds": float(seconds),
        "hz": float(hz),
        "step_length": step_length,
        "warmup": warm,
        "frames": n_frames,
        "sumo_version": sumo_version,
        "acoid_jax_version": _version(),
        "sensor": dataclasses.asdict(sensor),
        "appearance": dataclasses.asdict(app_cfg),
        "appearance_dim": app_cfg.dim,
        "class_names": list(CLASS_NAMES),
        "equipped": vids,
        "focus": [float(c) for c in net["focus"]],
        "comm_range": float(comm_range),
        "network": {
            "kind": spec.net if spec.net in ("grid", "spider", "rand") else "file",
            "args": list(spec.net_args),
            "focus_junction": net["focus_junction"],
            "file": os.path.basename(net_file),
        },
        "static_objects": s_n,
        "scene_hz": float(scene_hz),
    }


def _detections_msg(st: dict, vid: str, d) -> dict:
    """One vehicle's frame (schema ``acoid.Detections``)."""
    return {
        **st,
        "vehicle": vid,
        "track_id": d.track_id.tolist(),
        "object_id": d.object_id.tolist(),
        "cls": d.cls.tolist(),
        "pos": _r(d.pos),
        "size": _r(d.size),
        "yaw": _r(d.yaw, 4),
        "appearance": encode_f16(d.appearance),
    }


def _detections_json(st: dict, vids: list, dets: list) -> list[bytes]:
    """``encode(_detections_msg(st, v, d))`` for every vehicle of a frame, the numbers of
    all of them formatted at once by ``jsontext`` (NumPy's per-call overhead and Python's
    per-number repr both stay out of the per-vehicle loop)."""
    if not dets:
        return []
    n = sum(len(d.object_id) for d in dets)
    ints = np.column_stack(
        [np.concatenate([getattr(d, f) for d in dets]) for f in ("track_id", "object_id", "cls")]
    )
    f3 = np.column_stack(
        [np.concatenate([d.pos for d in dets]), np.concatenate([d.size for d in dets])]
    )
    yaw = np.round(np.concatenate([d.yaw for d in dets]).astype(np.float64), 4)
    ci = jsontext.cells(ints.ravel())
    c3 = jsontext.cells(np.round(f3.astype(np.float64), 3).ravel(), 3)
    c4 = jsontext.cells(yaw, 4)
    if ci is None or c3 is None or c4 is None:  # out of the exact range: the plain encoder
        return [encode(_detections_msg(st, v, d)) for v, d in zip(vids, dets, strict=True)]
    ci, c3 = ci.reshape(n, 3, ci.shape[1]), c3.reshape(n, 6, c3.shape[1])
    blocks = [
        *(jsontext.rows([ci[:, k]], n) for k in range(3)),
        *(
            jsontext.rows([b"[", c3[:, k], b",", c3[:, k + 1], b",", c3[:, k + 2], b"]"], n)
            for k in (0, 3)
        ),
        jsontext.rows([c4], n),
    ]
    head = encode(st)[:-1]
    bounds = np.cumsum([0] + [len(d.object_id) for d in dets]).tolist()
    out = []
    for i, (v, d) in enumerate(zip(vids, dets, strict=True)):
        a, b = bounds[i], bounds[i + 1]
        f = [jsontext.join(blk[a:b]) for blk in blocks]
        out.append(
            b"".join(
                [
                    head,
                    b',"vehicle":',
                    json.dumps(v).encode(),
                    b',"track_id":[',
                    f[0],
                    b'],"object_id":[',
                    f[1],
                    b'],"cls":[',
                    f[2],
                    b'],"pos":[',
                    f[3],
                    b'],"size":[',
                    f[4],
                    b'],"yaw":[',
                    f[5],
                    b'],"appearance":"',
                    encode_f16(d.appearance).encode(),
                    b'"}',
                ]
            )
        )
    return out


def _objects_json(st: dict, oid, xy, yaw, size) -> bytes:
    """The /ground_truth/objects message, encoded (its id list by ``jsontext``)."""
    pose = encode_f32(np.column_stack([xy, size[:, 2] / 2, yaw]))
    ids = jsontext.join(jsontext.array_1d(oid))
    return b"".join([encode(st)[:-1], b',"object_id":[', ids, b'],"pose":"', pose.encode(), b'"}'])


def _scene(
    ns, scene: Scene, s_n: int, table, dets, poses, present, sensor, with_static: bool
) -> bytes:
    """The Foxglove SceneUpdate: moving objects within sensor range + 20 m of some
    connected vehicle (the rest is not drawn, to keep the log small), the vehicles, and,
    when ``with_static``, the static objects as a separate entity that Foxglove keeps
    until the next one (they never move, so they are re-sent only now and then)."""
    if len(poses):
        d2 = np.min(np.sum((scene.xy[:, None] - poses[None, :, :2]) ** 2, axis=2), axis=1)
        near = np.flatnonzero(d2 <= (sensor.range_m + 20.0) ** 2)
    else:
        near = np.zeros(0, dtype=np.int64)
    near = near[near >= s_n] if not with_static else near
    seen = np.isin(scene.oid[near], np.concatenate([d.object_id for d in dets] + [[]]))
    return foxglove.scene_update_json(
        ns,
        scene.xy[near],
        scene.yaw[near],
        scene.size[near],
        table.rgb[scene.oid[near]],
        seen,
        present,
        poses,
        sensor.fov_deg,
        sensor.range_m,
        static=near < s_n,
    )


def _version() -> str:
    import acoid_jax

    return acoid_jax.__version__
