"""What a config value may be: its type, its choices, its range, and the rules between fields.

`config.py` defines the sections and their defaults; this module holds the checks every
value goes through on its way in (TOML file, ``--section.key value``, a checkpoint's
metadata): `set_field` converts a value to its field's type and checks the field's
choices, `check` applies the per-field ranges of ``RULES`` and the cross-field rules to
a whole Config. Every failure is one `ConfigError` naming the key and what is allowed.
It imports nothing of `config.py` (which imports it), so the two never form a cycle: a
Config is used only through its attributes.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any


class ConfigError(ValueError):
    """A bad configuration value or key, with a message meant for the user."""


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


def set_field(section_obj, section: str, key: str, value: Any):
    """A copy of the section dataclass `section_obj` with `key` set to `value`, converted
    to the field's type and checked against its choices (a field's ``metadata["choices"]``,
    set by `config._choice`)."""
    fields = {f.name: f for f in dataclasses.fields(section_obj)}
    full = f"{section}.{key}"
    if key not in fields:
        raise ConfigError(f"unknown key {full!r}; allowed keys in [{section}]: {', '.join(fields)}")
    converted = _convert(full, _field_types(type(section_obj))[key], value)
    choices = fields[key].metadata.get("choices")
    if choices and converted not in choices:
        raise ConfigError(f"{full}: {converted!r} is not allowed; allowed: {', '.join(choices)}")
    return dataclasses.replace(section_obj, **{key: converted})


# ----------------------------------------------------------------------------------
# Ranges and cross-field rules.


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


def _buckets(v) -> bool:
    from acoid_jax import buckets

    try:
        buckets.parse(v, 1 << 30)
    except ValueError:
        return False
    return True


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
    "sim.pose_noise": (_non_negative, ">= 0 (1 = the sensor preset's own noise)"),
    "sim.detection_noise": (_non_negative, ">= 0 (1 = the sensor preset's own rates)"),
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
    "train.buckets": (_buckets, "'off', 'auto' or capacities >= 1 like '16,24'"),
    "train.gamma": (_positive, "> 0"),
    "train.delta_p": (_non_negative, ">= 0"),
    "train.delta_n": (_non_negative, ">= 0"),
    "train.temperature": (_positive, "> 0"),
    "train.covis_weight": (_non_negative, ">= 0"),
    "train.spread_weight": (_non_negative, ">= 0"),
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


def _cross_rules(cfg) -> list[str]:
    """Messages of every violated constraint between fields (empty: all good)."""
    bad = []
    if cfg.model.width % cfg.model.heads:
        bad.append(
            f"model.width ({cfg.model.width}) must be a multiple of model.heads ({cfg.model.heads})"
        )
    if cfg.train.spread_weight > 0 and cfg.train.loss != "contrastive":
        bad.append(
            f"train.spread_weight ({cfg.train.spread_weight}) is a term of the contrastive "
            f"loss only; train.loss is {cfg.train.loss!r} (use contrastive, or weight 0)"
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


def check(cfg):
    """Every range and cross-field rule (``RULES`` and ``_cross_rules``) of a
    `config.Config`, in one place; returns `cfg`.

    Raises ConfigError naming the first bad key, the value and what is allowed."""
    sections = [f.name for f in dataclasses.fields(cfg)]  # config.SECTIONS, in order
    for key, (ok, what) in RULES.items():
        section, name = key.split(".")
        value = getattr(getattr(cfg, section), name)
        if not ok(value):
            shown = list(value) if isinstance(value, tuple) else value
            raise ConfigError(f"{key}: must be {what}, got {shown!r}")
    for section in sections:  # any float field, ruled or not, must be finite
        for f in dataclasses.fields(getattr(cfg, section)):
            value = getattr(getattr(cfg, section), f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise ConfigError(f"{section}.{f.name}: must be a finite number, got {value!r}")
    bad = _cross_rules(cfg)
    if bad:
        raise ConfigError(bad[0])
    return cfg
