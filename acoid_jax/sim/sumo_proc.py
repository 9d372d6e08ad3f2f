"""The SUMO side of a run: network, demand, libsumo stepping and agent boxes.

``SumoSide`` is what ``run_scenario`` needs from SUMO, frame by frame. It runs either
in the calling process (``run_scenario(..., pipeline=False)``, the default) or in a
``spawn`` child (``SumoProcess``, ``pipeline=True``; the simulate CLI opts in), which
sends its frames to the parent through a pipe while the parent senses, encodes and
writes the previous ones: libsumo holds the GIL while it steps, so only a second
process overlaps the two halves of a run.

Both ways the parent sees the same sequence of values, so the log is the same, byte for
byte. Object ids here start at 0; the parent adds the number of static objects.
"""

from __future__ import annotations

import multiprocessing
import os
import time as _time

import numpy as np

from acoid_jax.sim.scenarios import SimError

# Frames per pipe message: one pickle + one write per message instead of per frame.
BATCH = 4
# Longest wait for the child's next message once its first frames came: a SUMO step
# takes milliseconds, so this silence means it hangs. Setup and warm-up have no such
# limit (a large user network may legitimately take long), only the liveness check.
FRAME_TIMEOUT_S = 300.0
_POLL_S = 0.5


def start_sumo(net: str, routes: list, seed: int, step_length: float) -> None:
    import libsumo

    # Teleport after 300 s stuck (SUMO's default): dense demand can gridlock a grid, and a
    # frozen jam would stall the connected vehicles for the rest of the run.
    opts = (
        f"--step-length {step_length} --seed {seed} --time-to-teleport 300 "
        "--no-step-log true --no-warnings true --ignore-route-errors true"
    )
    cmd = ["sumo", "-n", net, "-r", ",".join(routes), *opts.split()]
    try:
        libsumo.start(cmd)
    except Exception as exc:
        raise SimError(f"SUMO failed to start on {net}: {exc}") from None


class SumoSide:
    """``open()`` (network, demand, SUMO, equipped vehicles) -> ``warm_up()`` ->
    ``frame()`` per recorded frame -> ``close()``. ``sumo_s`` accumulates the time in
    route finding, SUMO steps and state queries (everything after ``open``'s setup)."""

    def __init__(self, spec, seed, seconds, warm, step_length, stride, n_eq, work):
        self.spec, self.seed, self.seconds, self.warm = spec, seed, seconds, warm
        self.step_length, self.stride, self.n_eq, self.work = step_length, stride, n_eq, work
        self.sumo_s = 0.0
        self._ls = None

    def open(self) -> dict:
        """Build and load everything; ``{"net", "net_file", "sumo_version"}``."""
        from acoid_jax.sim import network
        from acoid_jax.sim.scenarios import build_demand, build_network, sumo_home

        spec, seed = self.spec, self.seed
        net_file = build_network(spec, seed, self.work)
        routes = build_demand(spec, net_file, seed, self.warm + self.seconds, self.work)
        sumo_home()
        start_sumo(net_file, routes, seed, self.step_length)
        import libsumo as ls

        self._ls = ls
        net = network.extract_network()
        rng_routes = np.random.default_rng([seed, 1])
        need = (self.warm + self.seconds) * 15.0 + 500.0
        try:
            eq_routes = network.equipped_routes(net, self.n_eq, spec.route_radius, need, rng_routes)
        except ValueError as exc:
            raise SimError(f"{spec.name}: {exc}") from None
        for i, edges in enumerate(eq_routes):
            vid = f"ego{i}"
            ls.route.add(f"route_{vid}", edges)
            ls.vehicle.add(
                vid,
                f"route_{vid}",
                typeID="DEFAULT_VEHTYPE",
                depart=str(round(min(i * 2.0, self.warm), 1)),
                departLane="best",
            )
        version = ls.getVersion()[1].removeprefix("SUMO ").strip()
        return {"net": net, "net_file": net_file, "sumo_version": version}

    def warm_up(self) -> None:
        from acoid_jax.sim.agents import Agents

        t0 = _time.perf_counter()
        step = self._ls.simulationStep
        for _ in range(round(self.warm / self.step_length)):
            step()
        self.agents = Agents(first_id=0)
        self.sumo_s += _time.perf_counter() - t0

    def frame(self) -> tuple:
        """Step one recorded frame; ``(oid[M], xy[M,2], yaw[M], new)`` with ``new`` the
        agents first seen now as ``(oid, sumo id, cls, (length, width, height))``."""
        t0 = _time.perf_counter()
        ls, agents = self._ls, self.agents
        for _ in range(self.stride):
            ls.simulationStep()
        _names, oid, _cls, xy, yaw, _size = agents.boxes(ls)
        new = [(o, a, c, agents.size[o]) for o, a, c in agents.new]  # a fresh list
        agents.new = []
        self.sumo_s += _time.perf_counter() - t0
        return oid, xy, yaw, new

    def close(self) -> None:
        if self._ls is not None:
            self._ls.close()
            self._ls = None


