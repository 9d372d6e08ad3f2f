"""benchmarks/alternating.py: the per-round summary (ratios of the larger batch's rate to the
smaller's, medians, rounds at least 1) on hand-made rounds, and one bracketed round's
fraction of peak computed by hand."""

import pytest

from benchmarks import alternating


def _round(e64, e256, t64, t256):
    cell = lambda v: {"per_s": v, "frac_peak": v / 1000}  # noqa: E731
    return {
        "peak_before": 100.0,
        "peak_after": 100.0,
        "embed B=64": cell(e64),
        "embed B=256": cell(e256),
        "train B=64": cell(t64),
        "train B=256": cell(t256),
    }


def test_summary_ratios_medians_and_counts():
    rounds = [_round(300, 330, 50, 45), _round(200, 180, 40, 44), _round(310, 341, 60, 54)]
    s = alternating.summarise(rounds, [64, 256])
    embed = s["embed ratio B=256/B=64"]
    assert embed["per_round"] == pytest.approx([1.1, 0.9, 1.1])
    assert embed["median"] == pytest.approx(1.1)
    assert (embed["rounds_at_least_1"], embed["rounds"]) == (2, 3)
    train = s["train ratio B=256/B=64"]
    assert train["median"] == pytest.approx(0.9)
    assert train["rounds_at_least_1"] == 1
    assert s["embed B=64"]["per_s_median"] == 300
    assert s["train B=256"]["frac_peak_max"] == pytest.approx(0.054)


def test_one_round_uses_the_mean_of_the_bracketing_peaks(monkeypatch):
    peaks = iter([(80.0, 80.0), (120.0, 120.0)])
    monkeypatch.setattr(alternating, "matmul_peak", lambda min_time: next(peaks))
    monkeypatch.setattr(alternating, "_timeit", lambda fn, *a, min_time: (0.5, 0.5))
    points = {"embed B=10": (None, (), 10), "train B=4": (None, (), 4)}
    r = alternating.one_round(points, {"embed": 2e9, "train": 5e9}, 0.1)
    assert r["embed B=10"]["per_s"] == 20.0
    # 20 graphs/s x 2 GFLOP = 40 GFLOP/s of a 100 GFLOP/s mean peak
    assert r["embed B=10"]["frac_peak"] == pytest.approx(0.4)
    assert r["train B=4"]["frac_peak"] == pytest.approx(8 * 5 / 100)
