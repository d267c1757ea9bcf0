"""Scripted experts: success per feasible mode, failure on infeasible modes, distinct modes."""

import numpy as np
import pytest

from torchrl_extoken.envs import SUITES, generate_demos, get_suite, get_task, init_states
from torchrl_extoken.envs.suite.experts import ScriptedExpert, rollout_experts
from torchrl_extoken.tokens.paths import resample, to_task_frame

PER_MODE = 4
#: each test simulates a whole suite: spatial in the fast lane, every suite in the full run
SUITE_PARAMS = [s if s == "spatial" else pytest.param(s, marks=pytest.mark.slow) for s in SUITES]


def _pairs(suite, task_id, feasible=True, per_mode=PER_MODE, split="train"):
    task = get_task(suite, task_id)
    layouts, variants = init_states(suite, task_id, split)
    inits, modes = [], []
    for m in range(len(task.modes)):
        ok = [i for i in range(len(layouts))
              if task.feasible_modes(layouts[i], variants[i])[m] == feasible]
        inits += ok[:per_mode]
        modes += [m] * len(ok[:per_mode])
    return np.array(inits), np.array(modes)


@pytest.mark.parametrize("suite", SUITE_PARAMS)
def test_expert_succeeds_on_every_feasible_mode(suite):
    for task_id, task in enumerate(get_suite(suite).tasks):
        for split in ("train", "eval"):
            inits, modes = _pairs(suite, task_id, split=split)
            out = rollout_experts(suite, task_id, inits, modes, split=split,
                                  rng=np.random.default_rng(task_id))
            assert set(modes.tolist()) == set(range(len(task.modes)))
            rate = out["success"].mean()
            assert rate >= 0.95, f"{suite}/{task.name} [{split}]: expert success {rate:.2f}"


@pytest.mark.parametrize("suite", SUITE_PARAMS)
def test_infeasible_modes_fail(suite):
    """The layout decides which modes work: that is what the selector has to learn."""
    for task_id, task in enumerate(get_suite(suite).tasks):
        inits, modes = _pairs(suite, task_id, feasible=False, per_mode=3)
        if len(inits) == 0:
            continue
        out = rollout_experts(suite, task_id, inits, modes, rng=np.random.default_rng(0))
        assert out["success"].mean() <= 0.2, f"{suite}/{task.name}: infeasible modes succeed"


def _task_frame_paths(ds, points=32):
    """End-effector paths in each demo's task frame, resampled to ``points``."""
    td = ds.td
    paths = resample(td["steps", "ee_pos"], td["length"], points)
    return to_task_frame(paths, td["frame_origin"], td["frame_yaw"]).numpy()


@pytest.mark.parametrize("suite", SUITE_PARAMS)
def test_modes_really_differ(suite):
    ds = generate_demos(suite, demos_per_task=15, seed=0, progress=False)
    paths = _task_frame_paths(ds).reshape(len(ds), -1)
    for task_id, task in enumerate(get_suite(suite).tasks):
        idx = ds.task_indices(task_id).numpy()
        modes = ds.td["mode"].numpy()[idx]
        x = paths[idx]
        d = np.linalg.norm(x[:, None] - x[None], axis=-1)
        same = modes[:, None] == modes[None]
        off_diag = ~np.eye(len(idx), dtype=bool)
        within = d[same & off_diag].mean()
        between = d[~same].mean()
        assert between > 1.5 * within, (
            f"{suite}/{task.name}: between-mode distance {between:.3f} vs within {within:.3f}"
        )


def test_expert_reports_its_mode_and_rejects_unknown_modes():
    task = get_task("object", 0)
    layouts, _ = init_states("object", 0)
    expert = ScriptedExpert(task, "drag", layouts[0])
    assert expert.mode == "drag" and expert.mode_index == 1
    with pytest.raises(ValueError, match="Unknown mode 'fly'"):
        ScriptedExpert(task, "fly", layouts[0])