def _child_main(conn, job: dict, n_frames: int) -> None:
    """The child: a ``SumoSide`` whose frames go to ``conn`` in batches of ``BATCH``.

    Messages: ("net", info) once set up; ("frames", [frame, ...]) ...; ("done", timing);
    or ("error", SimError message) / ("crash", description) and nothing after."""
    import signal
    import traceback

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C: the parent stops us
    side = SumoSide(**job)
    t_send = 0.0
    try:
        info = side.open()
        conn.send(("net", info))
        side.warm_up()
        batch = []
        for k in range(n_frames):
            batch.append(side.frame())
            if len(batch) >= BATCH or k == n_frames - 1:
                t0 = _time.perf_counter()
                conn.send(("frames", batch))
                t_send += _time.perf_counter() - t0
                batch = []
        side.close()
        conn.send(("done", {"sumo_s": side.sumo_s, "send_s": t_send}))
    except (BrokenPipeError, ConnectionResetError):
        pass  # the parent is gone or gave up: nobody to tell
    except SimError as exc:
        _send_quietly(conn, ("error", str(exc)))
    except BaseException as exc:
        traceback.print_exc()
        _send_quietly(conn, ("crash", f"{type(exc).__name__}: {exc}"))
    finally:
        side.close()
        conn.close()


def _send_quietly(conn, msg) -> None:
    try:
        conn.send(msg)
    except OSError:
        pass


def can_start_child() -> str | None:
    """None if this process may start the SUMO child, else why not."""
    proc = multiprocessing.current_process()
    if proc.daemon:
        return "daemonic process (a multiprocessing.Pool worker) may not have children"
    return None


class SumoProcess:
    """Parent side of the pipeline: the child's messages, with liveness and stall checks.

    ``start()`` raises ``OSError`` / ``RuntimeError`` / ``AssertionError`` if no child
    can be started (the caller then runs in-process); every later failure of the child
    is a ``SimError``. ``wait_s`` accumulates the time spent blocked on the pipe for
    frames (including unpickling them), after ``open``."""

    def __init__(self, job: dict, n_frames: int):
        self.job, self.n_frames = job, n_frames
        self.proc = self.conn = None
        self.wait_s = 0.0
        self.child_timing: dict = {}

    def start(self) -> None:
        ctx = multiprocessing.get_context("spawn")
        r, w = ctx.Pipe(duplex=False)
        _grow_pipe(w)
        proc = ctx.Process(
            target=_child_main,
            args=(w, self.job, self.n_frames),
            name="acoid-sumo",
            daemon=True,  # never outlives the parent
        )
        try:
            proc.start()
        except BaseException:
            r.close()
            w.close()
            raise
        w.close()  # the child holds the only write end now: its death = EOF here
        self.proc, self.conn = proc, r

    def open(self) -> dict:
        kind, info = self._recv(None)
        if kind != "net":
            raise SimError(f"SUMO process: unexpected message {kind!r}")
        self.wait_s = 0.0  # the wait for the setup is the setup's time
        return info

    def frames(self):
        """The child's frames, one at a time; then its timing in ``child_timing``."""
        left, limit = self.n_frames, None  # the first batch waits for the warm-up
        while left > 0:
            kind, batch = self._recv(limit)
            limit = FRAME_TIMEOUT_S
            if kind != "frames":
                raise SimError(f"SUMO process: unexpected message {kind!r}")
            left -= len(batch)
            yield from batch
        kind, self.child_timing = self._recv(FRAME_TIMEOUT_S)
        if kind != "done":
            raise SimError(f"SUMO process: unexpected message {kind!r}")

    def _recv(self, limit: float | None):
        clock = _time.perf_counter
        t0 = clock()
        try:
            while not self.conn.poll(_POLL_S):
                if not self.proc.is_alive() and not self.conn.poll(0):
                    raise self._died()
                if limit is not None and clock() - t0 > limit:
                    raise SimError(
                        f"the SUMO process sent nothing for {limit:.0f} s (hung?); stopped it"
                    )
            try:
                msg = self.conn.recv()
            except (EOFError, OSError):
                raise self._died() from None
        finally:
            self.wait_s += clock() - t0
        if msg[0] == "error":
            raise SimError(msg[1])
        if msg[0] == "crash":
            raise SimError(f"the SUMO process failed: {msg[1]}")
        return msg

    def _died(self) -> SimError:
        self.proc.join(5.0)
        code = self.proc.exitcode
        if code is not None and code < 0:
            import signal

            try:
                how = f"killed by {signal.Signals(-code).name}"
            except ValueError:
                how = f"killed by signal {-code}"
        else:
            how = f"exit code {code}"
        return SimError(f"the SUMO process died ({how}) before the run finished")

    def close(self) -> None:
        """Wait briefly for a finished child; stop one that is still running."""
        if self.proc is None:
            return
        if self.proc.is_alive():
            self.proc.join(0.0 if self.child_timing == {} else 10.0)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(5.0)
            if self.proc.is_alive():
                self.proc.kill()
                self.proc.join(5.0)
        self.conn.close()
        self.proc.close()
        self.proc = None


def _grow_pipe(conn) -> None:
    """Let the pipe hold ~1 MB (Linux; 64 KB by default) so the child rarely blocks on a
    send while the parent is busy with a frame; memory stays bounded by the pipe."""
    try:
        import fcntl

        with open("/proc/sys/fs/pipe-max-size") as f:
            size = min(int(f.read()), 1 << 20)
        fcntl.fcntl(conn.fileno(), fcntl.F_SETPIPE_SZ, size)
    except (ImportError, AttributeError, OSError, ValueError):
        pass


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def default_pipeline(processes: int = 1) -> bool:
    """Whether ``processes`` runs at once should each use a SUMO child: only where every
    run's two processes get a core (on fewer cores they only add overhead; with
    ``--workers`` filling the cores, the workers already keep them busy)."""
    return available_cores() >= 2 * processes
