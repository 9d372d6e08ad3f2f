"""Running the experiment scripts from the tests (test_experiments, test_experiments_pose).

`run`: as a user does, `python experiments/<script>.py ...` in a subprocess. `call`: the
script's `main(argv)` in the test's own process, so that the programs one script
compiled serve the next (the end-to-end smoke tests share one worker's compiled
programs and one simulated dataset; each subprocess would import JAX and trace, lower
and compile every program again). The subprocess path itself is tested once per script
(`test_scripts_edit_no_path_and_run_nothing_at_import` imports each one as Python runs
it, and `test_pose_resumes_from_its_csv` runs one whole)."""

import csv
import importlib.util
import subprocess
import sys
from pathlib import Path

from acoid_jax import cli

ROOT = Path(__file__).resolve().parents[1]


def run(script, *args, timeout=900):
    out = subprocess.run(
        [sys.executable, str(ROOT / "experiments" / script), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-3000:]
    return out.stdout


def load(script, monkeypatch):
    """The module of `experiments/<script>.py`, its folder on sys.path (for `_common`), as
    `python experiments/<script>.py` has it."""
    monkeypatch.syspath_prepend(str(ROOT / "experiments"))
    path = ROOT / "experiments" / script
    spec = importlib.util.spec_from_file_location(f"experiment_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def call(script, *args, monkeypatch, capsys) -> str:
    """`experiments/<script>.py args` as `main(argv)` in this process: its stdout. The
    suite's compile cache stays as conftest set it (a script's `enable_compile_cache`
    would change its threshold for every later test of the worker)."""
    module = load(script, monkeypatch)
    monkeypatch.setattr(cli, "enable_compile_cache", lambda: None)
    if capsys is None:  # a module-scoped fixture: pytest captures what it prints
        assert module.main([str(a) for a in args]) == 0
        return ""
    capsys.readouterr()  # what earlier code printed is not this script's
    rc = module.main([str(a) for a in args])
    out = capsys.readouterr()
    assert rc == 0, out.out[-2000:] + out.err[-3000:]
    return out.out


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))
