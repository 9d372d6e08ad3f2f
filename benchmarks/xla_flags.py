"""XLA's CPU code-generation flags against issue 13's fraction of peak, in alternating rounds.

    python benchmarks/xla_flags.py [--rounds 3] [--batch 64] [--setting NAME=FLAGS ...]

XLA_FLAGS is read once, when a process starts its backend, so each setting runs in a
fresh subprocess: `benchmarks/alternating.py` for one round at one batch (the 2048^2
matmul peak, embed and the real train step, compiled first), with the setting's flags
added to the environment's XLA_FLAGS. The settings take turns inside each round, so
every ratio to the first setting (`default`: no flags) is measured minutes apart at
most; the medians over rounds are the answer. A flag this jaxlib does not know stops
its process: that setting is reported as failed, not skipped silently.

A separate subprocess per setting first runs one train step from the same parameters and
pairs and prints its loss and the summed |change| of the parameters (skip with
`--no-check`), so a flag that changes the numerics beyond float reassociation shows up
next to its speed.
Results: benchmarks/results/xla_flags.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from benchmarks import machine_info

ROOT = Path(__file__).resolve().parents[1]

# The candidates: the vector width XLA's own loops are emitted for (256 bits by default,
# which leaves half of an AVX-512 unit idle in the elementwise quarter of the step), dots
# kept out of YNNPACK (XLA's default dot library here; empty = XLA's own and Eigen's
# kernels), the scheduler that orders independent ops for the two cores, and the
# pre-thunk runtime (one compiled function per program instead of a thunk per op).
SETTINGS = {
    "default": "",
    "vector512": "--xla_cpu_prefer_vector_width=512",
    "no_ynnpack": "--xla_cpu_experimental_ynn_fusion_type=",
    "concurrency_scheduler": "--xla_cpu_enable_concurrency_optimized_scheduler=true",
    "no_thunks": "--xla_cpu_use_thunk_runtime=false",
}

CHECK = """
import jax, numpy as np
from acoid_jax import model, training
from acoid_jax.config import TrainConfig
from benchmarks.embed_throughput import SIZES, F
from benchmarks.train_throughput import pairs_batch
mcfg, tcfg = SIZES["paper"], TrainConfig()
params = model.init(jax.random.key(0), mcfg, F)
opt = training.make_optimizer(tcfg)
stepper = training.make_stepper(opt, mcfg, tcfg)
new, _, loss, _ = stepper.step(params, opt.init(params), pairs_batch(16, seed=3))
moved = sum(float(np.abs(a - b).sum()) for a, b in zip(
    jax.tree_util.tree_leaves(new), jax.tree_util.tree_leaves(params)))
print("CHECK", repr(float(loss)), repr(moved))
"""


def parse_settings(items: list[str] | None) -> dict[str, str]:
    """{name: flags} from NAME=FLAGS items (default: SETTINGS); `default` always first."""
    if not items:
        return dict(SETTINGS)
    out = {"default": ""}
    for item in items:
        name, sep, flags = item.partition("=")
        if not sep or not name:
            raise SystemExit(f"--setting wants NAME=FLAGS, got {item!r}")
        out[name] = flags
    return out


def env_with(flags: str) -> dict[str, str]:
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + flags).strip()
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def run_setting(flags: str, batch: int, min_time: float) -> dict:
    """One round of alternating.py under `flags`: its peak, rates and fractions, or the error."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "round.json"
        cmd = [sys.executable, str(ROOT / "benchmarks" / "alternating.py"), "--rounds", "1",
               "--batches", str(batch), "--min-time", str(min_time), "--out", str(out)]  # fmt: skip
        proc = subprocess.run(cmd, env=env_with(flags), capture_output=True, text=True)
        if proc.returncode != 0 or not out.exists():
            return {"failed": (proc.stderr or proc.stdout).strip().splitlines()[-3:]}
        doc = json.loads(out.read_text())
    r = doc["rounds"][0]
    return {
        "peak": 0.5 * (r["peak_before"] + r["peak_after"]),
        "embed_per_s": r[f"embed B={batch}"]["per_s"],
        "embed_frac_peak": r[f"embed B={batch}"]["frac_peak"],
        "train_per_s": r[f"train B={batch}"]["per_s"],
        "train_frac_peak": r[f"train B={batch}"]["frac_peak"],
    }


