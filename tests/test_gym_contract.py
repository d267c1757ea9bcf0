"""GymGRPOEnv: any gymnasium env with seeded resets meets the GRPO env contract.

The foreign env here is gymnasium's MountainCarContinuous (classic control: a seeded
start, a bounded 1-D action, no success entry, so success comes from a predicate or from
an info key a small gym wrapper adds). The broken variants at the end are real gym
subclasses and a real GymGRPOEnv subclass, each rejected by check_grpo_env by name.
"""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.envs.classic_control.continuous_mountain_car import Continuous_MountainCarEnv
from torchrl.envs import TransformedEnv

from torchrl_extoken.envs import GRPOEnvContractError, check_grpo_env
from torchrl_extoken.envs.adapters.gym import GymGRPOEnv

CAR = functools.partial(gym.make, "MountainCarContinuous-v0")
# a second task with the same spaces: the goal also needs some speed
FAST_CAR = functools.partial(gym.make, "MountainCarContinuous-v0", goal_velocity=0.02)


def reached(obs, reward, terminated, truncated, info):
    """MountainCar terminates exactly when the car reaches the goal."""
    return terminated


def moving_right(obs, reward, terminated, truncated, info):
    """An easy 'success' that random actions reach at different times."""
    return obs[1] > 0.002


