"""The run skeleton's record: the selector section, the same-run check, and resuming a
checkpoint that the flat-config layout (before ``SelectorConfig``) wrote."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_extoken.modules import ExTokenActor, TokenSelector
from torchrl_extoken.recipes import RECIPE_GRPO, RECIPE_SELECTOR, run_config
from torchrl_extoken.training import (
    GRPOConfig,
    RecapConfig,
    SelectorConfig,
    config_record,
    format_config,
    train_grpo,
)
from torchrl_extoken.training.run_common import check_same_run

#: the tree of a commit with the flat config (every selector setting a GRPOConfig field)
OLD_TREE = Path(os.environ.get("TORCHRL_EXTOKEN_OLD_TREE", "/work/grid"))

SMALL = dict(rollouts_per_step=8, group_size=4, tasks=[0], eval_init_states=1, eval_every=0,
             collector="single", tokens="selector", selector_every=1, selector_lr=0.01,
             progress=False, checkpoint_every=1)

#: config_record(GRPOConfig(steps=1, **SMALL)) as the flat config wrote it
FLAT_RECORD = {
    "suite": "spatial", "tasks": [0], "train_init_states": None, "train_split": "train",
    "group_size": 4, "rollouts_per_step": 8, "candidates_per_group": None,
    "rollout_filter": None, "steps": 1, "temperature": 1.0, "sampling": "gaussian",
    "noise_std": 0.1, "noise_correlation": 0.0, "noise_std_lr": None,
    "noise_std_bounds": None, "mean_offset": False, "log_prob_level": "element",
    "lr": 3e-05, "anneal_lr": False, "target_kl": None, "adaptive_lr": False, "epochs": 4,
    "minibatch_size": 256, "clip_epsilon": [0.2, 0.28], "max_grad_norm": 1.0,
    "entropy_coef": 0.0, "kl_coef": 0.0, "keep_return_bounds": [0.1, 0.9],
    "advantage": "group", "gae_gamma": 0.99, "gae_lambda": 0.95, "value_lr": 0.001,
    "skip_solved": 0, "tokens": "selector", "token_assignment": "per_group",
    "token_mask": None, "token_draw": "planned", "update_policy": True,
    "selector_every": 1, "selector_lr": 0.01, "selector_epochs": 1,
    "selector_temperature": 2.0, "selector_entropy_coef": 0.0,
    "selector_baseline_decay": 0.9, "selector_baseline": "task", "selector_epsilon": 0.0,
    "eval_every": 0, "eval_init_states": 1, "eval_oracle": False, "eval_oracle_every": 0,
    "eval_decoding": "mean", "eval_num_envs": None,
    "collector": "single", "num_workers": 2, "ray_address": None, "device": "cpu", "seed": 0, "out": None,
    "checkpoint_every": 1, "resume": True, "logger": "csv", "progress": False,
}


def test_the_record_keeps_the_flat_layout_in_its_order():
    assert config_record(GRPOConfig(steps=1, **SMALL)) == FLAT_RECORD
    assert list(config_record(GRPOConfig(steps=1, **SMALL))) == list(FLAT_RECORD)


def test_selector_settings_by_record_name_or_section():
    flat = GRPOConfig(selector_lr=3e-4, selector_epochs=5)
    nested = GRPOConfig(selector=SelectorConfig(lr=3e-4, epochs=5))
    assert flat == nested and flat.selector.epochs == 5
    # record names refine a given section; replace() takes them too
    both = GRPOConfig(selector=SelectorConfig(lr=3e-4), selector_every=2)
    assert (both.selector.lr, both.selector.every) == (3e-4, 2)
    import dataclasses

    assert dataclasses.replace(flat, selector_temperature=1.0).selector.lr == 3e-4
    # RECAP counts its selector's schedule in iterations: its own default
    assert RecapConfig().selector.every == 1 and GRPOConfig().selector.every == 5
    assert RecapConfig(selector_lr=0.1).selector.every == 1


def test_selector_section_validates_with_record_names():
    with pytest.raises(ValueError, match="selector_lr and selector_temperature must be > 0"):
        GRPOConfig(tokens="selector", selector_lr=0.0).validate()
    with pytest.raises(ValueError, match="selector_every must be an integer >= 1, got 0"):
        SelectorConfig(every=0).validate()


def test_validate_only_checks_and_post_init_normalises_the_mask():
    config = GRPOConfig(tokens="uniform", token_mask=torch.ones(10, 3, dtype=torch.bool))
    assert config.token_mask == ((True,) * 3,) * 10
    before = config_record(config)
    config.validate()
    assert config_record(config) == before


def test_same_run_check_accepts_the_flat_record_and_names_a_change():
    check_same_run("ckpt.pt", FLAT_RECORD, GRPOConfig(steps=5, **SMALL))  # steps may change
    with pytest.raises(ValueError, match=r"\['selector_lr'\]"):
        check_same_run("ckpt.pt", FLAT_RECORD, GRPOConfig(steps=1, **{**SMALL,
                                                                     "selector_lr": 0.02}))


def test_run_config_stacks_presets_user_and_mode():
    config = run_config("extoken", ["grpo", "selector"], steps=3, selector_every=2)
    assert config == GRPOConfig(**{**RECIPE_GRPO, **RECIPE_SELECTOR, "selector_every": 2},
                                steps=3, tokens="selector")
    assert config.sources["selector_every"] == "user"
    assert config.sources["selector_lr"] == "selector" and config.sources["lr"] == "grpo"
    text = format_config(config)
    assert "selector_lr" in text and "(selector)" in text and "(mode extoken)" in text
    assert any(line.startswith("seed") and line.endswith("(default)")
               for line in text.splitlines())
    # the mode carries over a base config's sources, and wins over them
    again = run_config("grpo", base=config)
    assert again.tokens is None and again.sources["steps"] == "user"
    with pytest.raises(ValueError, match="contradicts mode 'grpo'"):
        run_config("grpo", tokens="uniform")
    with pytest.raises(ValueError, match="preset"):
        run_config(None, ["nope"])


def _selector():
    return TokenSelector(num_tokens=3, instruction="task_id", num_tasks=10, seed=0)


def _actor():
    return ExTokenActor(instruction="task_id", num_tasks=10, num_tokens=3, seed=0)


_OLD_RUN = """
import sys
from torchrl_extoken.modules import ExTokenActor, TokenSelector
from torchrl_extoken.training import GRPOConfig, train_grpo
train_grpo(GRPOConfig(steps=1, out=sys.argv[1], **{small}),
           ExTokenActor(instruction="task_id", num_tasks=10, num_tokens=3, seed=0),
           selector=TokenSelector(num_tokens=3, instruction="task_id", num_tasks=10, seed=0))
