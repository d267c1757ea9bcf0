"""The inputs of a run, fingerprinted: what a resume checks besides the weights.

A run's checkpoint records a SHA-256 of each of its inputs (:func:`run_inputs`): the
config (its record, less the fields free to change on resume), the env spec (its facts
and its factory's identity, :func:`env_spec_record`) and, where the run reads them, the
demos (their tensors, :func:`tensordict_digest`). A resume recomputes them and
:func:`check_resume` refuses a checkpoint whose run had other inputs, with a
:class:`ResumeMismatchError` that names each input that differs (the config's fields and
their two values; the env spec's fields; the demos' two hashes and row counts). Only
``resume="force"`` goes on then, with a :class:`ResumeForcedWarning` that lists the same.

Example:
    >>> from torchrl_extoken.training import GRPOConfig
    >>> saved = {"config": config_record(GRPOConfig()),
    ...          "inputs": run_inputs(GRPOConfig())}
    >>> check_resume("ckpt.pt", saved, GRPOConfig(steps=50))  # steps may change
    >>> try:
    ...     check_resume("ckpt.pt", saved, GRPOConfig(suite="object"))
    ... except ResumeMismatchError as err:
    ...     print("config: ['suite']" in str(err), "env spec: name" in str(err))
    True True
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import re
import warnings

import torch
from tensordict import TensorDictBase, is_leaf_nontensor

from ..envs.spec import GRPOEnvSpec
from .grpo_config import GRPOConfig, config_record

__all__ = ["RESUME_FORCE", "FREE_ON_RESUME", "ResumeMismatchError", "ResumeForcedWarning",
           "digest", "tensordict_digest", "env_spec_record", "run_inputs", "config_changes",
           "check_resume"]

#: ``resume="force"``: go on from a checkpoint whose run had other inputs, with a warning
RESUME_FORCE = "force"
#: the config fields a resumed run may change: its length, its bookkeeping, the learner's
#: device
FREE_ON_RESUME = frozenset({"steps", "out", "resume", "progress", "checkpoint_every",
                            "logger", "device"})
_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")


class ResumeMismatchError(ValueError):
    """A checkpoint was saved by a run with other inputs (the message names each).

    Example:
        >>> raise ResumeMismatchError("'c.pt' was saved by a run with other settings: demos.")
        Traceback (most recent call last):
        ...
        torchrl_extoken.training.run_inputs.ResumeMismatchError: 'c.pt' was saved by a run with other settings: demos.
    """


class ResumeForcedWarning(UserWarning):
    """``resume="force"`` went on from a checkpoint whose run had other inputs."""


def digest(value) -> str:
    """The SHA-256 of ``value``'s canonical JSON (sorted keys): a record's fingerprint.

    Example:
        >>> digest({"a": 1, "b": [2]}) == digest({"b": [2], "a": 1})
        True
    """
    text = json.dumps(value, sort_keys=True, separators=(",", ":"), default=repr)
    return hashlib.sha256(text.encode()).hexdigest()


def tensordict_digest(td: TensorDictBase) -> str:
    """The SHA-256 of a TensorDict's tensor leaves: each key, dtype, shape and bytes.

    Non-tensor leaves (strings) enter by their JSON. Two TensorDicts with the same
    digest hold the same data, wherever they live (memory, a memory map).

    Args:
        td (TensorDictBase): the data (e.g. a demo set's ``td``, chunk samples).

    Example:
        >>> from tensordict import TensorDict
        >>> a = TensorDict({"x": torch.arange(3)}, [3])
        >>> tensordict_digest(a) == tensordict_digest(a.clone())
        True
        >>> tensordict_digest(a) == tensordict_digest(TensorDict({"x": torch.arange(3.)}, [3]))
        False
    """
    if not isinstance(td, TensorDictBase):
        raise TypeError(f"tensordict_digest needs a TensorDict, got {type(td).__name__}.")
    h = hashlib.sha256()
    # non-tensor leaves (a NonTensorStack of instructions) count as leaves too
    keys = sorted(td.keys(include_nested=True, leaves_only=True, is_leaf=is_leaf_nontensor),
                  key=lambda k: k if isinstance(k, str) else "/".join(k))
    for key in keys:
        value = td.get(key)
        name = key if isinstance(key, str) else "/".join(key)
        if isinstance(value, torch.Tensor):
            t = value.detach().cpu().contiguous()
            h.update(f"{name}|{t.dtype}|{list(t.shape)}|".encode())
            # reinterpreted as bytes: bfloat16 and bool have no numpy dtype of their own
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
        else:
            data = value.tolist() if hasattr(value, "tolist") else value
            h.update(f"{name}|{json.dumps(data, default=repr)}|".encode())
    return h.hexdigest()


def _identity(obj):
    """A JSON-ready, address-free description of a factory (or an argument of one)."""
    if obj is None or isinstance(obj, bool | int | float | str):
        return obj
    if isinstance(obj, functools.partial):
        return {"partial": _identity(obj.func), "args": [_identity(a) for a in obj.args],
                "keywords": {k: _identity(v) for k, v in sorted(obj.keywords.items())}}
    if isinstance(obj, list | tuple):
        return [_identity(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): _identity(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, type) or (callable(obj) and hasattr(obj, "__qualname__")):
        return f"{obj.__module__}.{obj.__qualname__}"
    cls = f"{type(obj).__module__}.{type(obj).__qualname__}"
    if dataclasses.is_dataclass(obj):
        return {cls: {f.name: _identity(getattr(obj, f.name)) for f in dataclasses.fields(obj)}}
    text = repr(obj)
    return cls if _ADDRESS.search(text) else text


def env_spec_record(spec: GRPOEnvSpec) -> dict:
    """An env spec's facts and its factory's identity, JSON-ready (what a resume compares).

    Args:
        spec (GRPOEnvSpec): the run's env spec (``config.env``).

    Example:
        >>> from torchrl_extoken.envs import env_spec
        >>> record = env_spec_record(env_spec("spatial"))
        >>> record["name"], record["max_steps"], len(record["task_names"])
        ('spatial', 110, 10)
    """
    if not isinstance(spec, GRPOEnvSpec):
        raise TypeError(f"env_spec_record needs a GRPOEnvSpec, got {type(spec).__name__}.")
    return {"name": spec.name, "factory": _identity(spec.factory),
            "task_names": list(spec.task_names), "max_steps": spec.max_steps,
            "n_init_states": spec.n_init_states,
            "instructions": None if spec.instructions is None else list(spec.instructions),
            "selects_tasks": spec.selects_tasks, "warmup_per_cluster": spec.warmup_per_cluster,
            "suite": getattr(spec.suite, "name", None)}


def _config_part(config: GRPOConfig) -> dict:
    return {k: v for k, v in config_record(config).items() if k not in FREE_ON_RESUME}


def run_inputs(config: GRPOConfig, *, demos: TensorDictBase | None = None) -> dict:
    """The fingerprints of a run's inputs, as a checkpoint records them.

    Args:
        config (GRPOConfig): the run's config (or a subclass's, e.g. ``RecapConfig``).

    Keyword Args:
        demos (TensorDict, optional): the demo data the run reads (RECAP: the rows its
            demos enter the dataset as, tokens included).

    Returns:
        ``{"config": {"sha256"}, "env_spec": {"sha256", "record"}, "demos": {"sha256",
        "rows"} or None}``.

    Example:
        >>> inputs = run_inputs(GRPOConfig())
        >>> sorted(inputs), inputs["demos"]
        (['config', 'demos', 'env_spec'], None)
    """
    record = env_spec_record(config.env)
    return {"config": {"sha256": digest(_config_part(config))},
            "env_spec": {"sha256": digest(record), "record": record},
            "demos": None if demos is None else {"sha256": tensordict_digest(demos),
                                                 "rows": int(demos.batch_size[0])}}


def config_changes(saved: dict, config: GRPOConfig) -> dict:
    """The config fields that differ from a checkpoint's record, as ``{field: (saved, now)}``.

    The fields of :data:`FREE_ON_RESUME` may change; a field the record lacks (added
    after the checkpoint was written) ran at its default value then.

    Args:
        saved (dict): the :func:`~torchrl_extoken.training.grpo_config.config_record` the
            checkpoint holds.
        config (GRPOConfig): this run's config.

    Example:
        >>> config_changes(config_record(GRPOConfig(seed=1)), GRPOConfig(seed=2, steps=9))
        {'seed': (1, 2)}
    """
    now = config_record(config)
    defaults = config_record(type(config)())
    return {k: (saved.get(k, defaults[k]), now[k]) for k in sorted(now)
            if k not in FREE_ON_RESUME and saved.get(k, defaults[k]) != now[k]}


def _values(changes: dict, limit: int = 6) -> str:
    shown = [f"{k} ({a!r} in the checkpoint, {b!r} now)" for k, (a, b) in
             list(changes.items())[:limit]]
    more = len(changes) - limit
    return ", ".join(shown) + (f" and {more} more" if more > 0 else "")


def _input_problems(extra: dict, config: GRPOConfig, inputs: dict) -> list[str]:
    problems = []
    changes = config_changes(extra.get("config", {}), config)
    if changes:
        problems.append(f"config: {sorted(changes)} ({_values(changes)})")
    saved = extra.get("inputs")
    if saved is None:
        return problems
    spec_then, spec_now = saved.get("env_spec") or {}, inputs["env_spec"]
    if spec_then.get("sha256") != spec_now["sha256"]:
        then, now = spec_then.get("record") or {}, spec_now["record"]
        fields = {k: (then.get(k), now[k]) for k in now if then.get(k) != now[k]}
        problems.append(f"env spec: {_values(fields)}" if fields else
                        f"env spec: sha256 {spec_then.get('sha256')} in the checkpoint, "
                        f"{spec_now['sha256']} now")
    demos_then, demos_now = saved.get("demos"), inputs["demos"]
    if (demos_then or {}).get("sha256") != (demos_now or {}).get("sha256"):
        def describe(d):
            return "none" if d is None else f"{d['rows']} rows, sha256 {d['sha256']}"
        problems.append(f"demos: {describe(demos_then)} in the checkpoint, "
                        f"{describe(demos_now)} now")
    return problems


def check_resume(path, extra: dict, config: GRPOConfig, *, demos: TensorDictBase | None = None
                 ) -> None:
    """Refuses to resume from a checkpoint whose run had other inputs.

    Compares the checkpoint's config record (:func:`config_changes`) and, where it
    recorded them, its inputs' fingerprints (:func:`run_inputs`) with this run's. With
    ``config.resume == "force"`` a mismatch warns (:class:`ResumeForcedWarning`) instead.
    A checkpoint written before inputs were recorded is checked on its config only.

    Args:
        path: the checkpoint (for the message).
        extra (dict): the checkpoint's metadata (``"config"``, ``"inputs"``).
        config (GRPOConfig): this run's config.

    Keyword Args:
        demos (TensorDict, optional): this run's demo data, as :func:`run_inputs` takes it.

    Raises:
        ResumeMismatchError: naming each input that differs, and how.

    Example:
        >>> saved = {"config": config_record(GRPOConfig(seed=1))}
        >>> check_resume("c.pt", saved, GRPOConfig(seed=2))
        Traceback (most recent call last):
        ...
        torchrl_extoken.training.run_inputs.ResumeMismatchError: 'c.pt' was saved by a run with other settings: config: ['seed'] (seed (1 in the checkpoint, 2 now)). Resume with the same inputs, use another out directory, or pass resume='force' to go on anyway.
    """
    problems = _input_problems(extra, config, run_inputs(config, demos=demos))
    if not problems:
        return
    what = f"{str(path)!r} was saved by a run with other settings: {'; '.join(problems)}."
    if config.resume == RESUME_FORCE:
        warnings.warn(f"resume='force': {what} Going on from it anyway.", ResumeForcedWarning,
                      stacklevel=3)
        return
    raise ResumeMismatchError(f"{what} Resume with the same inputs, use another out "
                              "directory, or pass resume='force' to go on anyway.")