class GoalInfo(gym.Wrapper):
    """Reports the goal in the info dict, as Meta-World reports ``info["success"]``."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, "goal_reached": terminated}


def car_with_goal_info():
    return GoalInfo(CAR())


def car_env(num_envs=4, **kwargs):
    kwargs.setdefault("success_fn", reached)
    kwargs.setdefault("max_steps", 40)
    return GymGRPOEnv([CAR, FAST_CAR], num_envs, **kwargs)


def states(td):
    return td["observation", "state"]


# --------------------------------------------------------------------------- the contract
def test_check_grpo_env_passes_bare_grouped_and_transformed():
    check_grpo_env(car_env(4, group_repeats=2))
    check_grpo_env(car_env(3, device="cpu"))
    check_grpo_env(GymGRPOEnv(car_with_goal_info, 2, success_key="goal_reached",
                              init_state_mode="cycle"))
    check_grpo_env(TransformedEnv(car_env(4, group_repeats=4)), check_specs=False)


def test_entries_specs_and_attributes():
    env = car_env(4, group_repeats=2, n_init_states=7, group_id_offset=100)
    td = env.reset()
    assert states(td).dtype == torch.float32 and states(td).shape == (4, 2)
    for key in ("task_id", "init_id", "group_id"):
        assert td[key].dtype == torch.int64 and td[key].shape == (4, 1)
    assert td["success"].dtype == torch.bool and not td["success"].any()
    assert env.action_spec.space.low.tolist() == [[-1.0]] * 4
    assert env.n_init_states == 7 and env.observation_spec["init_id"].space.n == 7
    assert env.task_ids.tolist() == [0, 1] and env.max_steps == 40
    assert (td["group_id"] >= 100).all()
    # max_steps default: the task envs' spec.max_episode_steps
    assert GymGRPOEnv(CAR, success_fn=reached).max_steps == 999


def test_same_ids_same_start_and_init_ids_are_seeds():
    env = car_env(4, seed_offset=500)
    env.set_reset_targets([0, 1, 0, 1], [3, 3, 4, 4])
    first = env.reset()
    env.set_reset_targets([0, 1, 0, 1], [3, 3, 4, 4])
    assert torch.equal(states(first), states(env.reset()))
    # a fresh env, other draws, same ids: same starts (reruns see the same starts)
    other = car_env(4, seed_offset=500, seed=9)
    other.set_reset_targets([0, 1, 0, 1], [3, 3, 4, 4])
    assert torch.equal(states(first), states(other.reset()))
    # init id k is the reset seed seed_offset + k of the gym env itself
    raw, _ = CAR().reset(seed=503)
    assert np.allclose(states(first)[0].numpy(), raw)
    assert not torch.equal(states(first)[0], states(first)[2])  # init 3 vs 4


def test_a_seed_table_maps_init_ids_to_seeds():
    env = GymGRPOEnv(CAR, 2, seeds=[11, 22, 33], success_fn=reached, max_steps=10)
    assert env.n_init_states == 3 and env.reset_seed(1) == 22
    env.set_reset_targets([0, 0], [2, 1])
    td = env.reset()
    assert np.allclose(states(td)[0].numpy(), CAR().reset(seed=33)[0])
    assert np.allclose(states(td)[1].numpy(), CAR().reset(seed=22)[0])


def test_groups_share_their_start_over_partial_resets():
    # members act differently, so they finish at different times; their k-th episodes
    # still start from one state, with one group id
    env = GymGRPOEnv(CAR, 4, group_repeats=2, success_fn=moving_right, max_steps=15)
    td = env.reset()
    blocks = states(td).reshape(2, 2, -1)
    assert torch.equal(blocks[:, 0], blocks[:, 1])
    assert td["group_id"][0] == td["group_id"][1] != td["group_id"][2]
    torch.manual_seed(0)
    roll = env.rollout(60, break_when_any_done=False)
    done = roll["next", "done"].squeeze(-1)
    assert done.any(1).all() and not torch.equal(done[0], done[1])  # different end times
    for a, b in ((0, 1), (2, 3)):
        starts = []
        for i in (a, b):
            first = torch.cat([torch.tensor([True]), done[i, :-1]])
            starts.append((states(roll)[i][first], roll["group_id"][i][first].squeeze(-1)))
        k = min(len(starts[0][0]), len(starts[1][0]))
        assert k >= 2
        assert torch.equal(starts[0][0][:k], starts[1][0][:k])
        assert torch.equal(starts[0][1][:k], starts[1][1][:k])


def test_minus_one_keeps_the_envs_own_choice():
    plain, forced = car_env(4, seed=3), car_env(4, seed=3)
    forced.set_reset_targets([-1] * 4, [-1] * 4)
    a, b = plain.reset(), forced.reset()
    for key in ("task_id", "init_id", "group_id"):
        assert torch.equal(a[key], b[key])
    assert torch.equal(states(a), states(b))
    # one id forced, the other chosen as usual
    mixed = car_env(4, seed=3)
    mixed.set_reset_targets([1, -1, 1, -1], [-1, 6, -1, 6])
    c = mixed.reset()
    assert c["task_id"][[0, 2]].squeeze(-1).tolist() == [1, 1]
    assert c["init_id"][[1, 3]].squeeze(-1).tolist() == [6, 6]
    assert torch.equal(c["init_id"][[0, 2]], a["init_id"][[0, 2]])
    assert torch.equal(c["task_id"][[1, 3]], a["task_id"][[1, 3]])
    # targets hold for one reset only; forcing does not shift the env's own draws
    again, plain_again = mixed.reset(), plain.reset()
    assert torch.equal(again["task_id"], plain_again["task_id"])
    assert torch.equal(again["init_id"], plain_again["init_id"])


def test_bad_ids_are_named():
    env = car_env(2, n_init_states=5)
    with pytest.raises(ValueError, match=r"task_ids must hold -1 .* \[0, 2\).* got \[2\] at "
                                         r"sub-env\(s\) \[1\]"):
        env.set_reset_targets([0, 2], [0, 0])
    with pytest.raises(ValueError, match=r"init_ids .* \[0, 5\).* got \[5\]"):
        env.set_reset_targets([0, 0], [5, 0])
    with pytest.raises(ValueError, match=r"got \[-2\]"):
        env.set_reset_targets([0, 0], [-2, 0])
    with pytest.raises(ValueError, match=r"one id per sub-env \(2\)"):
        env.set_reset_targets([0, 0, 0], None)
    with pytest.raises(TypeError, match="init_ids must be an integer tensor"):
        env.set_reset_targets(None, [0.5, 1.0])
    with pytest.raises(ValueError, match=r"init_id 5 out of range \[0, 5\)"):
        env.reset_seed(5)


def test_bad_envs_and_arguments_are_named():
    with pytest.raises(TypeError, match=r"task 1 \('cartpole'\) has a Discrete action space"):
        GymGRPOEnv([CAR, functools.partial(gym.make, "CartPole-v1")], success_fn=reached,
                   task_names=["car", "cartpole"])
    with pytest.raises(ValueError, match=r"task 1 observes shape \(3,\), task 0 \(2,\)"):
        GymGRPOEnv([CAR, functools.partial(gym.make, "Pendulum-v1")], success_fn=reached)
    with pytest.raises(ValueError, match="num_envs=3 must be a multiple of group_repeats=2"):
        car_env(3, group_repeats=2)
    with pytest.raises(ValueError, match="seeds must be distinct"):
        car_env(2, seeds=[1, 2, 2])
    with pytest.raises(ValueError, match="n_init_states=4 disagrees with the 3 seeds"):
        car_env(2, seeds=[1, 2, 3], n_init_states=4)
    with pytest.raises(ValueError, match="max_steps=None needs every task env"):
        GymGRPOEnv(Continuous_MountainCarEnv, success_fn=reached)
    with pytest.raises(TypeError, match="not a gymnasium env"):
        GymGRPOEnv(lambda: object(), success_fn=reached, max_steps=5)


# --------------------------------------------------------------------------- episodes
def test_success_from_an_info_key_terminates_with_reward_one():
    # energy pumping (push along the velocity) reaches MountainCar's goal
    env = GymGRPOEnv(car_with_goal_info, 2, success_key="goal_reached", max_steps=400)
    env.set_reset_targets([0, 0], [0, 1])
    td = env.reset()
    done = torch.zeros(2, dtype=torch.bool)
    reward_at_end = torch.zeros(2)
    for _ in range(400):
        td["action"] = torch.where(states(td)[:, 1:2] >= 0, 1.0, -1.0)
        td["_step"] = ~done  # a sub-env that ended is not stepped again
        td = env.step(td)["next"]
        ended = td["done"].squeeze(-1) & ~done
        reward_at_end[ended] = td["reward"].squeeze(-1)[ended]
        done |= ended
        if done.all():
            break
    assert td["success"].all() and td["terminated"].all() and not td["truncated"].any()
    assert reward_at_end.tolist() == [1.0, 1.0]


def test_max_steps_truncates_and_env_reward_passes_through():
    env = car_env(2, max_steps=5, reward="env")
    roll = env.rollout(10, break_when_any_done=True)
    assert roll.shape[1] == 5
    assert roll["next", "truncated"][:, -1].all() and not roll["next", "success"].any()
    assert (roll["next", "reward"] < 0).any()  # MountainCar's action cost, not 0/1


def test_partial_steps_freeze_masked_sub_envs():
    env = car_env(2)
    td = env.reset()
    td["action"] = torch.ones(2, 1)
    td["_step"] = torch.tensor([True, False])
    nxt = env.step(td)["next"]
    assert not torch.equal(states(nxt)[0], states(td)[0])
    assert torch.equal(states(nxt)[1], states(td)[1])


@pytest.mark.slow
def test_parallel_env_passes_the_contract():
    env = GymGRPOEnv(CAR, 2, group_repeats=2, success_fn=reached, max_steps=20, parallel=True)
    try:
        check_grpo_env(env)
        env.set_reset_targets([0, 0], [3, 3])
        par = states(env.reset())
    finally:
        env.close()
    serial = car_env(2)
    serial.set_reset_targets([0, 0], [3, 3])
    assert torch.equal(par, states(serial.reset()))


# --------------------------------------------------------------------------- rejected envs
class SeedIgnoringCar(Continuous_MountainCarEnv):
    """Starts from its own RNG whatever the seed: resets ignore the init-state id."""

    def reset(self, *, seed=None, options=None):
        return super().reset(seed=None, options=options)


class NarrowActionCar(Continuous_MountainCarEnv):
    """Declares a 2-D action but takes a 1-D one: a wrong action shape."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def step(self, action):
        if np.shape(action) != (1,):
            raise ValueError(f"MountainCarContinuous takes an action of shape (1,), got "
                             f"{np.shape(action)}")
        return super().step(action)


