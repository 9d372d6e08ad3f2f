"""The experiment scripts run end to end (tiny sizes; the full quick runs are slow)."""

import csv
import subprocess
import sys
from pathlib import Path

import pytest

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


def test_table1_smoke(tmp_path):
    """A smaller smoke version of `table1.py --quick`: one scenario, three methods."""
    run(
        "table1.py",
        "--quick",
        "--scenarios",
        "normal-1",
        "--methods",
        "ours,ours_ne,gcn_gm",
        "--seconds",
        "6",
        "--steps",
        "3",
        "--baseline-steps",
        "3",
        "--work",
        str(tmp_path / "w"),
        "--out",
        str(tmp_path / "r"),
    )
    got = rows(tmp_path / "r" / "table1-quick.csv")
    refs = ["ref_appearance", "ref_appearance_mean"]
    assert [r["method"] for r in got] == ["ours", "ours_ne", *refs, "gcn_gm"]
    for r in got:
        for k in ("precision", "recall", "f1"):
            assert 0.0 <= float(r[k]) <= 1.0
        assert float(r["bis"]) >= 0.0 or r["bis"] == "nan"
        if r["method"] != "gcn_gm":  # ours and the references carry the diagnostics
            assert 0.0 <= float(r["node_acc"]) <= 1.0 and 0.0 <= float(r["retrieval_auc"]) <= 1
    md = (tmp_path / "r" / "table1-quick.md").read_text()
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
    assert len(got) == 4 * (5 + 2)  # 5 methods and the 2 learning-free references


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
    assert len(rows(tmp_path / "r" / "fig4_bandwidth-quick.csv")) == 2 * 4 * 3
    assert [r["window"] for r in rows(tmp_path / "r" / "fig5_temporal-quick.csv")] == ["1", "3"]
    mean = rows(tmp_path / "r" / "fig5_temporal-quick-mean.csv")
    assert [(r["window"], r["seeds"]) for r in mean] == [("1", "1"), ("3", "1")]
    assert {r["query_nodes"] for r in rows(tmp_path / "r" / "fig5_prepass-quick.csv")} == {
        "random",
        "retrieved",
    }


def test_val_study_smoke(tmp_path):
    """Variants are scored on the validation run, one row per variant and seed."""
    out = run(
        "val_study.py",
        "--quick",
        "--scenario",
        "normal-1",
        "--seeds",
        "0",
        "--seconds",
        "6",
        "--steps",
        "3",
        "--work",
        str(tmp_path / "w"),
        "--out",
        str(tmp_path / "r"),
        "base=",
        "pool1=--model.pool_ratio 1.0",
    )
    got = rows(tmp_path / "r" / "val_study-normal-1.csv")
    assert [(r["variant"], r["overrides"]) for r in got] == [
        ("base", ""),
        ("pool1", "--model.pool_ratio 1.0"),
    ]
    for r in got:
        assert 0.0 <= float(r["ours_f1"]) <= 1.0 and 0.0 <= float(r["ours_ne_f1"]) <= 1.0
    assert '"variant": "pool1"' in out
