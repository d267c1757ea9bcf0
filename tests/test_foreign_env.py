"""The whole pipeline on an env that is not the embedded suite, through its GRPOEnvSpec.

The env is a gymnasium point-reaching task written here, shaped unlike both the suite
and Meta-World (a 7-entry state, 3-D actions, no language, one task, 30-step episodes),
so that what the pipeline needs from an env is the contract and nothing more: demos from
a scripted policy and from the user's own trajectories, tokens, the warm-up, GRPO in the
grpo and extoken modes, and the evaluation, all at tiny sizes.
"""

from __future__ import annotations

import dataclasses
import functools

import gymnasium as gym
import numpy as np
import pytest
import torch

from torchrl_extoken.envs import GRPOEnvSpec, GymGRPOEnv, check_grpo_env, env_sizes, env_spec
from torchrl_extoken.envs.user_demos import StateLayout, collect_demos, demos_from_trajectories
from torchrl_extoken.evaluation import evaluate, evaluate_tokens
from torchrl_extoken.recipes import make_actor, make_book, make_selector, make_warmup, prepare_rl
from torchrl_extoken.training import GRPOConfig, config_record, train_grpo

STEP = 0.1
TOLERANCE = 0.1


class PointReach(gym.Env):
    """Move a point to a goal; the start and goal are functions of the reset seed."""

    observation_space = gym.spaces.Box(-2.0, 2.0, (7,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)

    def reset(self, *, seed=None, options=None):
        rng = np.random.default_rng(seed)
        self.pos = rng.uniform(-0.5, 0.5, 3)
        self.goal = rng.uniform(-0.5, 0.5, 3)
        return self._obs(), {"success": False}

    def _obs(self):
        return np.concatenate([self.pos, [1.0], self.goal]).astype(np.float32)

    def step(self, action):
        self.pos = np.clip(self.pos + STEP * np.asarray(action), -1.5, 1.5)
        success = bool(np.linalg.norm(self.pos - self.goal) < TOLERANCE)
        return self._obs(), 0.0, success, False, {"success": success}


def reach_expert(observation: np.ndarray, task_id: int) -> np.ndarray:
    return np.clip((observation[4:7] - observation[0:3]) / STEP, -1.0, 1.0)


@dataclasses.dataclass(frozen=True)
class PointReachFactory:
    """The spec's factory: train seeds 0.., eval seeds 10_000.."""

    def __call__(self, num_envs, *, tasks=None, split="train", n_init_states=None,
                 init_state_mode="random", group_repeats=None, group_id_offset=0,
                 instruction_key=None, max_steps=None):
        return GymGRPOEnv([functools.partial(PointReach)], num_envs,
                          n_init_states=n_init_states or 20,
                          seed_offset=0 if split == "train" else 10_000,
                          group_repeats=group_repeats, group_id_offset=group_id_offset,
                          init_state_mode=init_state_mode, success_key="success",
                          max_steps=max_steps or 30, task_names=["reach"])


SPEC = GRPOEnvSpec("point_reach", PointReachFactory(), ("reach",), max_steps=30,
                   n_init_states=20)
LAYOUT = StateLayout(ee=slice(0, 3), gripper=slice(3, 4), goal=slice(4, 7))


@pytest.fixture(scope="module")
def demos():
    return collect_demos(SPEC, reach_expert, LAYOUT, demos_per_task=16, action_noise=0.2,
                         num_envs=8, seed=0)


@pytest.fixture(scope="module")
def warm(demos):
    book = make_book(demos, K=2, seed=0)
    run = make_warmup(demos, book, chunk_size=4, steps=40, instruction="task_id",
                      demos_used="all", decoding="mean", progress=False, seed=0)
    selector, _ = make_selector(demos, book, steps=5, seed=0)
    return book, run, selector


def test_the_spec_builds_contract_envs_and_reads_sizes():
    check_grpo_env(SPEC.make(4, group_repeats=2))
    assert env_sizes(SPEC) == (7, 3)
    assert env_spec(SPEC) is SPEC and SPEC.task_ids(["reach"]) == [0]
    # the factory gets the spec's init-state count: the planner draws ids from that range
    assert dataclasses.replace(SPEC, n_init_states=35).make(2).n_init_states == 35
    cfg = GRPOConfig(suite=SPEC, rollouts_per_step=8, group_size=4).validate()
    assert config_record(cfg)["suite"] == "point_reach"
    # the env cannot keep its own draws to a task subset: every start is planned
    assert cfg.plans_every_start


def test_bad_specs_and_uses_are_named():
    with pytest.raises(ValueError, match="task_names is empty"):
        GRPOEnvSpec("x", PointReachFactory(), (), max_steps=10)
    with pytest.raises(TypeError, match="factory must be callable"):
        GRPOEnvSpec("x", None, ("a",), max_steps=10)
    with pytest.raises(TypeError, match="a GRPOEnvSpec, got int"):
        env_spec(3)
    with pytest.raises(ValueError, match=r"Task id 4 out of range for 'point_reach'"):
        SPEC.resolve_task(4)
    with pytest.raises(ValueError, match=r"n_init_states must be in \[1, 20\]"):
        SPEC.make(2, n_init_states=21)
    with pytest.raises(ValueError, match="write no language instruction.*instruction='task_id'"):
        SPEC.make(2, instruction_key="language_instruction")
    with pytest.raises(ValueError, match="token_draw='planned'"):
        GRPOConfig(suite=SPEC, tokens="uniform", token_draw="at_reset").validate()


def test_scripted_demos_have_the_layout_and_a_seeded_noise(demos):
    assert len(demos) == 16 and bool(demos.td["success"].all())
    steps = demos.td["steps"]
    assert steps["observation", "state"].shape == (16, 31, 7)
    assert steps["action"].shape == (16, 31, 3)
    assert steps["object_pos"].shape == (16, 31, 1, 3)  # no object: the end effector's stand-in
    assert torch.equal(steps["ee_pos"], steps["observation", "state"][..., 0:3])
    assert demos.td["init_id"].tolist() == list(range(16))
    assert demos.meta["modes"] == "unknown" and demos.mode_name(0) == "unknown"
    # the frame's heading points from the start to the goal
    first = steps["observation", "state"][:, 0]
    heading = first[:, 4:7] - first[:, 0:3]
    assert torch.allclose(demos.td["frame_yaw"], torch.atan2(heading[:, 1], heading[:, 0]))
    def actions(seed):
        return collect_demos(SPEC, reach_expert, LAYOUT, demos_per_task=16, action_noise=0.2,
                             num_envs=8, seed=seed).td["steps", "action"]

    assert torch.equal(actions(0), steps["action"]) and not torch.equal(actions(1), steps["action"])


def test_user_trajectories_make_the_same_dataset(demos):
    trajs = []
    for i in range(len(demos)):
        n = int(demos.td["length"][i])
        trajs.append({"observation": demos.td["steps", "observation", "state"][i, : n + 1],
                      "action": demos.td["steps", "action"][i, :n],
                      "task_id": 0, "init_id": int(demos.td["init_id"][i]), "success": True})
    rebuilt = demos_from_trajectories(trajs, LAYOUT, task_names=["reach"], name="point_reach",
                                      max_steps=30)
    for key in ("length", "success", "init_id", "frame_origin", "frame_yaw"):
        assert torch.equal(rebuilt.td[key], demos.td[key]), key
    assert torch.equal(rebuilt.td["steps", "mask"], demos.td["steps", "mask"])
    mask = demos.td["steps", "mask"]
    assert torch.equal(rebuilt.td["steps", "observation", "state"][mask],
                       demos.td["steps", "observation", "state"][mask])
    with pytest.raises(ValueError, match=r"Trajectory 0: 'observation' must be \[T \+ 1, S\]"):
        demos_from_trajectories([{"observation": torch.zeros(3, 7), "action": torch.zeros(3, 3),
                                  "task_id": 0}], LAYOUT, task_names=["reach"])
    with pytest.raises(ValueError, match="Trajectory 0: task_id must be an int in"):
        demos_from_trajectories([{"observation": torch.zeros(4, 7), "action": torch.zeros(3, 3),
                                  "task_id": 2}], LAYOUT, task_names=["reach"])
    with pytest.raises(ValueError, match=r"objects\[0\]=slice\(8, 11.*outside the state"):
        demos_from_trajectories(trajs[:1], StateLayout(ee=slice(0, 3), gripper=slice(3, 4),
                                                       objects=[slice(8, 11)]),
                                task_names=["reach"])


def test_the_policy_takes_its_sizes_from_the_env(warm):
    _, run, _ = warm
    for actor in run.policies.values():
        assert (actor.net.state_dim, actor.net.action_dim) == (7, 3)
    actor = make_actor(2, instruction="task_id", env=SPEC, chunk_size=4)
    assert (actor.net.state_dim, actor.net.action_dim, actor.net.num_tasks) == (7, 3, 1)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["grpo", "extoken"])