class PerMemberSeeds(GymGRPOEnv):
    """Gives each sub-env its own seed: groups that do not share a start."""

    def _reset_kwargs(self, i):
        kwargs = super()._reset_kwargs(i)
        return {**kwargs, "seed": kwargs["seed"] + 1000 * i}


def test_an_env_without_the_success_key_is_rejected_by_name():
    env = GymGRPOEnv(CAR, 2, success_key="success", max_steps=10)
    with pytest.raises(GRPOEnvContractError, match="step info has no 'success' key"):
        check_grpo_env(env)


def test_resets_that_ignore_the_init_id_are_rejected_by_name():
    env = GymGRPOEnv(SeedIgnoringCar, 4, group_repeats=2, success_fn=reached, max_steps=10)
    with pytest.raises(GRPOEnvContractError) as err:
        check_grpo_env(env)
    text = str(err.value)
    assert "two resets onto the same (task, init) ids gave different" in text
    assert "members of a group" in text


def test_groups_that_do_not_share_a_start_are_rejected_by_name():
    env = PerMemberSeeds(CAR, 4, group_repeats=2, success_fn=reached, max_steps=10)
    with pytest.raises(GRPOEnvContractError) as err:
        check_grpo_env(env)
    assert err.value.problems == [
        "the 2 members of a group (group_repeats=2) start from different "
        "('observation', 'state')"]


def test_a_wrong_action_shape_is_rejected_by_name():
    env = GymGRPOEnv(NarrowActionCar, 2, success_fn=reached, max_steps=10)
    assert env.action_spec.shape == (2, 2)
    with pytest.raises(GRPOEnvContractError, match=r"check_env_specs fails: .*action of "
                                                   r"shape \(1,\), got \(2,\)"):
        check_grpo_env(env)


class ConstantStartCar(Continuous_MountainCarEnv):
    """Always starts from the same state: reproducible, but it ignores the init-state id."""

    def reset(self, *, seed=None, options=None):
        return super().reset(seed=0, options=options)


def test_a_constant_start_that_ignores_the_init_id_is_rejected_by_name():
    env = GymGRPOEnv(ConstantStartCar, 4, group_repeats=2, success_fn=reached, max_steps=10)
    with pytest.raises(GRPOEnvContractError) as err:
        check_grpo_env(env)
    assert err.value.problems == [
        "init ids 0 and 1 of task 0 gave the same [('observation', 'state')]: resets ignore "
        "the init-state id (pass distinct_init_states=False if its init states may coincide)"]
    check_grpo_env(env, distinct_init_states=False)  # the opt-out
