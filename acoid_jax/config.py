"""Dataclass configs, TOML files and ``--section.key value`` overrides.

One frozen dataclass per section; :class:`Config` holds them all. Values come, in
order of precedence, from the command line, a TOML file, then the defaults here
(the paper's supplement where it fixes a number). Every user error -- an unknown
section or key, a value of the wrong type, a choice not allowed -- raises
:class:`ConfigError` with one message naming the key and what is allowed; the CLIs
turn it into that message and exit code 2. The checks themselves (types, choices,
ranges, cross-field rules) are `acoid_jax.config_rules`.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from acoid_jax.config_rules import (  # noqa: F401 (RULES: re-exported, docs/configuration.md)
    RULES,
    ConfigError,
    check,
    set_field,
)


def _choice(default: str, *allowed: str):
    return field(default=default, metadata={"choices": allowed})


@dataclass(frozen=True)
class SimConfig:
    scenario: str = "normal-1"  # a name from acoid_jax.sim.SCENARIOS
    net: str = ""  # a user .net.xml(.gz); overrides the scenario's network when set
    osm: str = ""  # a user OpenStreetMap .osm / .osm.xml, converted to sim.net (own-map.md)
    seconds: float = 60.0  # simulated seconds per run
    equipped: int = 0  # connected vehicles per run; 0 = the scenario's own number
    sensor: str = _choice("camera", "camera", "lidar360")
    pose_noise: float = 1.0  # times the sensor's object position and yaw noise (0 = exact)
    detection_noise: float = 1.0  # times its miss probabilities and false-positive rate
    hz: float = 10.0  # logged frames per second
    workers: int = 2  # parallel SUMO processes
    logs: str = "data/logs"  # where .mcap logs are written


@dataclass(frozen=True)
class DataConfig:
    window: int = 5  # T, frames per window (the paper's sequence length)
    slots: int = 32  # O, static capacity per frame
    comm_range: float = 100.0  # metres between two vehicles that can talk
    stride: int = 5  # frames between consecutive samples of one vehicle pair
    train_seeds: tuple[int, ...] = (0, 1, 2, 3)  # simulation runs for training
    val_seeds: tuple[int, ...] = (4,)
    test_seeds: tuple[int, ...] = (5,)
    features: str = _choice("appearance+class+size", "appearance+class+size", "appearance")
    cache: str = "data/cache"  # .npz datasets and their manifests


@dataclass(frozen=True)
class ModelConfig:
    in_proj: int = 256  # W_v output width (supplement: 1000 -> 256)
    width: int = 128  # per-layer width (supplement: W in R^{256x128})
    heads: int = 4
    layers: int = 3
    pool_ratio: float = 0.2  # ASAP pooling ratio
    activation: str = _choice("relu", "relu", "gelu", "elu", "leaky_relu", "tanh")
    normalize: bool = True  # L2-normalise m and z (delta_n = 1.4 ~ sqrt 2 implies it)
    distance_scale: float = 5.0  # metres per unit of the spatial edge attribute e_ij
    # The activation on the last layer too (true: Eq. 3's sigma as written, which keeps m
    # in the positive orthant); false = a linear last layer, chosen on validation
    # (normal-1, contrastive loss, 300 steps: node accuracy 0.872 vs 0.794; docs/model.md).
    last_activation: bool = False


@dataclass(frozen=True)
class TrainConfig:
    seed: int = 0
    steps: int = 2000
    batch: int = 32
    lr: float = 1e-4  # the paper's Adam learning rate
    warmup: int = 0  # linear warm-up steps; > 0 switches on cosine decay to `steps`
    weight_decay: float = 0.0
    clip_norm: float = 1.0
    # Pairs per gradient chunk: a larger batch is split into equal chunks whose gradients
    # are summed in a lax.scan (the same mean gradient), because on a CPU the activations
    # of one big vmapped batch outgrow the caches. Paper size, 2-core Intel Xeon, batch
    # 32, side by side: chunks of 8 train 1.28x the pairs/s of one chunk of 32, 16 1.15x
    # (benchmarks/README.md); the default command's 800 steps take 1.22x less wall time.
    # 0 = the whole batch at once; used only when it divides train.batch. (The
    # experiments' tables were made at 32, which experiments/_common.py keeps.)
    microbatch: int = 8
    # Slot capacities of the training batches (acoid_jax.buckets): "off" = every batch
    # at data.slots; "auto" = 16, 24 and data.slots; or a list like "20,24,28". Batches are
    # then grouped by the slots their pairs use, each capacity compiled once. Same
    # per-batch arithmetic as the full grid (tested), other batch composition.
    buckets: str = "off"
    # "paper": Eqs. 14-15; "sun": Sun et al.'s circle loss; "contrastive": softmax
    # cross-entropy of the matches + logistic covisibility; "paper_covis": Eq. 14's
    # node-node terms + the same logistic covisibility (losses.py, docs/model.md).
    loss: str = _choice("contrastive", "paper", "sun", "contrastive", "paper_covis")
    gamma: float = 40.0
    delta_p: float = 0.2
    delta_n: float = 1.4
    temperature: float = 0.1  # contrastive, paper_covis: similarity / temperature = logits
    covis_weight: float = 1.0  # contrastive, paper_covis: weight of the covisibility term
    spread_weight: float = 0.0  # contrastive: weight of the non-match decorrelation term
    eval_every: int = 200
    checkpoint_every: int = 500
    max_minutes: float = 0.0  # stop training after this wall time (0 = no limit)
    out: str = "runs/default"


@dataclass(frozen=True)
class SharingConfig:
    policy: str = _choice("ours", "ours", "ours_ne", "random")
    budget: int = 4  # k, nodes per round (the paper: 4)
    rounds: int = 3  # interactions (the paper: 3)
    lam: float = 0.9  # weight of the graph term in the score (the paper: 0.9)
    k_max: int = 32  # static cap on any round's budget


@dataclass(frozen=True)
class EvalConfig:
    split: str = _choice("test", "train", "val", "test")
    tau: float | None = None  # match threshold; None = best F1 on the validation split
    matcher: str = _choice("softmax", "softmax", "sinkhorn")
    # Inverse temperature on A = m m'^T before the softmax. The paper's scale is 1, but
    # with unit embeddings its logits span only [-1, 1] and Y is nearly flat (no
    # threshold separates matches); 10 makes the trained margins (cos ~0.98 positives vs
    # ~0 negatives, from delta_p / delta_n) visible in Y. Chosen, not tuned on test data.
    scale: float = 10.0


@dataclass(frozen=True)
class Config:
    sim: SimConfig = field(default_factory=SimConfig)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    sharing: SharingConfig = field(default_factory=SharingConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


SECTIONS = {f.name: f.type for f in dataclasses.fields(Config)}


def update(cfg: Config, section: str, key: str, value: Any) -> Config:
    """A new Config with `section.key` set to `value` (converted and checked)."""
    if section not in SECTIONS:
        raise ConfigError(f"unknown section {section!r}; allowed sections: {', '.join(SECTIONS)}")
    new_section = set_field(getattr(cfg, section), section, key, value)
    return dataclasses.replace(cfg, **{section: new_section})


# ----------------------------------------------------------------------------------
# TOML files and command lines.


def from_dict(data: dict[str, Any], base: Config | None = None) -> Config:
    """Apply a {section: {key: value}} mapping (as TOML gives it) to `base`."""
    cfg = base or Config()
    for section, values in data.items():
        if not isinstance(values, dict):
            raise ConfigError(
                f"top-level key {section!r} must be a [section]; allowed sections: "
                f"{', '.join(SECTIONS)}"
            )
        for key, value in values.items():
            cfg = update(cfg, section, key, value)
    return check(cfg)


def load(path: str | Path, base: Config | None = None) -> Config:
    """Read a TOML config file."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except IsADirectoryError:
        raise ConfigError(f"config file {path} is a folder, not a TOML file") from None
    except UnicodeDecodeError:
        raise ConfigError(f"config file {path} is not a text file (not UTF-8)") from None
    except OSError as err:
        raise ConfigError(f"cannot read config file {path}: {err.strerror or err}") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"config file {path} is not valid TOML: {err}") from None
    return from_dict(data, base)


