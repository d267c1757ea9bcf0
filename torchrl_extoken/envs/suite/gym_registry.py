"""Gymnasium registration: one single-task environment per suite task.

For users outside TorchRL (or for ``gymnasium.utils.env_checker``). Ids look like
``ExToken/spatial-red_cube_to_plate-v0``; :func:`register_envs` registers all of them
and runs on import of :mod:`torchrl_extoken.envs`.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from ..spec import N_INIT_STATES
from .layout import STATE_DIM
from .sim import ACTION_DIM, BatchedSim
from .suites import SUITES, get_suite, init_states

__all__ = ["LiberoLikeGymEnv", "register_envs", "gym_id"]


def gym_id(suite: str, task: str) -> str:
    """The gymnasium id of a task.

    Example:
        >>> gym_id("spatial", "red_cube_to_plate")
        'ExToken/spatial-red_cube_to_plate-v0'
    """
    return f"ExToken/{suite}-{task}-v0"


class LiberoLikeGymEnv(gym.Env):
    """One task of the embedded suite as a gymnasium environment.

    Observation: the 31-float state vector (docs/CONTRACTS.md). Action: ``[-1, 1]^4``.
    Reward 1 on success, where the episode terminates; truncation at the suite's
    ``max_steps`` (or on a diverged simulation, with ``info["diverged"]``).
    ``reset(options={"init_id": i})`` starts from a chosen init state.

    Args:
        suite: suite name.
        task: task id or name.
        split: ``"train"`` or ``"eval"`` init states.
        render_mode: ``None`` or ``"rgb_array"`` (64x64 offscreen).

    Example:
        >>> env = LiberoLikeGymEnv("spatial", 0)
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, info["init_id"] >= 0
        ((31,), True)
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(self, suite: str, task: int | str, split: str = "train", render_mode=None):
        s = get_suite(suite)
        self.task_id = s.resolve_task(task)
        self.task = s.tasks[self.task_id]
        self.max_steps = s.max_steps
        self.layouts = init_states(suite, self.task_id, split)[0]
        self.render_mode = render_mode
        self.sim = BatchedSim(1)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self._elapsed = 0
        self._init_id = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        init_id = options.get("init_id")
        if init_id is None:
            init_id = int(self.np_random.integers(N_INIT_STATES))
        if not 0 <= int(init_id) < len(self.layouts):
            raise ValueError(
                f"init_id {init_id} out of range: expected 0 <= id < {len(self.layouts)}."
            )
        self._init_id = int(init_id)
        self.sim.reset([0], [self.layouts[self._init_id]])
        self._elapsed = 0
        return self.sim.states()[0].astype(np.float32), {"init_id": self._init_id}

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"Expected an action of shape ({ACTION_DIM},), got {action.shape}.")
        if not np.isfinite(action).all():
            raise ValueError(f"Non-finite action {action.tolist()}; expected finite values.")
        states, diverged = self.sim.step(np.clip(action, -1, 1)[None])
        self._elapsed += 1
        success = bool(self.task.success(states)[0]) and not diverged[0]
        truncated = (self._elapsed >= self.max_steps or bool(diverged[0])) and not success
        info = {"success": success, "diverged": bool(diverged[0]), "init_id": self._init_id}
        return states[0].astype(np.float32), float(success), success, truncated, info

    def render(self):
        if self.render_mode == "rgb_array":
            return self.sim.render([0])[0].transpose(1, 2, 0)
        return None

    def close(self):
        self.sim.close()


def register_envs() -> list[str]:
    """Registers every task of every suite with gymnasium; returns the ids.

    Example:
        >>> "ExToken/long-red_cube_plate_blue_cube_zone-v0" in register_envs()
        True
    """
    ids = []
    for suite in SUITES:
        for task in get_suite(suite).task_names:
            env_id = gym_id(suite, task)
            if env_id not in gym.registry:
                gym.register(
                    env_id,
                    entry_point=LiberoLikeGymEnv,
                    kwargs={"suite": suite, "task": task},
                    max_episode_steps=None,
                )
            ids.append(env_id)
    return ids
