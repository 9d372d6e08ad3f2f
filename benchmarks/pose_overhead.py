"""What the pose solve adds to the end-to-end CoID time per pair (issue 15's ≤ 20 % target).

    python benchmarks/pose_overhead.py [--data DIR] [--checkpoint CKPT] [--pairs N]
        [--tau T | --val] [--embed-batch 64] [--min-time 5] [--min-reps 5] [--seed 0]
        [--skip E_split P_eval F] [--out DIR] [--section.key value ...]

On the test split of a built dataset (default data/cache/normal-1-9149f7cd40b3) and a
model (a checkpoint, or params freshly initialised at the default config, `model.init`
with key 0: the timing does not depend on training), at the operating point of the
config (sharing.budget = 4 nodes × sharing.rounds = 3 rounds, sharing.policy = ours, one
τ), times per pair, side by side in one process:

  E       the embedding of both graphs: `embedding._embed_program` (jit(vmap(embed)),
          what `embed_split` runs) on one chunk of --embed-batch pairs (host arrays, as
          `embed_split` passes them);
  E_split `embed_split` of the whole split (the same compiled program over padded
          chunks, host gathers and the concatenation included);
  C       the CoID sharing rounds + matching + its metric counts: `coid_eval`'s sweep
          program (what `sweep_metrics` / `evaluate` run) at budgets [[k] * R];
  P       the pose solve on the final round's matches: correspondences_from_match ->
          ransac_2d (2-point hypotheses, weighted Kabsch scoring and refit), exactly the
          calls and PoseOptions of `pose_eval.pose_from_match`, jit(vmap(...)) over pairs;
  P_eval  `pose_eval.pose_from_match` itself on the same matches (the solve + pose error +
          fused list + fusion quality, what the evaluation adds per round);
  F       the library's fused pose program `pose_eval._program` (sharing rounds, the match
          and `pose_from_match` after EVERY one of the R rounds, one program);
  F0      its CoID-only twin: the same per-pair keys, geometry, sharing and per-round
          col -> ego match as F, minus `pose_from_match` (its matches feed P and P_eval).

F − F0 is what pose + fusion cost inside the fused program (R solves per pair). The
headline ratios are P / (E + C) (the target: ≤ 0.20) and P / C. Every program is
compiled once (the trace counters of `acoid_jax.tracing` and jit's cache size are
checked and reported); compile time (first call − steady state) is apart; steady state is
the median of warm calls with block_until_ready, the programs called round-robin so that
a shared machine's load hits all of them alike. A dataset built before the poses were
saved (the default one) gets identity ground-truth poses, with a note: the timing does
not read them, only the pose-success sanity line does. With --out DIR the results go to
DIR/pose_overhead.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import jax.numpy as jnp
import numpy as np

from acoid_jax import coid_eval, embedding, eval_inputs, model, pose_eval, tracing
from acoid_jax import config as config_lib
from acoid_jax.matching import match
from acoid_jax.pose import pose_summary
from acoid_jax.sharing import pair_geometry, share_from_geometry
from benchmarks import machine_info, md_table, write_json

DEFAULT_DATA = "data/cache/normal-1-9149f7cd40b3"
TARGET = 0.20  # issue 15: the pose solve adds at most 20 % to the end-to-end CoID time
NAMES = ("E", "E_split", "C", "P", "P_eval", "F", "F0")
OPTIONAL = ("E_split", "P_eval", "F")  # --skip-able; E, C, P and F0 always run
WHAT = {
    "E": "embed both graphs (jit(vmap(embed)), one chunk)",
    "E_split": "embed_split of the whole split",
    "C": "CoID rounds + match + counts (coid_eval sweep program)",
    "P": "pose solve: correspondences + RANSAC + Kabsch (last round)",
    "P_eval": "pose_eval.pose_from_match (solve + error + fusion)",
    "F": "fused pose program pose_eval._program (R rounds)",
    "F0": "F's CoID-only twin (sharing + per-round match)",
}


def _key(name: str) -> tuple:
    return ("pose_overhead", name)


# --------------------------------------------------------------------------- programs


def coid_rounds_program(policy: str, k_max, lam: float, match_items: tuple):
    """jit: (pairs [P], budgets [B_k, R], key, tau) -> (Match, received) [P, B_k, R, O].

    `pose_eval._program` without `pose_from_match`: per-pair keys split(key, P), the
    pair's geometry once, `share_from_geometry` per budget, the col -> ego match of the
    received set after every round (as `pose_eval._pair_round`)."""
    kw = dict(match_items)

    def pair_grid(pair, budgets, key, tau):
        geom = pair_geometry(pair)

        def one_budget(b):
            res = share_from_geometry(geom, b, policy=policy, key=key, k_max=k_max, lam=lam)
            m = jax.vmap(
                lambda recv: match(pair.ego.m, pair.ego.mask, pair.col.m, recv, tau, **kw)
            )(res.sent_col)
            return m, res.sent_col

        return jax.vmap(one_budget)(budgets)

    def run(pairs, budgets, key, tau):
        tracing.count(_key("F0"))
        keys = jax.random.split(key, pairs.ego.m.shape[0])
        return jax.vmap(lambda p, k: pair_grid(p, budgets, k, tau))(pairs, keys)

    return jax.jit(run)


def solve_program(opts: pose_eval.PoseOptions):
    """jit(vmap(correspondences_from_match -> ransac_2d)): the solve of `pose_from_match`."""

    def one(inp, m, received, key):
        return pose_eval.solve_pose(inp, m, key, opts, received)[1]

    def run(inputs, matches, received, keys):
        tracing.count(_key("P"))
        return jax.vmap(one)(inputs, matches, received, keys)

    return jax.jit(run)


def eval_program(opts: pose_eval.PoseOptions):
    """jit(vmap(pose_eval.pose_from_match)) over pairs."""

    def run(pairs, inputs, received, matches, keys):
        tracing.count(_key("P_eval"))
        f = lambda e, i, r, m, k: pose_eval.pose_from_match(e, i, r, m, k, opts)  # noqa: E731
        return jax.vmap(f)(pairs, inputs, received, matches, keys)

    return jax.jit(run)


# --------------------------------------------------------------------------- timing


def warm_calls(calls: dict, *, min_time: float, min_reps: int) -> dict:
    """{name: [seconds, ...]} of zero-argument calls (each result blocked on), called
    round-robin, one call of each per round, until every one has `min_reps` samples and
    `min_time` seconds have passed: a shared machine's load hits all of them alike."""
    samples = {n: [] for n in calls}
    start = time.perf_counter()
    while min(len(s) for s in samples.values()) < min_reps or (
        time.perf_counter() - start < min_time
    ):
        for name, fn in calls.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            samples[name].append(time.perf_counter() - t0)
    return samples


