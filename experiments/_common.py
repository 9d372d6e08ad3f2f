"""What the experiment scripts share: their flags, the config of a scenario, CSV output.

Every script is a thin loop over `acoid_jax.pipeline` (splits, fitting, scoring with τ
chosen on the validation runs; the test runs are only scored); results go to
experiments/results/ unless `--out` says otherwise.

The sizes of an experiment are config values. `SIZES` are the defaults of every script
(issue 6's budget: the full Table I, 4 scenarios x 5 methods x 3 seeds, within 2 h on a
2-core CPU: 30-s runs, 300 steps for every method, width 64, 2 layers), `QUICK` those of
`--quick`; on top of them come `--config FILE`, `--section.key value` overrides and the
shorthand flags (`--steps` = `--train.steps`, ...). The paper's sizes stay reachable
(e.g. --seconds 300 --train-runs 8 --steps 20000 --width 128 --layers 3 --in-proj 256).
Three knobs are the experiments' own, not config values: `--train-runs` (simulation runs
for training; +1 validation, +1 test run) and the baselines' `--baseline-steps` /
`--baseline-lr` (default: the preset's train.steps / train.lr, whatever --steps says).
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from acoid_jax import cli, pipeline
from acoid_jax import config as config_lib
from acoid_jax import data as data_lib
from acoid_jax.baselines import protocol
from acoid_jax.sim.scenarios import SCENARIOS as _SPECS

RESULTS = Path(__file__).resolve().parent / "results"
SCENARIOS = tuple(_SPECS)  # the paper's four, in its order (acoid_jax.sim.scenarios)
METHODS = ("ours", "ours_ne", "gcn_gm", "dgmc", "bdgm")
METRICS = pipeline.METRICS
REFERENCE_METHODS = ("ref_appearance", "ref_appearance_mean")  # learning-free rows
DIAGNOSTICS = ("node_acc", "retrieval_auc")
# a baseline's node accuracy on validation too, and BDGM's rejection threshold (chosen on
# validation by pipeline.fit; empty for the others)
BASELINE_DIAGNOSTICS = ("val_node_acc", "reject_threshold")

# The presets, as config values on the library defaults.
SIZES = {
    "sim.seconds": 30.0,  # simulated seconds per run
    "train.steps": 300,  # our model's training steps
    "train.batch": 16,  # every method's pairs per step
    # width 128 (the paper's) with the decorrelation term: chosen on the validation
    # splits of all four scenarios in sessions 11-12 (docs/model.md, "Crosstalk").
    # Results before session 12 were made at width 64, spread 0: add
    # `--width 64 --spread-weight 0` to their commands to reproduce them.
    "model.width": 128,
    "train.spread_weight": 1.0,
    "model.layers": 2,  # (paper: 3)
    "model.in_proj": 64,  # (paper: 256)
    "train.lr": 1e-3,
    "data.window": 5,
    # the published tables were trained in gradient chunks of 32 pairs (the library's
    # default before it moved to 8): the same mean gradient, but ties in ASAP's top-k
    # take other subgradients, so 32 is kept to reproduce them (and the validation
    # study that chose the width) to the digit
    "train.microbatch": 32,
}
QUICK = SIZES | {
    "sim.seconds": 10.0,
    "train.steps": 20,
    "train.batch": 8,
    "model.width": 32,
    "model.layers": 1,
    "model.in_proj": 32,
}
TRAIN_RUNS = {False: 2, True: 1}  # by --quick
# Shorthand flags for preset values: --seconds = --sim.seconds, --steps = --train.steps, ...
SHORTHANDS = {key.partition(".")[2]: key for key in SIZES}


def split_overrides(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """(the script's own arguments, the `--section.key value` overrides) of argv."""
    own, overrides, i = [], [], 0
    while i < len(argv):
        arg = argv[i]
        name = arg[2:].partition("=")[0]
        if arg.startswith("--") and "." in name:
            take = 1 if "=" in arg else 2
            overrides += argv[i : i + take]
            i += take
        else:
            own.append(arg)
            i += 1
    return own, overrides


def experiment_parser(doc: str) -> argparse.ArgumentParser:
    """The flags every experiment script shares: --config (and --section.key overrides),
    --quick, --work, --out, --train-runs, --baseline-steps, --baseline-lr, and one
    shorthand per preset value (--seconds, --steps, --batch, --width, --spread-weight,
    --layers, --in-proj, --lr, --window, --microbatch; None = the preset's), --host-devices."""
    p = cli.parser(None, doc.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="tiny sizes: a smoke test")
    p.add_argument("--work", default="data/experiments", help="logs, datasets and runs")
    p.add_argument("--out", default=str(RESULTS), help="results folder")
    p.add_argument("--train-runs", type=int, help="training runs (default 2; quick 1)")
    p.add_argument("--baseline-steps", type=int, help="baselines' steps (default: the preset's)")
    p.add_argument("--baseline-lr", type=float, help="baselines' lr (default: the preset's)")
    cli.add_host_devices(p)
    for flag, key in SHORTHANDS.items():
        kind = type(SIZES[key])
        p.add_argument(f"--{flag.replace('_', '-')}", type=kind, help=f"= --{key}")
    return p


def parse(p: argparse.ArgumentParser, argv: Sequence[str] | None):
    """The script's flags parsed; `args.overrides`: every `--section.key value` of argv
    and the shorthands given, as overrides for `scenario_config`."""
    own, overrides = split_overrides(list(sys.argv[1:] if argv is None else argv))
    args = p.parse_args(own)
    cli.use_host_devices(args.host_devices)
    for flag, key in SHORTHANDS.items():
        if getattr(args, flag) is not None:
            overrides += [f"--{key}", str(getattr(args, flag))]
    args.overrides = overrides
    return args


def preset(args) -> dict:
    return QUICK if args.quick else SIZES


CHECKPOINT_EVERY = 400  # bookkeeping only: not part of what makes two runs the same


def scenario_config(
    scenario: str, args, *, logs: Path, cache: Path, extra: Sequence[str] = ()
) -> config_lib.Config:
    """The Config of one scenario: the preset, the runs (0..n-1 train, n val, n+1 test),
    the work folders; train.eval_every = train.steps (one evaluation, at the end) and a
    checkpoint every CHECKPOINT_EVERY steps (a long part stopped loses at most that
    many; `pipeline.fit` continues it); then --config FILE, the overrides and
    the shorthands; then `extra` (the script's own settings)."""
    n = args.train_runs or TRAIN_RUNS[bool(args.quick)]
    base = [f"--{k}={v}" for k, v in preset(args).items()]
    base += ["--sim.scenario", scenario, "--sim.logs", str(logs), "--data.cache", str(cache)]
    base += ["--data.train_seeds", ",".join(str(s) for s in range(n))]
    base += ["--data.val_seeds", str(n), "--data.test_seeds", str(n + 1)]
    cfg = config_lib.apply_overrides(config_lib.Config(), base)

    def user(c):
        return config_lib.resolve(args.config, list(args.overrides), c)

    steps = str(max(user(cfg).train.steps, 1))
    every = str(min(int(steps), CHECKPOINT_EVERY))
    once = ["--train.eval_every", steps, "--train.checkpoint_every", every]
    cfg = user(config_lib.apply_overrides(cfg, once))
    return config_lib.apply_overrides(cfg, list(extra))


def fit_options(args) -> dict:
    """The baselines' steps and lr (`pipeline.fit`): the flags, else the preset's."""
    p = preset(args)
    steps, lr = args.baseline_steps, args.baseline_lr
    return {
        "steps": p["train.steps"] if steps is None else steps,
        "lr": p["train.lr"] if lr is None else lr,
    }


def describe(cfg: config_lib.Config, args) -> str:
    """The sizes a run used, for logs and notes."""
    d = config_lib.to_dict(cfg)
    vals = [f"{k}={d[k.split('.')[0]][k.split('.')[1]]}" for k in SIZES]
    fit = fit_options(args)
    runs = len(cfg.data.train_seeds)
    built = getattr(args, "data", "") or ""
    # A built dataset keeps the runs it was made from: sim.seconds and train runs
    # describe only the scenarios this command simulates.
    where = [f"built datasets {built} (sim.seconds, train runs: simulated only)"] if built else []
    return ", ".join(
        [*vals, f"train runs={runs}", f"baseline steps={fit['steps']}, lr={fit['lr']}", *where]
    )


def ours_rows(
    cfg, splits, out: Path, seed: int, *, policies=("ours", "ours_ne"), references=True, log=print
) -> dict[str, dict]:
    """Train ours with `seed`, score the test split: {policy: row} for `policies` (one τ,
    chosen on validation with sharing.policy) and, with `references`, {"ref_appearance":
    row, "ref_appearance_mean": row} (their own τ, the policy sharing.policy). Every row
    has P, R, F1, BIS, tau and the budget-free diagnostics (node accuracy, retrieval AUC)."""
    t0 = time.perf_counter()
    ours = pipeline.fit("ours", cfg, splits, seed=seed, out=out)
    emb = pipeline.embed(ours, cfg, splits, ["val", "test"])
    tau = pipeline.choose_tau(emb, cfg, seed=seed)
    scores = [pipeline.score(emb, cfg, policy=p, seed=seed, tau=tau) for p in policies]
    rows = {p: s.row() for p, s in zip(policies, scores, strict=True)}
    diag = scores[0].diagnostics
    log(
        f"    ours (seed {seed}): {cfg.train.steps} steps in {time.perf_counter() - t0:.0f} s, "
        f"tau={tau.value:.3f}, node acc {diag['node_acc']:.3f}, "
        f"retrieval AUC {diag['retrieval_auc']:.3f}"
    )
    if references:
        rows |= reference_rows(cfg, splits, seed=seed)
    return rows


def reference_rows(cfg, splits, *, seed: int = 0) -> dict[str, dict]:
    """{"ref_appearance": row, "ref_appearance_mean": row}: the learning-free embeddings
    scored like ours (their own τ on validation, the policy sharing.policy, test split)."""
    rows = {}
    for kind in ("appearance", "appearance_mean"):
        ref = pipeline.Reference(kind)
        rows[ref.name] = pipeline.score(ref, cfg, splits, seed=seed).row()
    return rows


def baseline_row(name: str, cfg, splits, seed: int, args, *, out=None, log=print) -> dict:
    """Train baseline `name` with `seed` (into the run folder `out`, where a finished
    run of the same settings is reused), choose τ on val, score the test split; the row
    has P, R, F1, BIS, tau and the node accuracy of the test and (val_node_acc) the
    validation split."""
    t0 = time.perf_counter()
    fitted = pipeline.fit(name, cfg, splits, seed=seed, out=out, **fit_options(args))
    s = pipeline.score(fitted, cfg, splits, seed=seed)
    row = s.row()  # with the node accuracy (no budget) ours and the references report
    val = splits["val"].pair
    row["val_node_acc"] = protocol.node_accuracy(fitted.module, fitted.params, fitted.cfg, val)
    reject = getattr(fitted.cfg, "reject_threshold", None)
    if reject is not None:
        row["reject_threshold"] = reject
    log(
        f"    {name} (seed {seed}): {time.perf_counter() - t0:.0f} s, tau={s.tau.value:.3f}"
        + ("" if reject is None else f", rejection threshold {reject:.1f}")
    )
    return row


def appearance_floor(cfg, logs: Sequence[str | Path] | None = None, log=print) -> dict:
    """The appearance-only mutual-NN matcher on the test runs (no bandwidth limit):
    {precision, recall, f1} over `logs` (default: cfg's test runs), {} when a log is
    missing (a dataset copied without its logs)."""
    from acoid_jax.sim.calibration import evaluate_log

    paths = [Path(p) for p in logs] if logs is not None else None
    if paths is None:
        paths = [data_lib.log_path(cfg, s) for s in cfg.data.test_seeds]
    if missing := [str(p) for p in paths if not p.exists()]:
        log(f"    no appearance floor: missing {', '.join(missing)}")
        return {}
    res = [evaluate_log(str(p), comm_range=cfg.data.comm_range) for p in paths]
    return {k: float(np.mean([r[k] for r in res])) for k in ("precision", "recall", "f1")}


def add_datasets_flag(p) -> None:
    """--data SCENARIO=DIR[,...]: built datasets per scenario (read by `datasets`)."""
    p.add_argument(
        "--data",
        default="",
        help="built datasets (`python -m acoid_jax.dataset`) instead of simulating: "
        "SCENARIO=DIR[,SCENARIO=DIR...]; the other scenarios are simulated",
    )


def datasets(spec: str, scenarios: Sequence[str]) -> dict[str, str]:
    """{scenario: dataset folder} of a --data SCENARIO=DIR[,SCENARIO=DIR...] flag."""
    out = {}
    for item in filter(None, spec.split(",")):
        scen, sep, path = item.partition("=")
        if not sep or scen not in scenarios:
            raise SystemExit(
                f"--data: expected SCENARIO=DIR (scenarios {tuple(scenarios)}), got {item!r}"
            )
        out[scen] = path
    return out


def dataset_test_logs(folder: str | Path) -> list[str]:
    """The test runs' logs a built dataset was made from (its manifest's sources)."""
    sources = data_lib.read_manifest(Path(folder)).get("sources", {})
    return [s["path"] for s in sources.get("test", [])]


def read_csv(path: Path) -> list[dict]:
    """The rows of the CSV at path (values as strings), [] when there is none: an earlier
    call's output, which the resumable scripts keep."""
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def write_csv(path: Path, rows: list[dict], fields: list[str] | None = None) -> None:
    """rows as CSV at path (columns: `fields`, default the first row's keys)."""
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fields or list(rows[0]))
        w.writeheader()
        w.writerows(rows)


