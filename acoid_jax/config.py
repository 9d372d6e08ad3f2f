"""Dataclass configs, TOML files and ``--section.key value`` overrides.

One frozen dataclass per section; :class:`Config` holds them all. Values come, in
order of precedence, from the command line, a TOML file, then the defaults here
(the paper's supplement where it fixes a number). Every user error -- an unknown
section or key, a value of the wrong type, a choice not allowed -- raises
:class:`ConfigError` with one message naming the key and what is allowed; the CLIs
turn it into that message and exit code 2.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A bad configuration value or key, with a message meant for the user."""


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
    # of one big vmapped batch outgrow the caches. Paper size, 2-core CPU, same run:
    # 256 pairs 23.5-28.2 pairs/s whole, 37.0 in chunks of 64, 39.5 in chunks of 32;
    # 64 pairs 32.8-34.2 whole, 37.1-37.6 in chunks of 32. 0 = the whole batch at once;
    # used only when it divides train.batch (the default batch 32 is one chunk).
    microbatch: int = 32
    # "paper": Eqs. 14-15; "sun": Sun et al.'s circle loss; "contrastive": softmax
    # cross-entropy of the matches + logistic covisibility (losses.py, docs/model.md).
    loss: str = _choice("contrastive", "paper", "sun", "contrastive")
    gamma: float = 40.0
    delta_p: float = 0.2
    delta_n: float = 1.4
    temperature: float = 0.1  # contrastive: similarity / temperature are the logits
    covis_weight: float = 1.0  # contrastive: weight of the covisibility term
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


# ----------------------------------------------------------------------------------
# Conversion of one value to a field's type.


def _field_types(section_cls) -> dict[str, Any]:
    return typing.get_type_hints(section_cls)


def _parse_bool(key: str, value: Any) -> bool:
    if isinstance(value, bool):
        return value
    text = str(value).strip().lower()
    if text in ("true", "1", "yes", "on"):
        return True
    if text in ("false", "0", "no", "off"):
        return False
    raise ConfigError(f"{key}: expected a boolean (true/false), got {value!r}")


