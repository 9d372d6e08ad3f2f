"""benchmarks/xla_flags.py: settings parsed with `default` first, per-round ratios to the
default on hand-made rounds (a failed setting reported, not dropped), and a flag this
jaxlib does not know failing its own subprocess instead of being measured as no flag."""

import pytest

from benchmarks import xla_flags


def _cell(embed, train):
    return {"peak": 100.0, "embed_per_s": embed, "embed_frac_peak": embed / 1000,
            "train_per_s": train, "train_frac_peak": train / 1000}  # fmt: skip


def test_settings_parse_with_default_first_and_bad_items_refused():
    assert list(xla_flags.parse_settings(None))[0] == "default"
    got = xla_flags.parse_settings(["wide=--xla_cpu_prefer_vector_width=512"])
    assert got == {"default": "", "wide": "--xla_cpu_prefer_vector_width=512"}
    with pytest.raises(SystemExit, match="NAME=FLAGS"):
        xla_flags.parse_settings(["no-equals-sign"])


def test_summary_ratios_to_default_per_round_and_failures_kept():
    rounds = [
        {"default": _cell(100, 50), "wide": _cell(120, 40), "bad": {"failed": ["x"]}},
        {"default": _cell(200, 40), "wide": _cell(180, 44), "bad": {"failed": ["x"]}},
        {"default": _cell(100, 60), "wide": _cell(130, 54), "bad": {"failed": ["x"]}},
    ]
    s = xla_flags.summarise(rounds, ["default", "wide", "bad"])
    assert s["default"]["embed_vs_default_median"] == 1.0
    assert s["wide"]["embed_vs_default_per_round"] == pytest.approx([1.2, 0.9, 1.3])
    assert s["wide"]["embed_vs_default_median"] == pytest.approx(1.2)
    assert s["wide"]["train_vs_default_median"] == pytest.approx(0.9)
    assert s["wide"]["embed_per_s_median"] == 130
    assert s["bad"] == {"failed": ["x"]}


def test_an_unknown_flag_fails_its_process():
    out = xla_flags.run_setting("--xla_cpu_no_such_flag_for_this_test=1", batch=2, min_time=0.01)
    assert "failed" in out and out["failed"]
