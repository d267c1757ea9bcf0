"""The command line of the examples and benchmarks reads each field by its type annotation.

Every field that takes a value from the command line (each example's ``Args``, and every
``GRPOConfig`` field ``benchmarks/grpo_learning.py`` offers) gets a value of its type as
text, and must come back as that type: a field whose default is ``None``
(``candidates_per_group: int | None = None``) reads an integer, not a string.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import sys
import types
import typing
from pathlib import Path

import pytest

from torchrl_extoken.recipes import parse_args_into
from torchrl_extoken.recipes.cli import add_field_arguments, field_parser
from torchrl_extoken.training import GRPOConfig

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ["add_extoken_to_grpo", "libero_like_grpo", "metaworld_extoken", "recap_extoken"]


def _load(path: Path):
    name = f"cli_test_{path.parent.name}_{path.stem}"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses read their module's namespace
    try:
        spec.loader.exec_module(module)
    except ImportError as err:  # an example of an extra that is not installed
        pytest.skip(f"{path.name} needs {err.name}")
    return module


def _samples(hint) -> list[tuple[str, object]]:
    """``(text, value)`` pairs that a field of type ``hint`` must read."""
    origin, parts = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        kinds = [p for p in parts if p is not type(None)]
        out = [pair for kind in kinds for pair in _samples(kind)]
        if bool in kinds and str in kinds:  # a boolean word is the bool, other text itself
            out = [("no", False), ("lines", "lines")]
        return out + ([("none", None)] if type(None) in parts else [])
    if hint is bool:
        return [("true", True), ("0", False)]
    if hint is int:
        return [("16", 16), ("-3", -3)]
    if hint is float:
        return [("0.25", 0.25), ("1e-4", 1e-4)]
    if hint is str:
        return [("random", "random")]
    if origin is tuple:
        return [(",".join(["0.5"] * len(parts)), tuple([0.5] * len(parts)))]
    if origin is list:
        return [("0,2", [0, 2])]
    return []  # a type the command line cannot give (a spec, a nested config)


def _fields_on(parser: argparse.ArgumentParser, cls) -> list[str]:
    names = {f.name for f in dataclasses.fields(cls)}
    return [a.dest for a in parser._actions if a.dest in names]


def _check_every_field(parser, cls, skip=()):
    hints = typing.get_type_hints(cls)
    fields = [name for name in _fields_on(parser, cls) if name not in skip]
    assert fields
    for name in fields:
        samples = _samples(hints[name])
        assert samples, f"{cls.__name__}.{name}: no sample for {hints[name]}"
        for text, value in samples:
            flag = "--" + name.replace("_", "-")
            got = getattr(parser.parse_args([flag, text]), name)
            assert got == value and type(got) is type(value), (name, text, got)


def test_every_grpo_config_field_of_the_grpo_learning_benchmark_reads_its_type():
    bench = _load(ROOT / "benchmarks" / "grpo_learning.py")
    parser = bench.build_parser()
    # the benchmark's own --suite and --out share a field's name; they are not the field's
    offered = set(_fields_on(parser, GRPOConfig)) - set(bench.SET_HERE)
    assert offered == {f.name for f in dataclasses.fields(GRPOConfig)} - set(bench.SET_HERE)
    _check_every_field(parser, GRPOConfig, skip=bench.SET_HERE)


def test_candidates_per_group_16_builds_a_valid_config():
    bench = _load(ROOT / "benchmarks" / "grpo_learning.py")
    args = bench.build_parser().parse_args(["--candidates-per-group", "16",
                                            "--rollout-filter", "random", "--steps", "3"])
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(GRPOConfig)
             if f.name not in bench.SET_HERE and hasattr(args, f.name)}
    # only the flags given land in the namespace: the benchmark's own defaults stay
    assert given == {"candidates_per_group": 16, "rollout_filter": "random", "steps": 3}
    GRPOConfig(collector="single", **given).validate()


@pytest.mark.parametrize("example", EXAMPLES)
def test_every_field_of_each_example_reads_its_type(example):
    module = _load(ROOT / "examples" / f"{example}.py")
    parser = argparse.ArgumentParser()
    add_field_arguments(parser, module.Args)
    _check_every_field(parser, module.Args)
    # no flag: the defaults, unchanged
    assert parse_args_into(module.Args, []) == module.Args()


def test_fields_the_command_line_cannot_give_are_named():
    @dataclasses.dataclass
    class Config:
        steps: int = 3
        mask: tuple[tuple[bool, ...], ...] | None = None

    with pytest.raises(TypeError, match=r"Config.mask is a .* field, which the command line "
                                        r"cannot give"):
        parse_args_into(Config, [])
    parser = argparse.ArgumentParser()
    assert add_field_arguments(parser, Config, skip=["mask"]) == ["steps"]


def test_a_bad_value_is_refused_naming_the_flag_and_the_type(capsys):
    @dataclasses.dataclass
    class Config:
        groups: int | None = None
        bounds: tuple[float, float] = (0.1, 0.9)

    with pytest.raises(SystemExit):
        parse_args_into(Config, ["--groups", "many"])
    assert "--groups: invalid int (or none) value: 'many'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse_args_into(Config, ["--bounds", "0.1"])
    assert "expected 2 comma-separated float values" in capsys.readouterr().err
    assert field_parser(Config, "bounds")("0.2, 0.3") == (0.2, 0.3)
