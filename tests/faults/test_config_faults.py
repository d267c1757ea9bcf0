"""Every field of GRPOConfig, SelectorConfig and RecapConfig, given bad values.

The cases are generated from the table below: each field's kind and documented range
give the wrong type, the wrong range, NaN and inf, empty and the wrong shape. A config is
checked by ``validate()`` alone (nothing runs), and every case must give a
``ValueError`` that names the field, the value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from fault_battery import (
    Choice,
    Count,
    Fault,
    Flag,
    Pair,
    Real,
    Tasks,
    Text,
    cases_of,
    expect_fault,
)

from torchrl_extoken.training import GRPOConfig, RecapConfig, SelectorConfig

G_SPATIAL_TASKS = 10
#: every GRPOConfig field, its kind and documented range (the field docstrings)
GRPO_FIELDS = {
    "suite": Choice(("spatial", "object", "goal", "long", "held_out"), type_error=TypeError),
    "tasks": Tasks(G_SPATIAL_TASKS),
    "train_init_states": Count(1, optional=True),
    "train_split": Choice(("train", "eval")),
    "group_size": Count(2),
    "rollouts_per_step": Count(1),
    "candidates_per_group": Count(1, optional=True),
    "rollout_filter": Choice((None, "random", "diverse", "custom"), optional=True),
    "steps": Count(1),
    "temperature": Real(0, low_open=True),
    "sampling": Choice(("bins", "gaussian")),
    "noise_std": Real(0, low_open=True),
    "noise_correlation": Real(0, 1, high_open=True),
    "noise_std_lr": Real(0, low_open=True, optional=True),
    "noise_std_bounds": Pair(0.0, increasing=True, optional=True),
    "mean_offset": Flag(),
    "log_prob_level": Choice(("element", "chunk")),
    "lr": Real(0, low_open=True),
    "anneal_lr": Flag(),
    "target_kl": Real(0, low_open=True, optional=True),
    "adaptive_lr": Flag(),
    "epochs": Count(1),
    "minibatch_size": Count(1),
    "clip_epsilon": Pair(0.0),
    "max_grad_norm": Real(0, low_open=True, optional=True),
    "entropy_coef": Real(),
    "kl_coef": Real(0),
    "keep_return_bounds": Pair(0.0, 1.0, increasing=True, optional=True),
    "advantage": Choice(("group", "gae")),
    "gae_gamma": Real(0, 1, low_open=True),
    "gae_lambda": Real(0, 1, low_open=True),
    "value_lr": Real(0, low_open=True),
    "skip_solved": Count(0),
    "tokens": Choice((None, "uniform", "selector"), optional=True),
    "token_assignment": Choice(("per_group", "per_rollout")),
    "token_draw": Choice(("planned", "at_reset")),
    "update_policy": Flag(),
    "eval_every": Count(0),
    "eval_init_states": Count(1),
    "eval_oracle": Flag(),
    "eval_oracle_every": Count(0),
    "eval_decoding": Choice(("argmax", "mean")),
    "eval_num_envs": Count(1, optional=True),
    "collector": Choice(("auto", "single", "parallel", "multisync", "ray")),
    "num_workers": Count(1),
    "ray_address": Text(),
    "seed": Count(None),
    "checkpoint_every": Count(1),
    "resume": Choice((True, False, "force")),
    "logger": Choice(("csv", "tensorboard")),
}
#: fields whose bad values are named by a check that combines fields (see CROSS_CASES), or
#: by their own validator with its own tests (``device``: tests/test_device.py)
GRPO_COMBINED = {"token_mask", "selector", "out", "progress", "device"}

SELECTOR_FIELDS = {
    "every": Count(1), "lr": Real(0, low_open=True), "epochs": Count(1),
    "temperature": Real(0, low_open=True), "entropy_coef": Real(),
    "baseline_decay": Real(0, 1), "baseline": Choice(("task", "state")),
    "epsilon": Real(0, 1, high_open=True),
}

RECAP_OWN_FIELDS = {
    "sft_steps": Count(0), "sft_batch_size": Count(1), "lr_floor": Real(0, 1, high_open=True),
    "indicator_dropout": Real(0, 1, high_open=True), "sft_checkpoint_every": Count(1),
    "gamma": Real(0, 1, low_open=True), "value_steps": Count(0),
    "value_lr": Real(0, low_open=True), "value_batch_size": Count(1),
    "value_hidden": Count(1), "advantage_threshold": Real(optional=True),
    "positive_fraction": Real(0, 1, low_open=True, high_open=True),
}

def _table(fields, prefix=""):
    cases = []
    for name, kind in fields.items():
        for case in cases_of(prefix + name, kind):
            cases.append(dataclasses.replace(case, extra={"field": name}))
    return cases


def _ids(cases):
    return [c.id for c in cases]


def test_tables_cover_every_field():
    grpo = {f.name for f in dataclasses.fields(GRPOConfig)}
    assert grpo == set(GRPO_FIELDS) | GRPO_COMBINED
    assert {f.name for f in dataclasses.fields(SelectorConfig)} == set(SELECTOR_FIELDS)
    # RecapConfig redeclares steps, lr and selector with its own defaults
    own = set(RecapConfig.__annotations__) - {"steps", "lr", "selector"}
    assert own == set(RECAP_OWN_FIELDS)


GRPO_CASES = _table(GRPO_FIELDS)


@pytest.mark.parametrize("case", GRPO_CASES, ids=_ids(GRPO_CASES))
def test_grpo_config_field_faults(case):
    field = case.extra["field"]
    base = {"collector": "ray" if field == "ray_address" else "single"}
    expect_fault("GRPOConfig", case,
                 lambda: GRPOConfig(**{**base, field: case.value}).validate())


SELECTOR_CASES = _table(SELECTOR_FIELDS, prefix="selector_")


@pytest.mark.parametrize("case", SELECTOR_CASES, ids=_ids(SELECTOR_CASES))
def test_selector_config_field_faults(case):
    field = case.extra["field"]
    # the section is checked where the selector learns (tokens="selector"), by either name
    expect_fault("SelectorConfig", case,
                 lambda: SelectorConfig(**{field: case.value}).validate())
    expect_fault("SelectorConfig", case, lambda: GRPOConfig(
        collector="single", tokens="selector", **{case.names[0]: case.value}).validate())


RECAP_CASES = _table(RECAP_OWN_FIELDS) + [
    dataclasses.replace(c, id="recap-" + c.id) for c in GRPO_CASES
    if c.extra["field"] in ("steps", "lr", "rollouts_per_step", "temperature")]


@pytest.mark.parametrize("case", RECAP_CASES, ids=_ids(RECAP_CASES))
def test_recap_config_field_faults(case):
    field = case.extra["field"]
    expect_fault("RecapConfig", case,
                 lambda: RecapConfig(collector="single", **{field: case.value}).validate())


#: bad values that only a combination of fields shows, and the combined fields
CROSS_CASES = [
    Fault("ray_address-single", dict(ray_address="auto", collector="single"),
          ("ray_address", "'auto'", "collector='ray'", "'single'")),
    Fault("ray_address-auto", dict(ray_address="auto"),
          ("ray_address", "'auto'", "collector='ray'")),
    Fault("batch-not-multiple", dict(rollouts_per_step=12, group_size=8),
          ("rollouts_per_step", "12", "multiple of group_size")),
    Fault("candidates-not-above-G", dict(candidates_per_group=8, rollout_filter="random"),
          ("candidates_per_group", "8", "> group_size")),
    Fault("filter-without-candidates", dict(rollout_filter="random"),
          ("rollout_filter", "'random'", "candidates_per_group")),
    Fault("train_init_states-above", dict(train_init_states=51),
          ("train_init_states", "51", "[1, 50]")),
    Fault("bounds-around-std", dict(noise_std_bounds=(0.2, 0.3)),
          ("noise_std_bounds", "(0.2, 0.3)", "low < noise_std")),
    Fault("token_mask-no-tokens", dict(token_mask=((True, False),) * 10),
          ("token_mask", "tokens=")),
    Fault("token_mask-float", dict(tokens="uniform", token_mask=((0.5, 1.0),) * 10),
          ("token_mask", "bool", "float"), error=TypeError),
    Fault("token_mask-few-rows", dict(tokens="uniform", token_mask=((True, True),)),
          ("token_mask", "1 rows", "task id 9")),
    Fault("token_mask-empty-rows", dict(tokens="uniform", token_mask=((),) * 10),
          ("token_mask", "bool", "float32"), error=TypeError),
    Fault("token_mask-ragged", dict(tokens="uniform", token_mask=((True,), (True, False))),
          ("token_mask", "shape", "[num_tasks, 1]")),
    Fault("selector-not-section", dict(selector={"lr": 1.0}),
          ("selector", "{'lr': 1.0}", "SelectorConfig")),
    Fault("out-int", dict(out=3), ("out", "3", "path")),
    Fault("out-empty", dict(out=""), ("out", "''", "path")),
    Fault("progress-str", dict(progress="bar"), ("progress", "'bar'", "'lines'")),
    Fault("progress-float", dict(progress=0.5), ("progress", "0.5", "'lines'")),
    Fault("suite-int", dict(suite=3), ("GRPOEnvSpec", "3"), error=TypeError),
    Fault("adaptive-without-kl", dict(adaptive_lr=True), ("adaptive_lr", "target_kl")),
    Fault("selector_only-without-selector", dict(update_policy=False),
          ("update_policy=False", "tokens='selector'")),
    Fault("oracle-without-tokens", dict(eval_oracle=True), ("eval_oracle=True", "tokens=None")),
    Fault("oracle-every-without-oracle", dict(tokens="uniform", eval_oracle_every=20),
          ("eval_oracle_every=20", "eval_oracle")),
    Fault("state-baseline-per-group", dict(tokens="selector", selector_baseline="state"),
          ("selector_baseline='state'", "per_rollout")),
    Fault("multisync-split", dict(collector="multisync", rollouts_per_step=24, group_size=8,
                                  num_workers=2), ("num_workers=2", "3 groups", "multiple")),
]


@pytest.mark.parametrize("case", CROSS_CASES, ids=_ids(CROSS_CASES))
def test_grpo_config_combined_faults(case):
    kwargs = {"collector": "single", **case.value}
    expect_fault("GRPOConfig (combined)", case, lambda: GRPOConfig(**kwargs).validate())


@pytest.mark.parametrize("kwargs", [
    {}, dict(tasks=["red_cube_to_plate", 3]), dict(tasks=(0, 1)), dict(out=Path("x")),
    dict(steps=np.int64(3), seed=np.int64(-1)), dict(entropy_coef=-0.01), dict(progress="lines"),
    dict(keep_return_bounds=None, max_grad_norm=None), dict(collector="ray", ray_address="auto"),
    dict(tokens="selector", selector_lr=math.pi / 1000),
], ids=str)
def test_valid_configs_still_validate(kwargs):
    GRPOConfig(**{"collector": "single", **kwargs}).validate()
    RecapConfig(**{"collector": "single", **kwargs}).validate()
    GRPOConfig(noise_std_bounds=(0.01, 0.2)).validate()
