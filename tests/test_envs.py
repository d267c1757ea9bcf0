"""The embedded suite: specs, determinism, init-state splits, grouping, resets, bad input."""

import functools

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs

from torchrl_extoken.envs import (
    SUITES,
    LiberoLikeEnv,
    get_suite,
    get_task,
    gym_id,
    init_states,
)


def _random_rollout(env, steps, seed):
    gen = torch.Generator().manual_seed(seed)
    env.set_seed(seed)
    td = env.reset()
    states = [td["observation", "state"].clone()]
    for _ in range(steps):
        td.set("action", torch.rand(*env.batch_size, 4, generator=gen) * 2 - 1)
        out, td = env.step_and_maybe_reset(td)
        states.append(out["next", "observation", "state"].clone())
    return torch.stack(states)


@pytest.mark.parametrize("suite", SUITES)
def test_specs_batched(suite):
    env = LiberoLikeEnv(suite, num_envs=3)
    check_env_specs(env, seed=0)


def test_specs_grouped_without_strings():
    env = LiberoLikeEnv("long", num_envs=4, group_repeats=2, instruction_key=None)
    check_env_specs(env, seed=1)
    assert "language_instruction" not in env.observation_spec.keys()


@pytest.mark.slow
def test_specs_in_parallel_env():
    make = functools.partial(LiberoLikeEnv, "spatial", num_envs=3, max_steps=15)
    penv = ParallelEnv(2, make)
    try:
        check_env_specs(penv, seed=0)
        td = penv.rollout(20, break_when_any_done=False)
        assert td.batch_size == torch.Size([2, 3, 20])
        # workers are seeded differently, so their group ids never collide
        ids = td["group_id"].unique()
        assert len(ids) >= 6
    finally:
        penv.close()


def test_gymnasium_env_checker():
    env = gym.make(gym_id("object", "red_cube_to_zone"))
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=3, options={"init_id": 7})
    assert info["init_id"] == 7 and obs.shape == (31,)


@pytest.mark.rendering
def test_gymnasium_env_checker_renders():
    # check_env makes and renders every declared render mode through the env's spec
    env = gym.make(gym_id("object", "red_cube_to_zone"), render_mode="rgb_array")
    check_env(env.unwrapped)
    env.reset(seed=3)
    frame = env.render()
    assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8 and frame.std() > 5
    env.close()


def test_same_seed_same_trajectory():
    a = _random_rollout(LiberoLikeEnv("goal", num_envs=4), 40, seed=5)
    b = _random_rollout(LiberoLikeEnv("goal", num_envs=4), 40, seed=5)
    c = _random_rollout(LiberoLikeEnv("goal", num_envs=4), 40, seed=6)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.equal(a, c)


def test_forced_init_state_is_reproduced():
    env = LiberoLikeEnv("spatial", num_envs=2, split="eval")
    forced = {"reset_task_id": torch.tensor([[2], [2]]), "reset_init_id": torch.tensor([[9], [9]])}
    from tensordict import TensorDict

    td = env.reset(TensorDict(forced, batch_size=[2]))
    assert td["task_id"].squeeze(-1).tolist() == [2, 2]
    assert td["init_id"].squeeze(-1).tolist() == [9, 9]
    torch.testing.assert_close(td["observation", "state"][0], td["observation", "state"][1])
    lay = init_states("spatial", 2, "eval")[0][9]
    # the object's start position in the observation is the layout's
    task = get_task("spatial", 2)
    from torchrl_extoken.envs.suite.layout import layout_object, state_object

    obj = state_object(td["observation", "state"].numpy(), task.obj)[0]
    np.testing.assert_allclose(obj[:2], layout_object(lay, task.obj)[:2], atol=1e-6)


@pytest.mark.parametrize("suite", SUITES)
def test_train_and_eval_init_states_are_disjoint(suite):
    for task_id in range(len(get_suite(suite).tasks)):
        train, _ = init_states(suite, task_id, "train")
        evals, _ = init_states(suite, task_id, "eval")
        assert len(train) >= 50 and len(evals) >= 50
        dists = np.linalg.norm(train[:, None] - evals[None], axis=-1)
        assert dists.min() > 1e-3, f"{suite}/{task_id}: an eval state repeats a train state"


def test_default_split_is_train():
    env = LiberoLikeEnv("spatial", num_envs=1)
    assert env.split == "train"
    td = env.reset()
    lay = init_states("spatial", int(td["task_id"]), "train")[0][int(td["init_id"])]
    np.testing.assert_allclose(td["observation", "state"][0, 4 + 3 * 0:4 + 3 * 0 + 2].numpy()
                               if get_task("spatial", int(td["task_id"])).obj == "red_cube"
                               else lay[3:5], lay[3:5], atol=1e-6)


