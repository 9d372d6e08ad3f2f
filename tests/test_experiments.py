"""The experiment scripts run end to end (tiny sizes; the full quick runs are slow), as
thin scripts: no sys.path edits, nothing run at import, their sizes config values.

The smoke tests call each script's `main` in this process (`_scripts.call`) on one work
folder (`work`): the first one simulates the tiny normal-1 runs and builds the dataset,
the others find them cached, as a user's second experiment does, and the programs one
script compiled serve the next."""

import importlib.util
import subprocess
import sys

import numpy as np
import pytest
from _scripts import ROOT, call, rows, run

from acoid_jax import config

SCRIPTS = sorted((ROOT / "experiments").glob("*.py"))


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """The smoke tests' shared --work folder: logs, datasets and run folders."""
    return tmp_path_factory.mktemp("work")


@pytest.fixture(scope="module")
def table1_quick(work, tmp_path_factory):
    """A smaller smoke version of `table1.py --quick` (one scenario, three methods): its
    output folder; ours' run folder stays in `work` for the scripts that load it."""
    out = tmp_path_factory.mktemp("table1")
    with pytest.MonkeyPatch.context() as mp:
        call(
            "table1.py",
            *("--quick", "--scenarios", "normal-1", "--methods", "ours,ours_ne,gcn_gm"),
            *("--seconds", "6", "--steps", "3", "--baseline-steps", "3"),
            *("--work", work, "--out", out),
            monkeypatch=mp,
            capsys=None,
        )
    return out


def test_table1_smoke(table1_quick):
    got = rows(table1_quick / "table1-quick.csv")
    refs = ["ref_appearance", "ref_appearance_mean"]
    floor = got.pop()
    assert [r["method"] for r in got] == ["ours", "ours_ne", *refs, "gcn_gm"]
    assert floor["method"] == "appearance_nn_floor" and 0.0 <= float(floor["f1"]) <= 1.0
    for r in got:
        for k in ("precision", "recall", "f1"):
            assert 0.0 <= float(r[k]) <= 1.0
        assert float(r["bis"]) >= 0.0 or r["bis"] == "nan"
        if r["method"] != "gcn_gm":  # ours and the references carry the diagnostics
            assert 0.0 <= float(r["node_acc"]) <= 1.0 and 0.0 <= float(r["retrieval_auc"]) <= 1
    md = (table1_quick / "table1-quick.md").read_text()
    assert "| ours |" in md and "appearance NN" in md
    assert "| ref_appearance_mean |" in md and "node acc" in md


@pytest.mark.slow
def test_table1_quick_all_scenarios(tmp_path):
    run(
        "table1.py",
        "--quick",
        "--work",
        str(tmp_path / "w"),
        "--out",
        str(tmp_path / "r"),
        timeout=3600,
    )
    got = rows(tmp_path / "r" / "table1-quick.csv")
    assert {r["scenario"] for r in got} == {"normal-1", "normal-2", "normal-3", "crowd"}
    assert len(got) == 4 * (5 + 2 + 1)  # 5 methods, the 2 learning-free references, the floor


@pytest.mark.slow
def test_figures_quick(tmp_path):
    for script in ("fig4_bandwidth.py", "fig5_temporal.py", "fig5_prepass.py"):
        run(
            script,
            "--quick",
            "--work",
            str(tmp_path / "w"),
            "--out",
            str(tmp_path / "r"),
            timeout=3600,
        )
    assert len(rows(tmp_path / "r" / "fig4_bandwidth-quick.csv")) == 3 * 4 * 3  # + reference
    # a finished run of ours and DGMC's run folder are reused: the same figure again
    runs = tmp_path / "w" / "runs" / "fig4_bandwidth-quick"
    out = run(
        "fig4_bandwidth.py",
        *("--quick", "--work", str(tmp_path / "w"), "--out", str(tmp_path / "r")),
        *("--ours-run", str(runs / "ours-s0"), "--dgmc-run", str(runs / "dgmc-s0")),
        *("--tag", "again"),
    )
    assert "trained" in out
    assert rows(tmp_path / "r" / "again.csv") == rows(tmp_path / "r" / "fig4_bandwidth-quick.csv")
    assert [r["window"] for r in rows(tmp_path / "r" / "fig5_temporal-quick.csv")] == ["1", "3"]
    mean = rows(tmp_path / "r" / "fig5_temporal-quick-mean.csv")
    assert [(r["window"], r["seeds"]) for r in mean] == [("1", "1"), ("3", "1")]
    assert {r["query_nodes"] for r in rows(tmp_path / "r" / "fig5_prepass-quick.csv")} == {
        "random",
        "retrieved",
    }