class CompileEvents:
    """Counts XLA backend compiles (jax.monitoring's compile-duration events) while on."""

    EVENT = "/jax/core/compile/backend_compile_duration"

    def __init__(self):
        self.n, self.secs = 0, 0.0

    def __call__(self, event, duration, **_):
        if event == self.EVENT:
            self.n += 1
            self.secs += duration

    def __enter__(self):
        jax.monitoring.register_event_duration_secs_listener(self)
        return self

    def __exit__(self, *exc):
        jax.monitoring.unregister_event_duration_listener(self)


def _first_call(fn, *args):
    """(result, seconds, XLA compiles) of one call, result blocked on."""
    with CompileEvents() as ev:
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        dt = time.perf_counter() - t0
    return out, dt, ev.n


def _finite(x) -> float | None:
    """A float for JSON, None where not finite (strict JSON has no NaN)."""
    x = float(x)
    return x if np.isfinite(x) else None


def _cache_size(fn) -> int | None:
    size = getattr(fn, "_cache_size", None)
    return int(size()) if callable(size) else None


def _build(args, rest):
    """(params, cfg, test PairData, where the model came from)."""
    if args.checkpoint:
        params, cfg, _ = eval_inputs.load_checkpoint(args.checkpoint)
        if any(a.lstrip("-").startswith("model.") for a in rest):
            raise SystemExit("error: --model.* overrides do not apply to a checkpoint")
        cfg = config_lib.apply_overrides(cfg, rest)
        source = str(args.checkpoint)
    else:
        cfg, params, source = config_lib.apply_overrides(config_lib.Config(), rest), None, None
    names = ["test", "val"] if args.val else ["test"]
    splits = eval_inputs.load_splits(args.data, names)[0]
    test = splits["test"]
    if args.pairs:
        test = test.take(np.arange(min(args.pairs, test.size)))
    if params is None:
        feat = int(test.ego.feat.shape[-1])
        params = model.init(jax.random.key(0), cfg.model, feat)
        source = f"model.init(key(0)), F={feat}"
    return params, cfg, test, splits.get("val"), source


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        epilog="Config overrides: --section.key value (e.g. --model.width 64).",
    )
    ap.add_argument("--data", default=DEFAULT_DATA, help="a built dataset folder (test split)")
    ap.add_argument("--checkpoint", default=None, help="checkpoint.npz or a run folder")
    ap.add_argument("--pairs", type=int, default=0, help="first N test pairs (0: all)")
    ap.add_argument("--tau", type=float, default=None, help="default: eval.tau or 0.1")
    ap.add_argument("--val", action="store_true", help="choose τ on the val split")
    ap.add_argument("--embed-batch", type=int, default=64, help="embed_split's chunk size")
    ap.add_argument("--ransac-iters", type=int, default=None, help="default: PoseOptions")
    ap.add_argument("--min-time", type=float, default=5.0, help="s of warm round-robin calls")
    ap.add_argument("--min-reps", type=int, default=5, help="warm calls of each, at least")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--skip",
        nargs="*",
        default=[],
        choices=OPTIONAL,
        help="programs not to time (E, C, P and F0 always run)",
    )
    ap.add_argument("--out", default=None, help="write pose_overhead.json here")
    args, rest = ap.parse_known_args(argv)

    info = machine_info()
    print(f"cpu: {info['cpu']} ({info['cores']} cores, 1-min load {info['load_avg_1m']})")
    print(f"jax {info['jax']}, numpy {info['numpy']}, device {info['device']}")
    params, cfg, test, val, source = _build(args, rest)
    n = test.size
    sh = cfg.sharing
    budgets = coid_eval.round_budgets(sh.budget, sh.rounds, sh.k_max)  # [R]
    b = jnp.asarray(budgets[None])  # [1, R]: one operating point
    kw = coid_eval.match_options(cfg.eval.matcher, cfg.eval.scale)
    items = tuple(sorted(kw.items()))
    opts = pose_eval.PoseOptions()
    if args.ransac_iters:
        opts = opts._replace(iters=args.ransac_iters)
    key = jax.random.key(args.seed)

    traces0 = {
        "E": embedding.embed_traces(cfg.model),
        "F": pose_eval.n_traces(),
        **{k: tracing.traces(_key(k)) for k in ("P", "P_eval", "F0")},
    }

    # E: the embed program on one device-resident chunk of the size embed_split uses
    chunk = min(int(args.embed_batch), 1 << (n - 1).bit_length())
    part = test.take(np.arange(chunk) % n)
    ego, col = part.ego, part.collab  # host arrays, as embed_split passes them
    embed_fn = embedding._embed_program(cfg.model)
    setup = {}  # name: (first-call s, XLA compiles) of the calls that compile E and F0
    pairs, *setup["E_split"] = _first_call(
        embedding.embed_split, params, cfg.model, test, args.embed_batch
    )

    if args.tau is not None:
        tau, tau_source = float(args.tau), "--tau"
    elif cfg.eval.tau is not None:
        tau, tau_source = float(cfg.eval.tau), "eval.tau"
    elif val is not None:
        vp = embedding.embed_split(params, cfg.model, val, args.embed_batch)
        ch = coid_eval.choose_tau(vp, budgets, sh.policy, seed=args.seed, k_max=sh.k_max,
                                  lam=sh.lam, **kw)  # fmt: skip
        tau, tau_source = float(ch.tau), "val (best pooled F1)"
    else:
        tau, tau_source = coid_eval.DEFAULT_TAU, "default"
    tau_a = jnp.float32(tau)
    print(
        f"data: {args.data} test, {n} pairs, O={test.ego.mask.shape[-1]} slots, "
        f"T={test.ego.mask.shape[1]}; model: {source} {cfg.model}"
    )
    print(
        f"operating point: k={budgets.tolist()} per round, R={sh.rounds}, policy "
        f"{sh.policy}, τ={tau:.4g} ({tau_source}), matcher {kw}; pose {opts}"
    )

    has_poses = test.ego_pose is not None and test.col_pose is not None
    if not has_poses:  # the solve does not read them; only the error and fusion metrics do
        zeros = np.zeros((n, 4))
        test = test._replace(ego_pose=zeros, col_pose=zeros)
        print(
            "note: this dataset has no ground-truth poses (built before they were saved): "
            "identity poses stand in; the timing is unaffected (static shapes), the pose "
            "success and fusion numbers are meaningless"
        )
    inputs = pose_eval.pose_inputs(test)
    sweep_fn = coid_eval._sweep_program(int(b.shape[1]), sh.policy, sh.k_max, float(sh.lam), items)
    fused_fn = pose_eval._program(sh.policy, sh.k_max, float(sh.lam), opts, None, items)
    twin_fn = coid_rounds_program(sh.policy, sh.k_max, float(sh.lam), items)
    solve_fn, peval_fn = solve_program(opts), eval_program(opts)
    traces0["C"] = sweep_fn.n_traces()

    # the final round's matches and the RANSAC keys of pose_eval (fold_in(pair key, 1))
    (m_all, recv_all), *setup["F0"] = _first_call(twin_fn, pairs, b, key, tau_a)
    last = lambda x: x[:, 0, -1]  # noqa: E731
    m_last, recv_last = jax.tree.map(last, m_all), last(recv_all)
    rkeys = jax.vmap(lambda k: jax.random.fold_in(k, 1))(jax.random.split(key, n))

    calls = {
        "E": lambda: embed_fn(params, ego, col),
        "E_split": lambda: embedding.embed_split(params, cfg.model, test, args.embed_batch),
        "C": lambda: sweep_fn(pairs, b, key, tau_a),
        "P": lambda: solve_fn(inputs, m_last, recv_last, rkeys),
        "P_eval": lambda: peval_fn(pairs, inputs, recv_last, m_last, rkeys),
        "F": lambda: fused_fn(pairs, inputs, b, key, tau_a),
        "F0": lambda: twin_fn(pairs, b, key, tau_a),
    }
    names = [k for k in NAMES if k not in args.skip]
    calls = {k: calls[k] for k in names}
    # (s, XLA compiles) of the call that compiled each program: E_split's (which also
    # compiled E: E's own first call must compile nothing more) and F0's came before
    first = {name: _first_call(fn)[1:] for name, fn in calls.items()}
    e_extra = first["E"][1]
    first |= setup
    first["E"] = (setup["E_split"][0], setup["E_split"][1] + e_extra)
    with CompileEvents() as warm:  # the steady state must compile nothing
        samples = warm_calls(calls, min_time=args.min_time, min_reps=args.min_reps)
    traces = {
        "E": embedding.embed_traces(cfg.model),
        "C": sweep_fn.n_traces(),
        "F": pose_eval.n_traces(),
        **{k: tracing.traces(_key(k)) for k in ("P", "P_eval", "F0")},
    }
    traces = {k: traces[k] - traces0[k] for k in traces}
    traces["E_split"] = traces["E"]  # one program
    jit_fns = {"E": embed_fn, "E_split": embed_fn, "C": sweep_fn, "P": solve_fn}
    jit_fns |= {"P_eval": peval_fn, "F": fused_fn, "F0": twin_fn}
    per_call = {k: n for k in NAMES} | {"E": chunk}  # pairs per call
    per_pair = {k: np.asarray(samples[k]) / per_call[k] for k in names}  # s per pair
    med = {k: float(np.median(v)) for k, v in per_pair.items()}
    # the call each compile happened in: E's in embed_split's first (whole split) call
    comp_s = {k: float(np.median(samples[k])) for k in names}
    comp_s["E"] = float(np.median(samples["E_split"])) if "E_split" in names else 0.0

    rows = []
    for name in names:
        s = np.asarray(samples[name])
        rows.append(
            dict(
                name=name,
                what=WHAT[name],
                pairs_per_call=per_call[name],
                median_s=float(np.median(s)),
                us_per_pair=med[name] * 1e6,
                pairs_per_s=1.0 / med[name],
                first_call_s=first[name][0],
                compile_s=max(first[name][0] - comp_s[name], 0.0),
                xla_compiles_first=int(first[name][1]),
                reps=int(s.size),
                iqr_rel=float((np.percentile(s, 75) - np.percentile(s, 25)) / np.median(s)),
                traces=int(traces[name]),
                jit_cache=_cache_size(jit_fns[name]),
            )
        )

    ec = med["E"] + med["C"]
    ratios = {
        "P/(E+C)": med["P"] / ec,
        "P/C": med["P"] / med["C"],
        "E/C": med["E"] / med["C"],
    }
    if "P_eval" in names:
        ratios |= {"P_eval/(E+C)": med["P_eval"] / ec, "P_eval/C": med["P_eval"] / med["C"]}
    if "F" in names:
        ratios |= {
            "(F-F0)/(E+C)": (med["F"] - med["F0"]) / ec,
            "(F-F0)/R/(E+C)": (med["F"] - med["F0"]) / sh.rounds / ec,
            "(F-F0)/F0": (med["F"] - med["F0"]) / med["F0"],
        }
    if "E_split" in names:
        ratios["P/(E_split+C)"] = med["P"] / (med["E_split"] + med["C"])
    # the same ratio within each round (one call of each program: the same load for all)
    r_ec = per_pair["P"] / (per_pair["E"] + per_pair["C"])
    per_round = {"P/(E+C)": [float(x) for x in np.percentile(r_ec, [0, 25, 50, 75, 100])]}

    # sanity: F0 -> P reproduces the fused program's last round; the pose success
    est = jax.tree.map(np.asarray, solve_fn(inputs, m_last, recv_last, rkeys))
    n_corr = np.asarray(pose_eval.putative(m_last, recv_last, opts).matched).sum(-1)
    sanity = dict(
        corr_per_pair=float(n_corr.mean()),
        inliers_per_pair=float(est.n_inliers.mean()),
        no_estimate=float(1.0 - est.ok.mean()),
        ground_truth_poses=bool(has_poses),
    )
    if "F" in names:
        fused = jax.tree.map(lambda x: np.asarray(x)[:, 0, -1], calls["F"]())
        summ = pose_summary(fused.t_err, fused.yaw_err, fused.ok)
        sanity |= dict(
            corr_agree=float(np.mean(n_corr == fused.n_corr)),
            inliers_agree=float(np.mean(est.n_inliers == fused.n_inliers)),
            ok_agree=float(np.mean(est.ok == fused.ok)),
            pose_success=summ.success_rate,
            median_t_err_m=_finite(summ.median_t_err),  # None: no pair has an estimate
        )
    info["load_avg_1m_end"] = round(os.getloadavg()[0], 2)

    cols = [
        ("name", "", ""),
        ("what", "what", ""),
        ("pairs_per_call", "pairs/call", "d"),
        ("us_per_pair", "µs / pair", ".1f"),
        ("pairs_per_s", "pairs / s", ",.0f"),
        ("compile_s", "compile s", ".2f"),
        ("reps", "reps", "d"),
        ("iqr_rel", "IQR / median", ".2f"),
        ("traces", "traces", "d"),
        ("jit_cache", "jit cache", ""),
    ]
    print(md_table(rows, cols))
    for k, v in ratios.items():
        print(f"{k:>16} = {v:.4f}")
    q = per_round["P/(E+C)"]
    print(
        f"P/(E+C) in each of the {r_ec.size} rounds: min {q[0]:.4f}, quartiles {q[1]:.4f} / "
        f"{q[2]:.4f} / {q[3]:.4f}, max {q[4]:.4f}"
    )
    met = ratios["P/(E+C)"] <= TARGET
    print(
        f"target P/(E+C) <= {TARGET:.2f}: {'met' if met else 'MISSED'} "
        f"({ratios['P/(E+C)'] * 100:.1f} %)"
    )
    line = (
        f"sanity: {sanity['corr_per_pair']:.2f} correspondences, "
        f"{sanity['inliers_per_pair']:.2f} inliers per pair, no estimate "
        f"{sanity['no_estimate']:.3f}"
    )
    if "F" in names:
        line += (
            "; F0 -> P agrees with F's last round on {corr_agree:.3f} / {inliers_agree:.3f} /"
            " {ok_agree:.3f} of pairs (corr / inliers / ok); pose success {pose_success:.3f}"
        ).format(**sanity)
    print(line + ("" if has_poses else " (no ground-truth poses: success meaningless)"))
    print(
        f"traces per program: {dict((r['name'], r['traces']) for r in rows)}; XLA compiles "
        f"during the {sum(len(v) for v in samples.values())} warm calls: {warm.n}"
    )
    if any(r["traces"] > 1 for r in rows) or warm.n:
        print("warning: a program was traced or compiled more than once", file=sys.stderr)
    print(f"1-min load: {info['load_avg_1m']} at the start, {info['load_avg_1m_end']} at the end")

    if args.out:
        payload = dict(
            machine=info,
            args=vars(args),
            overrides=rest,
            setup=dict(
                data=str(args.data),
                split="test",
                pairs=n,
                slots=int(test.ego.mask.shape[-1]),
                window=int(test.ego.mask.shape[1]),
                embed_chunk=chunk,
                model_source=source,
                model=config_lib.to_dict(cfg)["model"],
                budgets=budgets.tolist(),
                rounds=int(sh.rounds),
                policy=sh.policy,
                tau=tau,
                tau_source=tau_source,
                matcher=kw,
                pose_options=opts._asdict(),
            ),
            rows=rows,
            ratios=ratios,
            per_round_quantiles=per_round,
            target=dict(ratio="P/(E+C)", max=TARGET, value=ratios["P/(E+C)"], met=bool(met)),
            sanity=sanity,
            warm_xla_compiles=int(warm.n),
        )
        print(f"wrote {write_json('pose_overhead.json', payload, args.out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