def test_grouped_reset_identical_within_group_and_different_across():
    env = LiberoLikeEnv("spatial", num_envs=12, group_repeats=4, instruction_key=None)
    env.set_seed(0)
    td = env.reset()
    state, group = td["observation", "state"], td["group_id"].squeeze(-1)
    for g in range(3):
        block = slice(4 * g, 4 * g + 4)
        assert (group[block] == group[4 * g]).all()
        torch.testing.assert_close(state[block], state[4 * g].expand(4, -1))
    assert len(group.unique()) == 3
    assert not torch.allclose(state[0], state[4]) and not torch.allclose(state[4], state[8])


def test_grouped_members_get_the_same_next_init_even_when_they_end_apart():
    env = LiberoLikeEnv("spatial", num_envs=4, group_repeats=2, max_steps=5, instruction_key=None)
    env.set_seed(1)
    initial_group = env.reset()["group_id"][0].clone()
    # end member 0 of group 0 early (by reset), member 1 later: both next episodes match
    from tensordict import TensorDict

    first = env.reset(TensorDict({"_reset": torch.tensor([[True], [False], [False], [False]])},
                                 batch_size=[4])).clone()
    second = env.reset(TensorDict({"_reset": torch.tensor([[False], [True], [False], [False]])},
                                  batch_size=[4]))
    assert first["group_id"][0] == second["group_id"][1] != initial_group
    torch.testing.assert_close(first["observation", "state"][0], second["observation", "state"][1])


def test_partial_reset_only_resets_done_envs():
    env = LiberoLikeEnv("object", num_envs=4, max_steps=6, instruction_key=None)
    env.set_seed(0)
    td = env.reset()
    for _ in range(3):
        td = env.rand_step(td)
        td = td["next"].clone()
    before = td["observation", "state"].clone()

    # TorchRL's convention: the carrier tensordict plus a "_reset" mask (what a
    # Collector passes); rows that are not reset keep their entries
    mask = torch.tensor([[True], [False], [True], [False]])
    out = env.reset(td.set("_reset", mask))
    after = out["observation", "state"]
    torch.testing.assert_close(after[1], before[1])
    torch.testing.assert_close(after[3], before[3])
    # a reset env is back at its init state: the gripper stands at z = 0.15
    assert torch.allclose(after[[0, 2], 2], torch.full((2,), 0.15), atol=2e-3)
    # truncation at max_steps: 3 more steps end envs 1 and 3 (at 6), not 0 and 2 (at 3)
    td = out
    for _ in range(3):
        td = env.rand_step(td)
        done = td["next", "truncated"].squeeze(-1) | td["next", "terminated"].squeeze(-1)
        td = td["next"].clone()
    assert done[1] and done[3] and not done[0] and not done[2]


def test_collector_yields_complete_grpo_groups():
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.envs.utils import RandomPolicy
    from torchrl.objectives.llm import MCAdvantage

    env = LiberoLikeEnv("spatial", num_envs=8, group_repeats=4, max_steps=12,
                        instruction_key=None)
    env.set_seed(0)
    collector = Collector(env, RandomPolicy(env.action_spec), frames_per_batch=8 * 4,
                          total_frames=8 * 12 * 3, trajs_per_batch=8,
                          traj_format="cat", auto_register_policy_transforms=False)
    rb = ReplayBuffer(storage=LazyTensorStorage(10_000))
    rb.append_transform(MCAdvantage(grpo_size=4, prompt_key="group_id",
                                    trajectory_return="sum"))
    n_batches = 0
    for batch in collector:
        rb.extend(batch)
        n_batches += 1
    collector.shutdown()
    assert n_batches >= 2
    data = rb[:]
    assert len(data) > 0 and "advantage" in data.keys()
    # every group written to the buffer holds G whole episodes from one initial state
    first = data["collector", "traj_ids"] if ("collector", "traj_ids") in data.keys(True) else None
    for g in data["group_id"].unique():
        rows = data[data["group_id"].squeeze(-1) == g]
        starts = rows[rows["next", "done"].roll(1, 0).squeeze(-1) | (torch.arange(len(rows)) == 0)]
        assert len(starts) == 4, f"group {g} has {len(starts)} episodes"
        torch.testing.assert_close(starts["observation", "state"],
                                   starts["observation", "state"][:1].expand(4, -1))
    del first


def test_bad_input_errors():
    with pytest.raises(ValueError, match="Unknown suite 'nope'"):
        LiberoLikeEnv("nope")
    with pytest.raises(ValueError, match="Unknown task 'nope'"):
        LiberoLikeEnv("spatial", tasks=["nope"])
    with pytest.raises(ValueError, match="Task id 99 out of range"):
        LiberoLikeEnv("spatial", tasks=[99])
    with pytest.raises(ValueError, match="Unknown split 'test'"):
        LiberoLikeEnv("spatial", split="test")
    with pytest.raises(ValueError, match="multiple of group_repeats"):
        LiberoLikeEnv("spatial", num_envs=5, group_repeats=2)
    env = LiberoLikeEnv("spatial", num_envs=2)
    from tensordict import TensorDict

    with pytest.raises(ValueError, match=r"reset_init_id must hold -1 .*\[0, 50\).*got \[50\]"):
        env.reset(TensorDict({"reset_init_id": torch.tensor([[50], [0]])}, batch_size=[2]))
    td = env.reset()
    with pytest.raises(ValueError, match=r"shape \(2, 4\).*got \(2, 3\)"):
        env.step(td.set("action", torch.zeros(2, 3)))
    with pytest.raises(ValueError, match="Non-finite action nan at sub-env 1, dim 2"):
        env.step(td.set("action", torch.tensor([[0.0] * 4, [0.0, 0.0, float("nan"), 0.0]])))