def to_dict(cfg: Config) -> dict[str, dict[str, Any]]:
    """Plain nested dict (tuples as lists, None dropped), for TOML and JSON."""
    out = {}
    for section in SECTIONS:
        values = dataclasses.asdict(getattr(cfg, section))
        out[section] = {
            k: list(v) if isinstance(v, tuple) else v for k, v in values.items() if v is not None
        }
    return out


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def dumps(cfg: Config) -> str:
    """The config as TOML text (loads back to an equal Config)."""
    lines = []
    for section, values in to_dict(cfg).items():
        lines.append(f"[{section}]")
        lines.extend(f"{k} = {_toml_value(v)}" for k, v in values.items())
        lines.append("")
    return "\n".join(lines)


def apply_overrides(cfg: Config, overrides: list[str]) -> Config:
    """Apply ``--section.key value`` (or ``--section.key=value``) pairs."""
    i = 0
    while i < len(overrides):
        arg = overrides[i]
        if not arg.startswith("--") or "." not in arg:
            raise ConfigError(
                f"unexpected argument {arg!r}; overrides look like --section.key value "
                f"(sections: {', '.join(SECTIONS)})"
            )
        name, eq, value = arg[2:].partition("=")
        if not eq:
            if i + 1 >= len(overrides):
                raise ConfigError(f"{arg}: missing value")
            value = overrides[i + 1]
            i += 1
        section, _, key = name.partition(".")
        cfg = update(cfg, section, key.replace("-", "_"), value)
        i += 1
    return check(cfg)


def resolve(path: str | Path | None, overrides: list[str], base: Config | None = None) -> Config:
    """Defaults <- TOML file <- overrides: the config a CLI runs with."""
    cfg = load(path, base) if path else (base or Config())
    return apply_overrides(cfg, overrides)


def main(argv: list[str] | None = None) -> int:
    """``python -m acoid_jax.config [--config FILE] [--section.key value ...]``:
    print the resolved config as TOML (a starting point for your own file)."""
    import sys

    args = list(sys.argv[1:] if argv is None else argv)
    if args[:1] in (["-h"], ["--help"]):
        print(main.__doc__)
        return 0
    path = None
    if args[:1] == ["--config"]:
        if len(args) < 2:
            print("error: --config: missing file name", file=sys.stderr)
            return 2
        path, args = args[1], args[2:]
    try:
        cfg = resolve(path, args)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(dumps(cfg), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