def loss_check(flags: str) -> list[float] | None:
    """[loss, summed |parameter change|] of one train step under `flags`; None if it failed."""
    proc = subprocess.run([sys.executable, "-c", CHECK], env=env_with(flags),
                          capture_output=True, text=True, cwd=ROOT)  # fmt: skip
    lines = [x for x in proc.stdout.splitlines() if x.startswith("CHECK ")]
    return [float(v) for v in lines[-1].split()[1:]] if lines else None


def summarise(rounds: list[dict[str, dict]], names: list[str]) -> dict:
    """Per setting: median rates and fractions, and median ratio to `default` per round."""
    out = {}
    for name in names:
        ok = [r for r in rounds if "failed" not in r[name] and "failed" not in r["default"]]
        if not ok:
            last = rounds[-1][name] if rounds else {"failed": ["no rounds"]}
            out[name] = {"failed": last.get("failed") or ["the default failed"]}
            continue
        cell = {}
        for key in ("peak", "embed_per_s", "embed_frac_peak", "train_per_s", "train_frac_peak"):
            cell[key + "_median"] = float(np.median([r[name][key] for r in ok]))
        for key in ("embed_per_s", "train_per_s"):
            ratios = [r[name][key] / r["default"][key] for r in ok]
            cell[key.split("_")[0] + "_vs_default_median"] = float(np.median(ratios))
            cell[key.split("_")[0] + "_vs_default_per_round"] = ratios
        out[name] = cell
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--batch", type=int, default=64, help="graphs (embed) and pairs (train)")
    ap.add_argument("--min-time", type=float, default=1.0, help="seconds timed per point")
    ap.add_argument("--setting", action="append", help="NAME=FLAGS (repeatable)")
    ap.add_argument("--no-check", action="store_true", help="skip the one-step loss check")
    ap.add_argument("--out", default="benchmarks/results/xla_flags.json")
    args = ap.parse_args(argv)
    settings = parse_settings(args.setting)
    info = machine_info(platform=platform.platform(), loadavg_start=os.getloadavg())
    print(" ".join(f"{k}={v}" for k, v in info.items()), flush=True)
    checks = {} if args.no_check else {n: loss_check(f) for n, f in settings.items()}
    for name, value in checks.items():
        print(f"check {name}: loss, |param change| after one step {value!r}", flush=True)
    rounds = []
    for i in range(args.rounds):
        r = {n: run_setting(flags, args.batch, args.min_time) for n, flags in settings.items()}
        rounds.append(r)
        for name, v in r.items():
            if "failed" in v:
                print(f"round {i} {name}: failed: {' | '.join(v['failed'])}", flush=True)
            else:
                print(f"round {i} {name}: peak {v['peak']:.1f} embed {v['embed_per_s']:.1f}/s "
                      f"({100 * v['embed_frac_peak']:.1f}%) train {v['train_per_s']:.1f}/s "
                      f"({100 * v['train_frac_peak']:.1f}%)", flush=True)  # fmt: skip
    summary = summarise(rounds, list(settings))
    for name, v in summary.items():
        if "failed" in v:
            print(f"{name}: failed", flush=True)
            continue
        embed, train = v["embed_frac_peak_median"], v["train_frac_peak_median"]
        print(f"{name}: embed x{v['embed_vs_default_median']:.3f} ({100 * embed:.1f}% of peak), "
              f"train x{v['train_vs_default_median']:.3f} ({100 * train:.1f}%)")  # fmt: skip
    info["loadavg_end"] = os.getloadavg()
    doc = {**info, "batch": args.batch, "settings": settings, "loss_check": checks,
           "rounds": rounds, "summary": summary}  # fmt: skip
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
