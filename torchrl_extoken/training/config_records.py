"""A run config as a record: flat and JSON-ready (:func:`config_record`), or one line per
setting with where its value came from (:func:`format_config`)."""

from __future__ import annotations

import dataclasses

from ..envs.spec import GRPOEnvSpec
from .selector_config import SELECTOR_PREFIX, SelectorConfig

__all__ = ["config_record", "format_config"]


def config_record(config) -> dict:
    """The config as a flat JSON-ready dict: tuples as lists, an env spec as its name, the
    selector section's fields by their record names (``selector_lr``).

    Example:
        >>> from torchrl_extoken.training import GRPOConfig
        >>> config_record(GRPOConfig(clip_epsilon=(0.2, 0.28)))["clip_epsilon"]
        [0.2, 0.28]
    """
    out = {}
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        if isinstance(value, SelectorConfig):
            # a section is recorded flat, by its fields' record names
            for sub in dataclasses.fields(value):
                out[SELECTOR_PREFIX + sub.name] = getattr(value, sub.name)
            continue
        if isinstance(value, GRPOEnvSpec):
            value = value.name
        elif isinstance(value, tuple | list):
            value = list(value)
        out[field.name] = value
    return out


def format_config(config, sources: dict | None = None) -> str:
    """The config as one ``name = value  (source)`` line per recorded setting.

    ``source`` says where the value came from: ``sources[name]`` where given (what
    :func:`~torchrl_extoken.recipes.run_config` records: a preset's name, ``"mode"`` or
    ``"user"``), else ``"default"`` for a field's default value and ``"set"`` for any
    other.

    Args:
        config (GRPOConfig): the config (or a subclass's).
        sources (dict, optional): ``{record name: source}``; default
            ``config.sources`` when the config has one.

    Example:
        >>> from torchrl_extoken.training import GRPOConfig
        >>> print(format_config(GRPOConfig(steps=3)).splitlines()[8])
        steps                   = 3  (set)
    """
    sources = getattr(config, "sources", None) if sources is None else sources
    record, defaults = config_record(config), config_record(type(config)())
    width = max(len(k) for k in record)
    lines = []
    for name, value in record.items():
        source = (sources or {}).get(name) or ("default" if value == defaults.get(name)
                                               else "set")
        lines.append(f"{name:<{width}} = {value!r}  ({source})")
    return "\n".join(lines)