def _convert(key: str, kind: Any, value: Any) -> Any:
    origin = typing.get_origin(kind)
    if origin in (types.UnionType, typing.Union):
        args = [a for a in typing.get_args(kind) if a is not type(None)]
        if value is None or (isinstance(value, str) and value.strip().lower() in ("none", "")):
            return None
        return _convert(key, args[0], value)
    if origin is tuple:
        (item,) = {a for a in typing.get_args(kind) if a is not Ellipsis}
        items = value if isinstance(value, list | tuple) else str(value).split(",")
        return tuple(_convert(key, item, v.strip() if isinstance(v, str) else v) for v in items)
    if kind is bool:
        return _parse_bool(key, value)
    if kind is int:
        if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        try:
            return int(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{key}: expected an integer, got {value!r}") from None
    if kind is float:
        if isinstance(value, bool):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{key}: expected a number, got {value!r}") from None
    if kind is str:
        if not isinstance(value, str | int | float) or isinstance(value, bool):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return str(value)
    raise ConfigError(f"{key}: unsupported type {kind}")


def _set(section_obj, section: str, key: str, value: Any):
    fields = {f.name: f for f in dataclasses.fields(section_obj)}
    full = f"{section}.{key}"
    if key not in fields:
        raise ConfigError(f"unknown key {full!r}; allowed keys in [{section}]: {', '.join(fields)}")
    converted = _convert(full, _field_types(type(section_obj))[key], value)
    choices = fields[key].metadata.get("choices")
    if choices and converted not in choices:
        raise ConfigError(f"{full}: {converted!r} is not allowed; allowed: {', '.join(choices)}")
    return dataclasses.replace(section_obj, **{key: converted})


def update(cfg: Config, section: str, key: str, value: Any) -> Config:
    """A new Config with `section.key` set to `value` (converted and checked)."""
    if section not in SECTIONS:
        raise ConfigError(f"unknown section {section!r}; allowed sections: {', '.join(SECTIONS)}")
    new_section = _set(getattr(cfg, section), section, key, value)
    return dataclasses.replace(cfg, **{section: new_section})


def _positive(v) -> bool:
    return v > 0


def _at_least_1(v) -> bool:
    return v >= 1


def _non_negative(v) -> bool:
    return v >= 0


def _unit(v) -> bool:
    return 0.0 <= v <= 1.0


def _net_name(v: str) -> bool:
    return v == "" or v.endswith((".net.xml", ".net.xml.gz"))


def _osm_name(v: str) -> bool:
    return v == "" or v.lower().endswith((".osm", ".osm.xml"))


def _seeds(v) -> bool:
    return all(s >= 0 for s in v)


# Per-field rules: {"section.key": (predicate, what the value must be)}. Every field
# with a range is here; fields not listed (strings with choices, booleans, the seed)
# are checked by their type and choices alone. Floats must also be finite.
RULES: dict[str, tuple[Any, str]] = {
    "sim.net": (_net_name, 'a .net.xml or .net.xml.gz file, or "" for the scenario\'s own'),
    "sim.osm": (_osm_name, 'a .osm or .osm.xml file, or "" (none)'),
    "sim.seconds": (_positive, "> 0"),
    "sim.equipped": (_non_negative, ">= 0 (0 = the scenario's own number)"),
    "sim.hz": (_positive, "> 0"),
    "sim.workers": (_at_least_1, ">= 1"),
    "sim.logs": (bool, "a folder name (not empty)"),
    "data.window": (_at_least_1, ">= 1"),
    "data.slots": (_at_least_1, ">= 1"),
    "data.comm_range": (_positive, "> 0"),
    "data.stride": (_at_least_1, ">= 1"),
    "data.train_seeds": (lambda v: bool(v) and _seeds(v), "a non-empty list of seeds >= 0"),
    "data.val_seeds": (_seeds, "seeds >= 0"),
    "data.test_seeds": (_seeds, "seeds >= 0"),
    "data.cache": (bool, "a folder name (not empty)"),
    "model.in_proj": (_at_least_1, ">= 1"),
    "model.width": (_at_least_1, ">= 1"),
    "model.heads": (_at_least_1, ">= 1"),
    "model.layers": (_at_least_1, ">= 1"),
    "model.pool_ratio": (lambda v: 0.0 < v <= 1.0, "in (0, 1]"),
    "model.distance_scale": (_positive, "> 0"),
    "train.steps": (_at_least_1, ">= 1"),
    "train.batch": (_at_least_1, ">= 1"),
    "train.lr": (_positive, "> 0"),
    "train.warmup": (_non_negative, ">= 0"),
    "train.weight_decay": (_non_negative, ">= 0"),
    "train.clip_norm": (_non_negative, ">= 0 (0 = no clipping)"),
    "train.microbatch": (_non_negative, ">= 0 (0 = the whole batch)"),
    "train.gamma": (_positive, "> 0"),
    "train.delta_p": (_non_negative, ">= 0"),
    "train.delta_n": (_non_negative, ">= 0"),
    "train.temperature": (_positive, "> 0"),
    "train.covis_weight": (_non_negative, ">= 0"),
    "train.eval_every": (_at_least_1, ">= 1"),
    "train.checkpoint_every": (_at_least_1, ">= 1"),
    "train.max_minutes": (_non_negative, ">= 0 (0 = no limit)"),
    "train.out": (bool, "a folder name (not empty)"),
    "sharing.budget": (_non_negative, ">= 0"),
    "sharing.rounds": (_at_least_1, ">= 1"),
    "sharing.lam": (_unit, "in [0, 1]"),
    "sharing.k_max": (_at_least_1, ">= 1"),
    "eval.tau": (lambda v: v is None or _unit(v), "in [0, 1], or none (chosen on val)"),
    "eval.scale": (_positive, "> 0"),
}


def _cross_rules(cfg: Config) -> list[str]:
    """Messages of every violated constraint between fields (empty: all good)."""
    bad = []
    if cfg.model.width % cfg.model.heads:
        bad.append(
            f"model.width ({cfg.model.width}) must be a multiple of model.heads ({cfg.model.heads})"
        )
    if cfg.sharing.budget > cfg.sharing.k_max:
        bad.append(
            f"sharing.budget: must be in 0..sharing.k_max ({cfg.sharing.k_max}), "
            f"got {cfg.sharing.budget}"
        )
    if cfg.sharing.budget > cfg.data.slots:
        bad.append(
            f"sharing.budget ({cfg.sharing.budget}) must not exceed data.slots "
            f"({cfg.data.slots}): a vehicle has at most data.slots nodes to send"
        )
    if cfg.sim.osm and cfg.sim.net:
        bad.append("sim.osm and sim.net: give one network, not both")
    if not cfg.sim.net and not cfg.sim.osm:
        from acoid_jax.sim.scenarios import SCENARIOS

        if cfg.sim.scenario not in SCENARIOS:
            bad.append(
                f"sim.scenario: unknown scenario {cfg.sim.scenario!r}; allowed: "
                f"{', '.join(SCENARIOS)} (or set sim.net to a .net.xml file)"
            )
    return bad


def check(cfg: Config) -> Config:
    """Every range and cross-field rule (``RULES`` and ``_cross_rules``), in one place.

    Raises ConfigError naming the first bad key, the value and what is allowed."""
    for key, (ok, what) in RULES.items():
        section, name = key.split(".")
        value = getattr(getattr(cfg, section), name)
        if not ok(value):
            shown = list(value) if isinstance(value, tuple) else value
            raise ConfigError(f"{key}: must be {what}, got {shown!r}")
    for section in SECTIONS:  # any float field, ruled or not, must be finite
        for f in dataclasses.fields(getattr(cfg, section)):
            value = getattr(getattr(cfg, section), f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise ConfigError(f"{section}.{f.name}: must be a finite number, got {value!r}")
    bad = _cross_rules(cfg)
    if bad:
        raise ConfigError(bad[0])
    return cfg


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
