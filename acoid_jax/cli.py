"""What every command-line entry point shares: config parsing and user errors.

A user error (bad config, missing file, corrupt log) ends with one line on stderr
and exit code 2, never a traceback; a bug still shows its traceback.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from acoid_jax import config as config_lib


class UserError(Exception):
    """An error in what the user asked for; its message is shown as is."""


USER_ERRORS: tuple[type[BaseException], ...] = (UserError, config_lib.ConfigError)


def _user_errors() -> tuple[type[BaseException], ...]:
    """Every error class meant for the user, including those of loaded modules."""
    import sys

    extra = []
    for module, name in (
        ("acoid_jax.data", "DataError"),
        ("acoid_jax.checkpoint", "CheckpointError"),
        ("acoid_jax.io", "LogError"),
        ("acoid_jax.sim.scenarios", "SimError"),
    ):
        mod = sys.modules.get(module)
        if mod is not None and hasattr(mod, name):
            extra.append(getattr(mod, name))
    return (*USER_ERRORS, *extra)


def register_user_error(kind: type[BaseException]) -> None:
    """Let another module's error class (e.g. a log reader's) exit cleanly too."""
    global USER_ERRORS
    if kind not in USER_ERRORS:
        USER_ERRORS = (*USER_ERRORS, kind)


def check_out_dir(path, what: str = "--out") -> Path:
    """`path` as a folder that can be created (or already is one); nothing is created.

    Raises UserError naming the first part of the path that is not a folder."""
    path = Path(path)
    for part in (path, *path.parents):
        if part.exists():
            if not part.is_dir():
                kind = "is a file" if part == path else f"has a file {part} in its path"
                raise UserError(f"{what} {path}: {kind}, not a folder")
            if not os.access(part, os.W_OK | os.X_OK) and part != path:
                raise UserError(f"{what} {path}: cannot create it (no write access to {part})")
            break
    return path


def check_sim(cfg: config_lib.Config) -> None:
    """Fail early (SimError, a user error) on a scenario or network that cannot run."""
    from acoid_jax.sim.scenarios import resolve

    resolve(cfg.sim.net or cfg.sim.scenario)


def parser(prog: str, description: str) -> argparse.ArgumentParser:
    """An argparse parser that also accepts ``--config FILE`` and config overrides."""
    p = argparse.ArgumentParser(
        prog=prog,
        description=description,
        epilog="Any config value can be overridden as --section.key value "
        f"(sections: {', '.join(config_lib.SECTIONS)}); see docs/configuration.md.",
    )
    p.add_argument("--config", metavar="FILE", help="TOML config file")
    return p


def parse(
    p: argparse.ArgumentParser, argv: Sequence[str] | None, base: config_lib.Config | None = None
) -> tuple[argparse.Namespace, config_lib.Config]:
    """Parse the CLI's own flags, then resolve the config from file and overrides."""
    args, rest = p.parse_known_args(argv)
    cfg = config_lib.resolve(args.config, rest, base)
    return args, cfg


def add_host_devices(p: argparse.ArgumentParser) -> None:
    """The --host-devices flag (`use_host_devices`)."""
    p.add_argument(
        "--host-devices",
        type=int,
        metavar="N",
        help="split the CPU into N JAX devices, the batch sharded over them (train ~1.2x "
        "on 2 cores; docs/training.md); default: JAX's one",
    )


def use_host_devices(n: int | None) -> None:
    """Make JAX's CPU client N devices (None: leave it as it is).

    Why: one CPU device runs a train step's ops one after another, and the backward's
    many small ops leave a second core idle; with one device per core each runs its
    share of the batch (benchmarks/host_devices.py). Must come before JAX runs anything.
    """
    if n is None:
        return
    if n < 1:
        raise UserError(f"--host-devices {n}: expected a count >= 1")
    import jax

    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:
        raise UserError(
            f"--host-devices {n}: JAX has already started its devices in this process; "
            "set it at the start (a new process)"
        ) from None


def entry(main: Callable[[Sequence[str] | None], int]) -> Callable[[Sequence[str] | None], int]:
    """Wrap a CLI main so user errors print one line and return 2."""

    @functools.wraps(main)
    def wrapped(argv: Sequence[str] | None = None) -> int:
        try:
            return main(argv)
        except Exception as err:
            if not isinstance(err, _user_errors()):
                raise
            print(f"error: {err}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            return 130

    return wrapped


def enable_compile_cache() -> str | None:
    """Turn on JAX's persistent compilation cache (XLA compiles dominate short CPU runs).

    Folder: $ACOID_JAX_CACHE, default ~/.cache/acoid_jax/xla; set it to "off" to disable.
    A program compiled once (same shapes, same config) is then reused by later runs.
    """
    import os

    path = os.environ.get("ACOID_JAX_CACHE", os.path.expanduser("~/.cache/acoid_jax/xla"))
    if path.lower() in ("", "0", "off", "none"):
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return path