def test_grpo_and_extoken_train_and_evaluate_on_it(warm, mode, tmp_path):
    book, run, selector = warm
    actor = run.policies["baseline" if mode == "grpo" else "extoken"]
    tokens = None if mode == "grpo" else "selector"
    cfg = GRPOConfig(suite=SPEC, rollouts_per_step=16, group_size=4, steps=2, lr=1e-4,
                     tokens=tokens, eval_init_states=4, eval_every=1, collector="single",
                     progress=False, out=str(tmp_path))
    result = train_grpo(cfg, actor, selector=selector if tokens else None)
    assert [e["step"] for e in result.evals] == [0, 1, 2]
    assert set(result.evals[-1]["per_task"]) == {"reach"}
    assert result.history[-1]["charts/interactions"] > 0
    for row in result.history:
        if row["train/skipped"] == 0:  # on-policy: the first minibatch's ratio is 1
            assert row["losses/ratio_first"] == pytest.approx(1.0, abs=1e-5)
    assert (tmp_path / "result.json").is_file()
    ev = evaluate(actor, SPEC, tokens=selector if tokens else None, n_init_states=5,
                  progress=False)
    assert ev.success.shape == (1, 5) and ev.suite == "point_reach"
    assert ev.frame_origin is None  # the task frame is the embedded suite's
    if mode == "extoken":
        sweep = evaluate_tokens(actor, SPEC, n_init_states=3, progress=False)
        assert sweep.success.shape == (2, 1, 3)


@pytest.mark.slow
def test_prepare_rl_takes_the_users_demos(demos):
    start = prepare_rl(SPEC, demos=demos, K=2, warmup_steps=3, selector_warmup_steps=2,
                       progress=False)
    assert start.demos is demos and start.book.K == 2
    assert start.warmup.policies["extoken"].net.state_dim == 7
    with pytest.raises(ValueError, match="needs demos="):
        prepare_rl(SPEC, K=2, warmup_steps=3, progress=False)