@pytest.mark.slow  # a settings study's smoke test: docs/testing.md
def test_val_study_smoke(work, tmp_path, monkeypatch, capsys):
    """Variants are scored on the validation run, one row per variant and seed."""
    common = ("--quick", "--scenario", "normal-1", "--seeds", "0", "--seconds", "6")
    common += ("--steps", "3", "--work", work, "--out", tmp_path / "r")
    out = call(
        "val_study.py",
        *common,
        "base=",
        "short=--train.steps 2",  # the model of base: its step programs again
        monkeypatch=monkeypatch,
        capsys=capsys,
    )
    got = rows(tmp_path / "r" / "val_study-normal-1.csv")
    assert [(r["variant"], r["overrides"]) for r in got] == [
        ("base", ""),
        ("short", "--train.steps 2"),
    ]
    for r in got:
        assert 0.0 <= float(r["ours_f1"]) <= 1.0 and 0.0 <= float(r["ours_ne_f1"]) <= 1.0
    assert '"variant": "short"' in out
    # a baseline's variants are settings of its Config, BDGM's rejection chosen on val
    out = call(
        "val_study.py",
        *common,
        *("--method", "bdgm", "--tag", "bdgm"),
        "base=",
        "pyg=init=pyg",  # other initial params, the model of base
        monkeypatch=monkeypatch,
        capsys=capsys,
    )
    got = rows(tmp_path / "r" / "val_study-bdgm.csv")
    assert [r["variant"] for r in got] == ["base", "pyg"]
    for r in got:
        assert 0.0 <= float(r["f1"]) <= 1.0 and 0.0 <= float(r["node_acc"]) <= 1.0
        assert 0.0 < float(r["reject_threshold"]) <= 1.0


def test_val_study_baseline_settings_are_typed_by_the_config(monkeypatch):
    """A baseline variant's FIELD=VALUE settings take the types of its Config's defaults;
    an unknown field or a value of the wrong type is a clear error."""
    monkeypatch.syspath_prepend(str(ROOT / "experiments"))
    spec = importlib.util.spec_from_file_location("vs", ROOT / "experiments" / "val_study.py")
    V = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(V)
    got = V.baseline_options("bdgm", ["pseudo=polar", "mc_samples=2", "cat=false"])
    assert got == {"pseudo": "polar", "mc_samples": 2, "cat": False}
    assert V.baseline_options("bdgm", ["dropout=0.5"]) == {"dropout": 0.5}
    with pytest.raises(SystemExit, match="gcn_gm: expected FIELD=VALUE of"):
        V.baseline_options("gcn_gm", ["nope=1"])
    for bad in ("mc_samples=two", "cat=maybe", "cat=", "width"):
        with pytest.raises(SystemExit, match="bdgm: "):
            V.baseline_options("bdgm", [bad])


def test_learning_curve_of_a_baseline(work, tmp_path, monkeypatch, capsys):
    """A baseline's validation node accuracy every --eval-every steps, beside the
    learning-free references."""
    call(
        "learning_curve.py",
        *("--quick", "--scenarios", "normal-1", "--seconds", "6", "--method", "gcn_gm"),
        *("--baseline-steps", "4", "--eval-every", "2", "--tag", "lc"),
        *("--work", work, "--out", tmp_path / "r"),
        monkeypatch=monkeypatch,
        capsys=capsys,
    )
    got = rows(tmp_path / "r" / "learning_curve-lc.csv")
    assert [(r["step"], r["what"]) for r in got[:2]] == [("2", "gcn_gm"), ("4", "gcn_gm")]
    assert all(0.0 <= float(r["node_acc"]) <= 1.0 for r in got)
    assert len(got) == 2 + 2  # two evaluations, two references