"""


@pytest.mark.skipif(not (OLD_TREE / "torchrl_extoken" / "training" / "grpo.py").exists(),
                    reason="needs the flat-config tree (TORCHRL_EXTOKEN_OLD_TREE)")
def test_a_checkpoint_of_the_flat_config_resumes(tmp_path):
    """A run cut after step 1 by the old code resumes under this one like an uncut run."""
    env = {**os.environ, "PYTHONPATH": str(OLD_TREE), "OMP_NUM_THREADS": "1"}
    subprocess.run([sys.executable, "-c", _OLD_RUN.format(small=SMALL), str(tmp_path / "cut")],
                   check=True, env=env, cwd=tmp_path, capture_output=True)
    saved = torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=False)
    assert "selector_lr" in json.dumps(saved["extra"]["config"])  # the flat layout
    resumed_selector, full_selector = _selector(), _selector()
    resumed = train_grpo(GRPOConfig(steps=2, out=str(tmp_path / "cut"), **SMALL), _actor(),
                         selector=resumed_selector)
    full = train_grpo(GRPOConfig(steps=2, out=str(tmp_path / "full"), **SMALL), _actor(),
                      selector=full_selector)

    def metrics(history):  # a cut run also evaluated at its own last step
        return [{k: v for k, v in row.items() if not k.startswith(("time/", "eval/"))}
                for row in history]

    assert metrics(resumed.history) == metrics(full.history)
    for a, b in zip(resumed_selector.parameters(), full_selector.parameters()):
        assert torch.equal(a, b)
