"""Configs: TOML round trip, overrides, and clear errors with exit code 2."""

import subprocess
import sys

import pytest

from acoid_jax import config as C


def test_defaults_follow_the_paper():
    cfg = C.Config()
    assert (cfg.model.layers, cfg.model.heads, cfg.model.width, cfg.model.in_proj) == (
        3,
        4,
        128,
        256,
    )
    assert cfg.model.pool_ratio == 0.2 and cfg.data.window == 5
    assert (cfg.train.gamma, cfg.train.delta_p, cfg.train.delta_n, cfg.train.lr) == (
        40.0,
        0.2,
        1.4,
        1e-4,
    )
    assert (cfg.sharing.budget, cfg.sharing.rounds, cfg.sharing.lam) == (4, 3, 0.9)


def test_toml_round_trip(tmp_path):
    cfg = C.apply_overrides(
        C.Config(),
        [
            "--model.width",
            "64",
            "--data.train_seeds",
            "7,8",
            "--sim.sensor=lidar360",
            "--eval.tau",
            "0.35",
            "--model.normalize",
            "false",
        ],
    )
    path = tmp_path / "c.toml"
    path.write_text(C.dumps(cfg))
    back = C.load(path)
    assert back == cfg
    assert back.data.train_seeds == (7, 8) and back.eval.tau == 0.35 and not back.model.normalize


def test_overrides_convert_types():
    cfg = C.apply_overrides(
        C.Config(), ["--train.steps", "10", "--train.lr", "3e-4", "--sharing.policy", "random"]
    )
    assert cfg.train.steps == 10 and cfg.train.lr == 3e-4 and cfg.sharing.policy == "random"
    assert C.apply_overrides(cfg, ["--eval.tau", "none"]).eval.tau is None


def test_file_then_overrides_precedence(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[train]\nsteps = 50\nbatch = 8\n")
    cfg = C.resolve(path, ["--train.steps", "7"])
    assert cfg.train.steps == 7 and cfg.train.batch == 8


@pytest.mark.parametrize(
    "args, message",
    [
        (["--train.stpes", "3"], "unknown key 'train.stpes'; allowed keys in [train]: seed, steps"),
        (["--trian.steps", "3"], "unknown section 'trian'; allowed sections: sim, data"),
        (["--train.steps", "ten"], "train.steps: expected an integer, got 'ten'"),
        (["--train.steps", "2.5"], "train.steps: expected an integer"),
        (
            ["--sharing.policy", "best"],
            "sharing.policy: 'best' is not allowed; allowed: ours, ours_ne, random",
        ),
        (["--model.normalize", "maybe"], "model.normalize: expected a boolean"),
        (["--model.width", "30"], "multiple of model.heads"),
        (
            ["--train.loss", "paper_covis", "--train.spread_weight", "1"],
            "train.spread_weight (1.0) is a term of the contrastive loss only",
        ),
        (["--sim.pose_noise", "-1"], "sim.pose_noise"),
        (["--sim.detection_noise", "-0.5"], "sim.detection_noise"),
        (["--train.steps"], "missing value"),
        (["train.steps", "3"], "unexpected argument"),
    ],
)
def test_bad_overrides_name_the_key(args, message):
    with pytest.raises(C.ConfigError) as err:
        C.apply_overrides(C.Config(), args)
    assert message in str(err.value)


def test_bad_toml(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[train\nsteps = 3")
    with pytest.raises(C.ConfigError, match="not valid TOML"):
        C.load(bad)
    typo = tmp_path / "typo.toml"
    typo.write_text("[model]\nwidht = 3\n")
    with pytest.raises(C.ConfigError, match="unknown key 'model.widht'"):
        C.load(typo)
    with pytest.raises(C.ConfigError, match="not found"):
        C.load(tmp_path / "missing.toml")


def run_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "acoid_jax.config", *args],
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_cli_prints_resolved_config():
    out = run_cli("--train.steps", "9")
    assert out.returncode == 0, out.stderr
    assert "[train]" in out.stdout and "steps = 9" in out.stdout


@pytest.mark.parametrize(
    "args, message",
    [
        (("--train.nope", "1"), "unknown key 'train.nope'"),
        (("--train.batch", "x"), "expected an integer"),
    ],
)
def test_cli_bad_input_exits_2_without_traceback(args, message):
    out = run_cli(*args)
    assert out.returncode == 2
    assert message in out.stderr
    assert "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