class Welch(NamedTuple):
    diff: float  # mean(a) - mean(b)
    t: float
    df: float  # Welch-Satterthwaite degrees of freedom
    p: float  # two-sided


def welch(a, b) -> Welch:
    """Welch's unequal-variance t-test of mean(a) against mean(b), two-sided; t, df and
    p are NaN with fewer than 2 values on a side (or no variance on either)."""
    a, b = (np.asarray(x, float) for x in (a, b))
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    diff = float(a.mean() - b.mean()) if len(a) and len(b) else float("nan")
    if len(a) < 2 or len(b) < 2:
        return Welch(diff, float("nan"), float("nan"), float("nan"))
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    if va + vb == 0:
        return Welch(diff, float("nan"), float("nan"), float("nan"))
    t = diff / math.sqrt(va + vb)
    df = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))
    return Welch(diff, float(t), float(df), student_t_two_sided_p(t, df))


def student_t_two_sided_p(t: float, df: float) -> float:
    """P(|T| >= |t|) for Student's t with `df` degrees of freedom: the regularised
    incomplete beta I_x(df/2, 1/2) at x = df / (df + t^2)."""
    return _betainc(df / 2, 0.5, df / (df + t * t))


def _betainc(a: float, b: float, x: float) -> float:
    """Regularised incomplete beta I_x(a, b) by its continued fraction (Lentz)."""
    if x <= 0 or x >= 1:
        return float(x >= 1)
    if x > (a + 1) / (a + b + 2):  # the fraction converges fast on this side only
        return 1.0 - _betainc(b, a, 1.0 - x)
    ln = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
    front = math.exp(ln + a * math.log(x) + b * math.log1p(-x)) / a
    tiny, f, c, d = 1e-300, 1.0, 1.0, 0.0
    for i in range(400):
        m = i // 2
        if i == 0:
            num = 1.0
        elif i % 2 == 0:
            num = m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m))
        else:
            num = -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))
        d = 1.0 + num * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + num / c
        c = c if abs(c) > tiny else tiny
        f *= c * d
        if abs(1.0 - c * d) < 1e-14:
            break
    return front * (f - 1.0)


def fmt(x: float, digits: int) -> str:
    """x with `digits` decimals, "n/a" when it is not a number."""
    return f"{x:.{digits}f}" if np.isfinite(x) else "n/a"


def mean_std(values) -> str:
    """ "mean ± std" (sample std) of the finite values; the value alone for one, "n/a"
    for none (a single run has no spread to show)."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if not len(v):
        return "n/a"
    if len(v) == 1:
        return f"{v[0]:.4f}"
    return f"{v.mean():.4f} ± {v.std(ddof=1):.4f}"
