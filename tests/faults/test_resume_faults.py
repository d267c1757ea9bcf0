"""A resume with other inputs: refused, naming the input that differs, unless ``resume="force"``.

Each table row changes one input of a run between its checkpoint and its resume (a config
field, the env spec, the demos) and says what the refusal must name. The fast cases check
the records a checkpoint holds (:func:`~torchrl_extoken.training.run_inputs.run_inputs`);
the slow ones resume real ``train_grpo``, ``train_recap`` and ``warmup`` runs.
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import torch
from fault_battery import TALLY
from tensordict import TensorDict

from torchrl_extoken.envs import env_spec
from torchrl_extoken.modules import ExTokenActor
from torchrl_extoken.training import GRPOConfig, train_grpo
from torchrl_extoken.training.grpo_config import config_record
from torchrl_extoken.training.run_inputs import (
    ResumeForcedWarning,
    ResumeMismatchError,
    check_resume,
    run_inputs,
)
from torchrl_extoken.training.warmup import chunk_dataset, warmup

ROOT = Path(__file__).resolve().parents[2]
SURFACE = "resume inputs"

_SPATIAL = env_spec("spatial")
_DEMOS = TensorDict({"action": torch.arange(12.).reshape(6, 2), "task_id": torch.zeros(6, 1)},
                    [6])


@dataclass(frozen=True)
class Changed:
    id: str
    now: dict  # GRPOConfig overrides at resume
    names: tuple[str, ...]
    demos_now: object = field(default_factory=lambda: _DEMOS)


CHANGED = [
    Changed("config-seed", {"seed": 1}, ("config: ['seed']", "seed (0 in the checkpoint, 1 now)")),
    Changed("config-two-fields", {"lr": 1e-4, "group_size": 4},
            ("config: ['group_size', 'lr']", "group_size (8 in the checkpoint, 4 now)")),
    Changed("config-selector", {"selector": {"lr": 0.5}}, ("selector_lr",)),
    Changed("env-spec-length", {"suite": dataclasses.replace(_SPATIAL, max_steps=60)},
            ("env spec: max_steps (110 in the checkpoint, 60 now)",)),
    Changed("env-spec-tasks", {"suite": dataclasses.replace(
        _SPATIAL, instructions=tuple(f"do {t}" for t in _SPATIAL.task_names))},
            ("env spec: instructions",)),
    Changed("env-spec-other-suite", {"suite": "object"},
            ("config: ['suite']", "env spec: name ('spatial' in the checkpoint, 'object' now)")),
    Changed("demos-other-values", {}, ("demos: 6 rows, sha256", "in the checkpoint, 6 rows"),
            demos_now=_DEMOS.apply(lambda t: t + 1)),
    Changed("demos-fewer-rows", {}, ("demos: 6 rows", "5 rows, sha256"), demos_now=_DEMOS[:5]),
    Changed("demos-dropped", {}, ("demos: 6 rows", "now", "none now"), demos_now=None),
]


def _resumed_config(overrides: dict, **kw) -> GRPOConfig:
    overrides = dict(overrides)
    if "selector" in overrides:
        from torchrl_extoken.training import SelectorConfig

        overrides["selector"] = SelectorConfig(**overrides["selector"])
    return GRPOConfig(**{**overrides, **kw})


@pytest.mark.parametrize("case", CHANGED, ids=[c.id for c in CHANGED])
def test_a_changed_input_is_refused_naming_it_and_force_warns(case):
    then = GRPOConfig()
    extra = {"config": config_record(then), "inputs": run_inputs(then, demos=_DEMOS)}
    TALLY[SURFACE]["cases"] += 2
    with pytest.raises(ResumeMismatchError) as err:
        check_resume("out/checkpoint.pt", extra, _resumed_config(case.now),
                     demos=case.demos_now)
    message = str(err.value)
    for fragment in ("'out/checkpoint.pt'", *case.names, "resume='force'"):
        assert fragment in message, message
    TALLY[SURFACE]["clear"] += 1
    with pytest.warns(ResumeForcedWarning) as record:
        check_resume("out/checkpoint.pt", extra, _resumed_config(case.now, resume="force"),
                     demos=case.demos_now)
    assert all(n in str(record[0].message) for n in case.names)
    TALLY[SURFACE]["warned"] += 1


FREE = [{"steps": 50}, {"device": "auto"}, {"progress": "lines"}, {"checkpoint_every": 3},
        {"logger": "tensorboard"}, {"out": "elsewhere"}, {"resume": "force"}]


@pytest.mark.parametrize("free", FREE, ids=[next(iter(f)) for f in FREE])
def test_the_free_fields_and_the_same_inputs_resume_silently(free, recwarn):
    then = GRPOConfig()
    extra = {"config": config_record(then), "inputs": run_inputs(then, demos=_DEMOS)}
    check_resume("c.pt", extra, GRPOConfig(**free), demos=_DEMOS.clone())
    assert not [w for w in recwarn if issubclass(w.category, ResumeForcedWarning)]


def test_a_checkpoint_without_an_inputs_record_is_checked_on_its_config():
    extra = {"config": config_record(GRPOConfig())}
    check_resume("c.pt", extra, GRPOConfig(), demos=_DEMOS)
    with pytest.raises(ResumeMismatchError, match=r"config: \['seed'\]"):
        check_resume("c.pt", extra, GRPOConfig(seed=5))


# ---------------------------------------------------------------- end to end (slow)


def _actor() -> ExTokenActor:
    return ExTokenActor(num_tokens=3, instruction="task_id", num_tasks=10, chunk_size=8, seed=0)


def _grpo(out, **kw) -> GRPOConfig:
    return GRPOConfig(**{**dict(tasks=[0], rollouts_per_step=16, group_size=8, steps=1,
                                eval_every=0, eval_init_states=1, collector="single",
                                tokens="uniform", progress=False, out=str(out),
                                checkpoint_every=1, seed=3), **kw})


@pytest.mark.slow
def test_train_grpo_refuses_a_resume_with_another_env_spec_unless_forced(tmp_path):
    torch.set_num_threads(1)
    train_grpo(_grpo(tmp_path), _actor())
    other = dataclasses.replace(_SPATIAL, n_init_states=40)
    with pytest.raises(ResumeMismatchError) as err:
        train_grpo(_grpo(tmp_path, steps=2, suite=other), _actor())
    assert "env spec: n_init_states (50 in the checkpoint, 40 now)" in str(err.value)
    with pytest.warns(ResumeForcedWarning, match="n_init_states"):
        result = train_grpo(_grpo(tmp_path, steps=2, suite=other, resume="force"), _actor())
    assert len(result.history) == 2
    TALLY[SURFACE]["cases"] += 2
    TALLY[SURFACE]["clear"] += 1
    TALLY[SURFACE]["warned"] += 1


@pytest.fixture(scope="module")
def recap_start():
    from torchrl_extoken.recipes import prepare_rl

    return prepare_rl("spatial", tasks=[0], demos_per_task=4, warmup_steps=20,
                      selector_warmup_steps=5, K=2, progress=False)


@pytest.mark.slow
def test_train_recap_refuses_a_resume_with_other_demos(recap_start, tmp_path):
    if str(ROOT / "tests") not in sys.path:
        sys.path.insert(0, str(ROOT / "tests"))
    import test_recap as recap_tests

    from torchrl_extoken.envs import DemoDataset

    out = tmp_path / "run"
    recap_tests._run(recap_start, out, steps=1)
    demos = recap_start.demos
    td = demos.td.clone()
    td["steps", "action"] = td["steps", "action"] * 0.9  # the same demos, other actions
    other = dataclasses.replace(recap_start, demos=DemoDataset(td, dict(demos.meta)))
    with pytest.raises(ResumeMismatchError, match=r"demos: \d+ rows, sha256 [0-9a-f]{64} in "
                                                  r"the checkpoint, \d+ rows"):
        recap_tests._run(other, out, steps=2)
    TALLY[SURFACE]["cases"] += 1
    TALLY[SURFACE]["clear"] += 1


@pytest.mark.slow
def test_warmup_refuses_a_resume_on_other_samples(recap_start, tmp_path):
    data = chunk_dataset(recap_start.demos, chunk_size=8)
    policy = ExTokenActor(instruction="task_id", num_tasks=10, chunk_size=8, seed=0,
                          use_token=False)
    ckpt = tmp_path / "warmup.pt"
    warmup(policy, data, steps=2, checkpoint=ckpt, checkpoint_every=1, progress=False)
    changed = data.clone()
    changed["action"] = changed["action"] * 0.5
    with pytest.raises(ValueError, match=r"The samples differ \(sha256 [0-9a-f]{64} in the "
                                         r"checkpoint, [0-9a-f]{64} now\)"):
        warmup(policy, changed, steps=3, checkpoint=ckpt, checkpoint_every=1, progress=False)
    TALLY[SURFACE]["cases"] += 1
    TALLY[SURFACE]["clear"] += 1
