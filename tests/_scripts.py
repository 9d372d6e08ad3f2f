"""Running the experiment scripts from the tests (test_experiments, test_experiments_pose):
as a user does, `python experiments/<script>.py ...` in a subprocess."""

import csv
import subprocess
import sys
from pathlib import Path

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


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))