def test_diverging_simulation_truncates_and_flags_without_crashing():
    env = LiberoLikeEnv("spatial", num_envs=2, instruction_key=None)
    env.set_seed(0)
    td = env.reset()
    env.sim.datas[1].qvel[:] = 1e12  # blow up sub-env 1
    td = env.step(td.set("action", torch.zeros(2, 4)))
    nxt = td["next"]
    assert nxt["diverged"].squeeze(-1).tolist() == [False, True]
    assert nxt["truncated"].squeeze(-1).tolist() == [False, True]
    assert not nxt["terminated"].any()
    _, td = env.step_and_maybe_reset(td)
    assert torch.isfinite(td["observation", "state"]).all()
    assert not td["diverged"].any()


def test_reset_targets_reach_the_env_through_wrappers():
    from torchrl_extoken.transforms import ExplorationTokenTransform, make_chunked_env

    env = make_chunked_env(LiberoLikeEnv("spatial", num_envs=3, init_state_mode="cycle"), 8)
    env.append_transform(ExplorationTokenTransform(6))
    env.set_reset_targets([1, 1, 0], [3, 4, -1])
    td = env.reset()
    assert td["task_id"].squeeze(-1).tolist() == [1, 1, 0]
    assert td["init_id"].squeeze(-1).tolist()[:2] == [3, 4]
    # one-shot: the next reset chooses as usual again
    td = env.reset()
    assert td["task_id"].squeeze(-1).tolist() != [1, 1, 0] or td["init_id"].squeeze(-1).tolist()[:2] != [3, 4]
    with pytest.raises(ValueError, match=r"task_ids must hold one id per sub-env \(3\), got shape \(2,\)"):
        env.set_reset_targets([1, 2])


def test_reset_targets_refuse_ids_the_env_does_not_have():
    # -1 means "choose as usual"; any other negative id used to mean that too, silently
    env = LiberoLikeEnv("spatial", num_envs=2, tasks=[0, 3], n_init_states=5)
    env.set_reset_targets([-1, 3], [0, -1])  # both -1 forms stay valid
    assert env.reset()["task_id"].squeeze(-1).tolist()[1] == 3
    with pytest.raises(ValueError, match=r"task_ids must hold -1 \(choose as usual\) or one of "
                                         r"this env's tasks \[0, 3\] .*got \[-2\] at sub-env\(s\) \[0\]"):
        env.set_reset_targets([-2, 0], [0, 0])
    with pytest.raises(ValueError, match=r"tasks \[0, 3\] .*got \[1\] at sub-env\(s\) \[1\]"):
        env.set_reset_targets([0, 1])
    with pytest.raises(ValueError, match=r"init_ids must hold -1 .*\[0, 5\) \('train' split\).*got \[-3, 5\]"):
        env.set_reset_targets(None, [-3, 5])
    with pytest.raises(TypeError, match="task_ids must be an integer tensor, got dtype torch.float32"):
        env.set_reset_targets([0.0, 3.0])
    from tensordict import TensorDict

    with pytest.raises(ValueError, match=r"reset_task_id must hold -1 .*got \[-5\]"):
        env.reset(TensorDict({"reset_task_id": torch.tensor([[-5], [0]])}, batch_size=[2]))


def test_collected_step_entries_never_change_after_later_steps_and_resets():
    # Regression: the flag entries a step returned shared memory with the env's flag
    # arrays, and a partial reset cleared them inside already-collected steps.
    env = LiberoLikeEnv("spatial", num_envs=4, max_steps=3, instruction_key=None)
    env.set_seed(0)
    td = env.reset()
    kept = []
    for _ in range(8):  # episodes of 3 steps: several partial resets in between
        td = env.rand_action(td)
        out, td = env.step_and_maybe_reset(td)
        kept.append((out["next"].clone(), out["next"]))  # a snapshot, and the live output
    keys = ("success", "terminated", "truncated", "done", "diverged", "reward",
            "task_id", "init_id", "group_id", ("observation", "state"))
    for snapshot, live in kept:
        for key in keys:
            assert torch.equal(snapshot[key], live[key]), key
    assert any(bool(live["truncated"].any()) for _, live in kept), "needs truncated episodes"
