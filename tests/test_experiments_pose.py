"""experiments/pose.py end to end (tiny sizes), in a subprocess as a user runs it
(pose_noise.py's smoke test shares test_experiments' work folder)."""

import csv
import importlib.util

import pytest
from _scripts import rows, run

POSE_ARGS = ("--scenarios", "normal-1", "--seeds", "0", "--seconds", "6", "--steps", "3")


def test_pose_resumes_from_its_csv(tmp_path):
    """Rows already in the CSV are kept and not recomputed (no simulation, no training):
    the Markdown is rebuilt from them, with the targets' table."""
    out = tmp_path / "r"
    out.mkdir()
    fields = ["scenario", "method", "seed", "success_rate", "no_estimate_rate", "success_grid"]
    with open(out / "pose-quick.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fields)
        w.writeheader()
        for method, succ in (("ours", 0.6), ("random_sharing", 0.2), ("gcn_gm", 0.4)):
            grid = f"1:0.1/0.2/0.3;8:0.2/0.4/{succ}"  # k:after round 1/2/3 (--sweep-k)
            w.writerow(dict(scenario="normal-1", method=method, seed=0, success_rate=succ,
                            success_grid=grid))  # fmt: skip
    args = ["--methods", "ours,random_sharing,gcn_gm", "--work", str(tmp_path / "w")]
    printed = run("pose.py", "--quick", *POSE_ARGS, *args, "--out", str(out))
    assert "every row already in pose-quick.csv" in printed
    assert not (tmp_path / "w").exists()  # nothing simulated or trained
    got = [r["method"] for r in rows(out / "pose-quick.csv")]
    assert got == ["ours", "random_sharing", "gcn_gm"]
    md = (out / "pose-quick.md").read_text()
    assert "| normal-1 | 0.6000 | 0.2000 | 3.00 | gcn_gm 0.4000 | yes |" in md
    # a call for fewer methods keeps every method of the CSV in the tables
    fewer = ["--methods", "ours,random_sharing", "--work", str(tmp_path / "w")]
    run("pose.py", "--quick", *POSE_ARGS, *fewer, "--out", str(out))
    again = (out / "pose-quick.md").read_text()
    assert "| normal-1 | 0.6000 | 0.2000 | 3.00 | gcn_gm 0.4000 | yes |" in again
    assert [r["method"] for r in rows(out / "pose-quick.csv")] == got
    if importlib.util.find_spec("matplotlib"):  # Fig. 4-style: k per round x rounds
        assert (out / "pose-quick-heatmap-normal-1.png").stat().st_size > 0


@pytest.mark.slow
def test_pose_smoke(tmp_path):
    """`pose.py --quick` at tiny sizes: ours, random sharing and one baseline get pose and
    fusion rows; a second call finds every row in the CSV and recomputes nothing."""
    args = [*POSE_ARGS, "--baseline-steps", "3", "--methods", "ours,random_sharing,gcn_gm"]
    args += ["--work", str(tmp_path / "w"), "--out", str(tmp_path / "r")]
    run("pose.py", "--quick", *args)
    got = rows(tmp_path / "r" / "pose-quick.csv")
    assert [r["method"] for r in got] == ["ours", "random_sharing", "gcn_gm"]
    for r in got:
        assert 0.0 <= float(r["success_rate"]) <= 1.0 and int(r["pairs"]) > 0
        assert float(r["success_rate"]) + float(r["no_estimate_rate"]) <= 1.0
        assert float(r["duplicates_per_pair"]) >= 0.0 and 0.0 <= float(r["f1"]) <= 1.0
        assert len(r["success_by_rounds"].split(";")) == 3
    md = (tmp_path / "r" / "pose-quick.md").read_text()
    assert "| random_sharing | 1 |" in md and "ours / random" in md
    out = run("pose.py", "--quick", *args)
    assert "every row already in pose-quick.csv" in out
    assert rows(tmp_path / "r" / "pose-quick.csv") == got
    # Another tag reading the first one's run folders loads its models (nothing trained
    # into a folder of its own) and scores them to the same numbers.
    run("pose.py", "--quick", *args, "--tag", "again", "--runs", "pose-quick")
    assert not (tmp_path / "w" / "runs" / "again").exists()
    again = rows(tmp_path / "r" / "again.csv")
    keep = ("method", "success_rate", "f1", "tau", "corr_per_pair")
    assert [{k: r[k] for k in keep} for r in again] == [{k: r[k] for k in keep} for r in got]


def test_pose_csv_keeps_one_ransac_setting(monkeypatch):
    """Rows kept from a CSV must be of this call's RANSAC setting (rows from before the
    columns existed are taken as they are, as "matched" putatives): a call at another
    setting is a clear error."""
    from _scripts import load

    P = load("pose.py", monkeypatch)
    opts = P.pose_eval.PoseOptions(inlier_m=3.0, min_inliers=3, putative="matched")
    P._check_settings([{"inlier_m": "3.0", "min_inliers": "3"}, {"seed": "0"}], opts, "x.csv")
    with pytest.raises(SystemExit, match=r"x.csv holds rows at RANSAC settings \[\(1.0, 3, 'm"):
        P._check_settings([{"inlier_m": "1.0", "min_inliers": "3"}], opts, "x.csv")
    # rows without a putative column are "matched": a "received" call does not keep them
    recv = opts._replace(putative="received")
    P._check_settings([{"inlier_m": "3.0", "min_inliers": "3", "putative": "received"}], recv,
                      "x.csv")  # fmt: skip
    with pytest.raises(SystemExit, match="--putative"):
        P._check_settings([{"inlier_m": "3.0", "min_inliers": "3"}], recv, "x.csv")