def test_learning_curve_of_ours_goes_on_from_its_folder(work, tmp_path, monkeypatch, capsys):
    """Ours' curve evaluates every --eval-every steps; the same command with a larger
    --steps goes on from the run folder's checkpoint and the CSV holds every evaluation;
    a curve of other [train] settings under the same tag is an error, nothing written."""

    def curve(*flags):
        return call(
            "learning_curve.py",
            *("--quick", "--scenarios", "normal-1", "--seconds", "6", "--tag", "lco"),
            *("--eval-every", "2", *flags, "--work", work, "--out", tmp_path / "r"),
            monkeypatch=monkeypatch,
            capsys=capsys,
        )  # fmt: skip

    curve("--steps", "4")
    first = rows(tmp_path / "r" / "learning_curve-lco.csv")
    out = curve("--steps", "6")
    assert "going on from" in out and "AUC plateau from step" in out
    got = rows(tmp_path / "r" / "learning_curve-lco.csv")
    assert [r["step"] for r in got if r["what"] == "model"] == ["2", "4", "6"]
    assert got[:2] == first[:2]  # the first evaluations are the shorter run's rows
    with pytest.raises(SystemExit, match=r"another config \(train.seed"):
        curve("--steps", "8", "--seed", "1")
    assert len(rows(tmp_path / "r" / "learning_curve-lco.csv")) == len(got)


def test_scripts_edit_no_path_and_run_nothing_at_import():
    """Run as `python experiments/x.py`, a script finds `_common` in its own folder (as
    Python puts it on sys.path); importing every one changes no JAX setting."""
    assert SCRIPTS and not [p.name for p in SCRIPTS if "sys.path" in p.read_text()]
    names = [p.stem for p in SCRIPTS]
    code = (
        "import importlib, jax; before = jax.config.jax_compilation_cache_dir; "
        f"[importlib.import_module(m) for m in {names!r}]; "
        "assert jax.config.jax_compilation_cache_dir == before, 'compile cache set at import'"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT / "experiments", capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr[-3000:]


def _common():
    spec = importlib.util.spec_from_file_location("_common", ROOT / "experiments" / "_common.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_sizes_are_config_values(tmp_path):
    """The presets, --config FILE, --section.key and the shorthands make one Config;
    evaluation every train.steps unless set, a checkpoint every CHECKPOINT_EVERY at most;
    the runs from --train-runs."""
    C = _common()
    toml = tmp_path / "c.toml"
    toml.write_text("[model]\nheads = 2\nwidth = 8\n[train]\nsteps = 7\n")
    argv = ["--quick", "--config", str(toml), "--model.width", "16", "--steps", "5", "--seed", "3"]
    p = C.experiment_parser("x")
    p.add_argument("--seed", type=int)
    args = C.parse(p, argv)
    assert args.seed == 3 and args.quick
    cfg = C.scenario_config("normal-2", args, logs=tmp_path / "l", cache=tmp_path / "c")
    assert (cfg.model.heads, cfg.model.width, cfg.train.steps) == (2, 16, 5)
    assert cfg.train.eval_every == cfg.train.checkpoint_every == 5
    assert cfg.sim.seconds == C.QUICK["sim.seconds"] and cfg.sim.scenario == "normal-2"
    assert (cfg.data.train_seeds, cfg.data.val_seeds, cfg.data.test_seeds) == ((0,), (1,), (2,))
    assert C.fit_options(args) == {"steps": C.QUICK["train.steps"], "lr": C.QUICK["train.lr"]}
    more = C.parse(C.experiment_parser("x"), ["--train-runs", "3", "--train.eval_every=4"])
    cfg = C.scenario_config("crowd", more, logs=tmp_path, cache=tmp_path)
    assert cfg.data.train_seeds == (0, 1, 2) and cfg.data.test_seeds == (4,)
    assert cfg.train.eval_every == 4
    assert cfg.train.checkpoint_every == min(C.SIZES["train.steps"], C.CHECKPOINT_EVERY)
    assert cfg.model.width == C.SIZES["model.width"]
    bad = C.parse(C.experiment_parser("x"), ["--model.nope", "1"])
    with pytest.raises(config.ConfigError, match="nope"):
        C.scenario_config("crowd", bad, logs=tmp_path, cache=tmp_path)


def test_sizes_name_the_built_datasets(tmp_path):
    """A note's sizes say which scenarios came from built datasets, whose runs are not
    the simulated sim.seconds and train runs."""
    C = _common()
    p = C.experiment_parser("x")
    C.add_datasets_flag(p)
    plain = C.parse(p, [])
    cfg = C.scenario_config("crowd", plain, logs=tmp_path, cache=tmp_path)
    assert "built datasets" not in C.describe(cfg, plain)
    built = C.parse(p, ["--data", "crowd=data/cache/crowd-x"])
    text = C.describe(cfg, built)
    assert "built datasets crowd=data/cache/crowd-x" in text and "train runs=" in text


def test_welch_against_known_values():
    """Student t's two-sided p at the textbook 5 % points; Welch on a hand-made case."""
    C = _common()
    for t, df in ((2.776445, 4), (2.228139, 10), (12.706205, 1), (-2.776445, 4)):
        assert abs(C.student_t_two_sided_p(t, df) - 0.05) < 1e-6
    assert (
        C.student_t_two_sided_p(0.0, 3) == 1.0 and abs(C.student_t_two_sided_p(1, 1) - 0.5) < 1e-12
    )
    # a = 1, 2, 3 (var 1), b = 4, 5, 7 (var 7/3): se^2 = 1/3 + 7/9, df = se^4 / (...)
    w = C.welch([1, 2, 3], [4, 5, 7])
    se2 = 1 / 3 + 7 / 9
    assert abs(w.diff + 10 / 3) < 1e-12 and abs(w.t - (-10 / 3) / se2**0.5) < 1e-12
    assert abs(w.df - se2**2 / ((1 / 3) ** 2 / 2 + (7 / 9) ** 2 / 2)) < 1e-12
    assert 0.034 < w.p < 0.0507  # between the df = 4 and df = 3 p of |t| = 3.16
    one = C.welch([0.5], [0.1, 0.2])
    assert abs(one.diff - 0.35) < 1e-12 and all(x != x for x in one[1:])  # NaN: one seed


def _table1(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "experiments"))
    spec = importlib.util.spec_from_file_location("table1", ROOT / "experiments" / "table1.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    monkeypatch.setattr(module.pipeline, "splits", lambda *a, **k: {})  # no simulation
    return module


def test_table1_parts_resume_and_merge(tmp_path, monkeypatch):
    """Table I is made of parts: each is written when it finishes, a rerun does only the
    missing ones, `--merge` runs none, and the table (mean ± std, Welch's t) is built
    from every finished part."""
    T = _table1(monkeypatch)
    calls = []

    def fake_part(scen, what, seed, cfg, splits, methods, args, work, tag):
        calls.append((scen, what, seed))
        head = {"scenario": scen, "seed": -1 if seed is None else seed}
        if what == "floor":
            return [{**head, "method": T.FLOOR, "precision": 0.4, "recall": 0.3, "f1": 0.35}]
        vals = {"ours": 0.5, "ours_ne": 0.4, "gcn_gm": 0.3}
        names = ["ours", "ours_ne"] if what == "ours" else [what]
        if what == "references":
            names, seed = ["ref_appearance", "ref_appearance_mean"], 0
        out = []
        for m in names:
            v = vals.get(m, 0.2) + 0.01 * seed + (0.002 * seed * seed if m == "ours" else 0)
            row = dict(precision=v, recall=v, f1=v, bis=2 * v, tau=0.5, node_acc=v)
            out.append({**head, "method": m, **row})
        return out

    monkeypatch.setattr(T, "run_part", fake_part)
    out = tmp_path / "r"
    where = ["--out", str(out), "--work", str(tmp_path / "w")]
    what = ["--scenarios", "normal-1", "--methods", "ours,ours_ne,gcn_gm"]
    argv = [*what, "--seeds", "0,1", *where]
    assert T.main(argv) == 0
    assert sorted(calls, key=str) == sorted(
        [("normal-1", w, s) for w in ("ours", "gcn_gm") for s in (0, 1)]
        + [("normal-1", "floor", None), ("normal-1", "references", None)],
        key=str,
    )
    table = (out / "table1.md").read_text()
    assert len(list((out / "table1.parts").glob("*.csv"))) == 6

    calls.clear()
    assert T.main(argv) == 0 and calls == []  # every part finished: nothing runs
    assert (out / "table1.md").read_text().split("\n", 3)[3] == table.split("\n", 3)[3]
    (out / "table1.parts" / "normal-1-gcn_gm-s1.csv").unlink()
    assert T.main(argv) == 0 and calls == [("normal-1", "gcn_gm", 1)]
    calls.clear()
    assert T.main([*what, "--seeds", "0,1,2", "--merge", *where]) == 0
    assert calls == []

    got = rows(out / "table1.csv")
    assert len(got) == 1 + 2 + 2 * 3  # floor, references, 2 seeds x (ours, ours_ne, gcn_gm)
    md = (out / "table1.md").read_text()
    assert "| ours | 0.5060 ± 0.0085 | 0.5060 ± 0.0085 |" in md  # 0.5 and 0.512
    assert "| appearance NN (floor, all objects shared) | 0.4000 | 0.3000 | 0.3500 |" in md
    # ours 0.5, 0.512 vs gcn_gm 0.3, 0.31: diff 0.201, se^2 = (0.012^2 + 0.01^2) / 2 / 2
    t = 0.201 / ((0.012**2 / 2 + 0.01**2 / 2) / 2) ** 0.5
    assert f"| normal-1 | gcn_gm | 2 / 2 | +0.2010 | {t:.2f} |" in md


def test_table1_extend_goes_on_from_a_copy_of_the_other_tags_run(tmp_path, monkeypatch):
    """--extend TAG: ours' part starts from a copy of TAG's run folder (which stays as it
    was) where this tag has none, and this tag's own folder, once there, is kept."""
    T = _table1(monkeypatch)
    work = tmp_path / "w"
    src = work / "runs" / "short" / "normal-1-s1"
    src.mkdir(parents=True)
    (src / "checkpoint.npz").write_bytes(b"1600 steps")
    (src / "metrics.jsonl").write_text('{"step": 1}\n')
    seen = []
    monkeypatch.setattr(T.C, "ours_rows", lambda cfg, s, run, seed, **kw: seen.append(run) or {})
    args = T.parse(["--extend", "short", "--work", str(work)])
    T.run_part("normal-1", "ours", 1, None, {}, ["ours"], args, work, "long")
    dst = work / "runs" / "long" / "normal-1-s1"
    assert seen == [dst] and (dst / "checkpoint.npz").read_bytes() == b"1600 steps"
    assert (dst / "metrics.jsonl").read_text() == '{"step": 1}\n'
    (dst / "checkpoint.npz").write_bytes(b"4000 steps")  # what pipeline.fit would leave
    T.run_part("normal-1", "ours", 1, None, {}, ["ours"], args, work, "long")
    assert (dst / "checkpoint.npz").read_bytes() == b"4000 steps"
    assert (src / "checkpoint.npz").read_bytes() == b"1600 steps"
    T.run_part("normal-1", "ours", 2, None, {}, ["ours"], args, work, "long")  # none to copy
    assert seen[-1] == work / "runs" / "long" / "normal-1-s2" and not seen[-1].exists()


def test_fig5_temporal_keeps_finished_cells(tmp_path, monkeypatch):
    """Fig. 5 (left) is made in parts: rows already in its CSV (same T and seed) are kept,
    a later call trains only the missing cells, and the mean and std cover every row."""
    monkeypatch.syspath_prepend(str(ROOT / "experiments"))
    spec = importlib.util.spec_from_file_location("fig5", ROOT / "experiments" / "fig5_temporal.py")
    F = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(F)
    monkeypatch.setattr(F.pipeline, "splits", lambda *a, **k: {})  # no simulation
    trained = []

    def fake_rows(cfg, splits, run_dir, seed):
        t = cfg.data.window
        trained.append((t, seed))
        row = {m: float(10 * t + seed) for m in F.COLUMNS}
        return {"ours": row, "ref_appearance_mean": {m: 0.5 for m in F.COLUMNS}}

    monkeypatch.setattr(F.C, "ours_rows", fake_rows)
    where = ["--work", str(tmp_path / "w"), "--out", str(tmp_path / "r"), "--tag", "f5"]
    assert F.main(["--windows", "1,5", "--seeds", "0,1", *where]) == 0
    assert trained == [(1, 0), (1, 1), (5, 0), (5, 1)]
    trained.clear()
    assert F.main(["--windows", "3,5", "--seeds", "1", *where]) == 0
    assert trained == [(3, 1)]  # T = 5 seed 1 was kept
    got = [
        (int(r["window"]), int(r["seed"]), float(r["bis"])) for r in rows(tmp_path / "r" / "f5.csv")
    ]
    assert got == [(1, 0, 10.0), (1, 1, 11.0), (3, 1, 31.0), (5, 0, 50.0), (5, 1, 51.0)]
    mean = rows(tmp_path / "r" / "f5-mean.csv")
    assert [(r["window"], r["seeds"]) for r in mean] == [("1", "2"), ("3", "1"), ("5", "2")]
    assert float(mean[2]["bis_mean"]) == 50.5 and float(mean[1]["bis_std"]) == 0.0
    assert F.seeds_label([{"seeds": 2}, {"seeds": 3}]) == "2-3 seeds"


def test_fig4_bandwidth_seeds_resume_and_mean(tmp_path, monkeypatch):
    """Fig. 4 over several training seeds: one grid per method and seed in the CSV, their
    mean ± std in -mean.csv; a later call scores only the seeds not yet in the CSV; with
    several seeds a given run path must name its seed."""
    monkeypatch.syspath_prepend(str(ROOT / "experiments"))
    spec = importlib.util.spec_from_file_location(
        "fig4", ROOT / "experiments" / "fig4_bandwidth.py"
    )
    F = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(F)
    monkeypatch.setattr(F.pipeline, "splits", lambda *a, **k: {})  # no simulation
    scored = []

    def fake_grids(seed, cfg, splits, ks, args, work, tag):
        scored.append((seed, F.run_path(args.ours_run, seed)))
        k, r = ks.shape
        base = np.arange(k * r, dtype=float).reshape(k, r) / 100
        return {m: (base + 0.1 * i + seed / 10, 0.5) for i, m in enumerate(F.METHODS)}

    monkeypatch.setattr(F, "seed_grids", fake_grids)
    where = ["--work", str(tmp_path / "w"), "--out", str(tmp_path / "r"), "--tag", "f4"]
    grid = ["--max-budget", "3", "--max-rounds", "2"]
    assert F.main([*grid, "--seed", "1", "--ours-run", "runs/a", *where]) == 0
    assert scored == [(1, "runs/a")]
    scored.clear()
    with pytest.raises(SystemExit, match="seed"):
        F.main([*grid, "--seeds", "0,1", "--ours-run", "runs/a", *where])
    assert F.main([*grid, "--seeds", "0,1", "--ours-run", "runs/s{seed}", *where]) == 0
    assert scored == [(0, "runs/s0")]  # seed 1 was kept from the CSV
    got = rows(tmp_path / "r" / "f4.csv")
    assert len(got) == 3 * 2 * 3 * 2  # methods x seeds x budgets x rounds
    assert {(r["method"], r["seed"]) for r in got} == {(m, s) for m in F.METHODS for s in "01"}
    mean = {
        (r["method"], r["budget"], r["rounds"]): r for r in rows(tmp_path / "r" / "f4-mean.csv")
    }
    cell = mean[("ours", "3", "2")]  # base 0.05 + 0.1 (ours) + seeds 0.0 and 0.1
    assert float(cell["f1_mean"]) == pytest.approx(0.20) and cell["seeds"] == "2"
    assert float(cell["f1_std"]) == pytest.approx(np.std([0.15, 0.25], ddof=1), abs=1e-4)
    # a grid of another size is not the kept one: every seed is scored again
    scored.clear()
    assert F.main(["--max-budget", "2", "--max-rounds", "2", "--seeds", "0,1", *where]) == 0
    assert [s for s, _ in scored] == [0, 1]


POSE_ARGS = ("--scenarios", "normal-1", "--seeds", "0", "--seconds", "6", "--steps", "3")


def test_pose_noise_smoke(work, tmp_path, monkeypatch, capsys):
    """`pose_noise.py --quick` at tiny sizes: the test run simulated again at other noise
    levels keeps its traffic (same pairs at pose noise 0) and changes what is detected
    (more current-frame nodes without misses); a second call recomputes nothing."""
    args = [*POSE_ARGS, "--pose-noise", "0,1", "--detection-noise", "0"]
    args += ["--work", work, "--out", tmp_path / "r"]
    call("pose_noise.py", "--quick", *args, monkeypatch=monkeypatch, capsys=capsys)
    got = rows(tmp_path / "r" / "pose_noise-quick.csv")
    cells = {(r["axis"], float(r["level"]), r["method"]): r for r in got}
    assert len(got) == len(cells) == 6  # 3 (axis, level) x ours, random_sharing
    for r in got:
        assert 0.0 <= float(r["success_rate"]) <= 1.0 and int(r["pairs"]) > 0
    clean, exact, perfect = (cells[k + ("ours",)] for k in
                             (("pose", 1.0), ("pose", 0.0), ("detection", 0.0)))  # fmt: skip
    assert exact["pairs"] == clean["pairs"]  # the same traffic, other positions
    assert float(perfect["nodes_per_pair"]) > float(clean["nodes_per_pair"])
    noisy = sorted(p.name for p in (work / "logs").glob("*-[pd]n*.mcap"))
    test = "normal-1-s2-6s-camera-10hz"  # --quick: run 0 trains, 1 validates, 2 tests
    assert noisy == [f"{test}-dn0.mcap", f"{test}-pn0.mcap"]  # level 1: the test run itself
    md = (tmp_path / "r" / "pose_noise-quick.md").read_text()
    assert "## normal-1: pose noise" in md and "| ours / random |" in md
    if importlib.util.find_spec("matplotlib"):  # the plot extra
        assert (tmp_path / "r" / "pose_noise-quick.png").stat().st_size > 0
    printed = call("pose_noise.py", "--quick", *args, monkeypatch=monkeypatch, capsys=capsys)
    assert "simulating" not in printed and rows(tmp_path / "r" / "pose_noise-quick.csv") == got


@pytest.mark.slow  # a settings study's smoke test: docs/testing.md
def test_pose_ransac_smoke(work, table1_quick, tmp_path, monkeypatch, capsys):
    """RANSAC's settings scored on the validation run with Table I's finished model: one
    row per setting, ours and random sharing; a run folder that is not there stops it."""
    args = ["--quick", "--scenarios", "normal-1", "--seconds", "6", "--steps", "3"]
    args += ["--runs", "table1-quick", "--inlier-m", "1,2", "--putative", "matched,received"]
    args += ["--work", work, "--out", tmp_path]
    out = call("pose_ransac.py", *args, monkeypatch=monkeypatch, capsys=capsys)
    got = rows(tmp_path / "pose_ransac-quick.csv")
    assert [(r["putative"], r["inlier_m"], r["min_inliers"]) for r in got] == [
        (q, m, "3") for q in ("matched", "received") for m in ("1.0", "2.0")
    ]
    for r in got:
        assert 0.0 <= float(r["ours_success"]) <= 1.0 and 0.0 <= float(r["random_success"]) <= 1
    assert "Best mean ours success on validation" in out
    with pytest.raises(SystemExit, match="--runs"):
        call("pose_ransac.py", *args[:-4], "--runs", "nope", "--work", work, "--out", tmp_path,
             monkeypatch=monkeypatch, capsys=capsys)  # fmt: skip


@pytest.mark.slow  # a settings study's smoke test: docs/testing.md
def test_pose_bound_smoke(work, table1_quick, tmp_path, monkeypatch, capsys):
    """Ours, random sharing, the covisible-first oracle and every node shared, with Table
    I's finished model: the three selectors send as many nodes, the oracle receives at
    least as many covisible ones as either, "all" receives every covisible node; a run
    folder that is not there stops it."""
    args = ["--quick", "--scenarios", "normal-1", "--seconds", "6", "--steps", "3"]
    args += ["--runs", "table1-quick", "--work", work, "--out", tmp_path]
    out = call("pose_bound.py", *args, monkeypatch=monkeypatch, capsys=capsys)
    got = rows(tmp_path / "pose_bound-quick.csv")
    assert [(r["putative"], r["selector"]) for r in got] == [
        (q, s) for q in ("matched", "received") for s in ("ours", "random", "oracle", "all")
    ]
    for q in ("matched", "received"):
        by = {r["selector"]: r for r in got if r["putative"] == q}
        f = {s: {k: float(v) for k, v in r.items() if k in ("success_rate", "sent",
             "covisible_received", "covisible")} for s, r in by.items()}  # fmt: skip
        assert all(0.0 <= x["success_rate"] <= 1.0 for x in f.values())
        assert f["ours"]["sent"] == f["random"]["sent"] == f["oracle"]["sent"] > 0
        assert f["all"]["sent"] >= f["oracle"]["sent"]
        cov = f["all"]["covisible"]
        assert f["all"]["covisible_received"] == cov > 0
        for s in ("ours", "random"):
            assert f[s]["covisible_received"] <= f["oracle"]["covisible_received"] <= cov
    assert "| oracle |" in out
    with pytest.raises(SystemExit, match="--runs"):
        call("pose_bound.py", *args[:-6], "--runs", "nope", "--work", work, "--out", tmp_path,
             monkeypatch=monkeypatch, capsys=capsys)  # fmt: skip


def test_pose_split_val_scores_a_baseline_on_validation(work, table1_quick, tmp_path,
                                                         monkeypatch, capsys):  # fmt: skip
    """`pose.py --split val` for a baseline: Table I's finished GCN-GM is loaded (nothing
    trained), τ is the one chosen on val either way, and the row scores the validation
    run (its size), where `--split test` reproduces Table I's test F1."""
    folders = sorted(p.name for p in (work / "runs" / "table1-quick").iterdir())
    got = {}
    for split in ("val", "test"):
        args = [*POSE_ARGS, "--baseline-steps", "3", "--methods", "gcn_gm", "--split", split]
        args += ["--runs", "table1-quick", "--work", work, "--out", tmp_path / split]
        call("pose.py", "--quick", *args, monkeypatch=monkeypatch, capsys=capsys)
        (got[split],) = rows(tmp_path / split / "pose-quick.csv")
    assert sorted(p.name for p in (work / "runs" / "table1-quick").iterdir()) == folders
    sizes = {s: len(np.load(next((work / "cache").glob(f"normal-1-*/{s}.npz")))["run"])
             for s in ("val", "test")}  # fmt: skip
    assert sizes["val"] != sizes["test"]  # else the check below could not tell them apart
    assert {s: int(r["pairs"]) for s, r in got.items()} == sizes
    assert got["val"]["tau"] == got["test"]["tau"]
    (table,) = [r for r in rows(table1_quick / "table1-quick.csv") if r["method"] == "gcn_gm"]
    assert float(got["test"]["f1"]) == pytest.approx(float(table["f1"]), abs=1e-6)


def test_pose_ransac_best_setting_and_bad_grids(monkeypatch):
    """The best mean ours success over scenarios and seeds; ties keep the default's
    setting; a grid that is not numbers, or a threshold <= 0, is a clear error."""
    from _scripts import load

    R = load("pose_ransac.py", monkeypatch)
    rows_ = [
        {"inlier_m": m, "min_inliers": 3, "ours_success": s}
        for m, s in ((0.5, 0.2), (1.0, 0.4), (2.0, 0.4), (0.5, 0.3), (1.0, 0.3), (2.0, 0.5))
    ]
    assert R.best(rows_) == (2.0, 3, "matched", pytest.approx(0.45))  # no column: matched
    default = R.PoseOptions().inlier_m
    own = R.PoseOptions().putative
    tie = [{"inlier_m": m, "min_inliers": 3, "putative": own, "ours_success": 0.5}
           for m in (0.5, default)]  # fmt: skip
    assert R.best(tie)[:2] == (default, 3)  # the default's setting
    both = [{"inlier_m": 3.0, "min_inliers": 3, "putative": q, "ours_success": s}
            for q, s in (("matched", 0.4), ("received", 0.5))]  # fmt: skip
    assert R.best(both)[2:] == ("received", pytest.approx(0.5))
    p = R.parse(["--runs", "x", "--inlier-m", "1,2", "--min-inliers", "3,4"])
    assert [(o.inlier_m, o.min_inliers) for o in R.settings(p)] == [(1, 3), (2, 3), (1, 4), (2, 4)]
    p = R.parse(["--runs", "x", "--inlier-m", "3", "--putative", "matched,received"])
    assert [o.putative for o in R.settings(p)] == ["matched", "received"]
    for bad in (["--inlier-m", "0"], ["--inlier-m", "a"], ["--min-inliers", "1"]):
        with pytest.raises(SystemExit, match="inlier"):
            R.settings(R.parse(["--runs", "x", *bad]))
    with pytest.raises(SystemExit, match="putative"):
        R.settings(R.parse(["--runs", "x", "--putative", "matched,all"]))
