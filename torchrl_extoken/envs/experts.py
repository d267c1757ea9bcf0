"""Scripted multimodal experts: one waypoint-following controller per (task, mode).

The expert turns its task's plan (a list of :class:`~.tasks.Segment`) into actions in
the suite's action space: a proportional controller on the fingertip position, plus a
gripper command, plus small Gaussian noise so demos of one mode are not identical.
"""

from __future__ import annotations

import numpy as np

from .layout import STATE_DIM
from .sim import ACTION_DIM, BatchedSim
from .suites import get_suite, init_states
from .tasks import Segment, TaskFamily

__all__ = ["ScriptedExpert", "rollout_experts"]

#: distance (m) at which the proportional controller saturates at full speed
_P_RANGE = 0.015


class ScriptedExpert:
    """Closed-loop scripted expert for one task, executing one mode.

    Args:
        task: the task.
        mode: one of ``task.modes``; the expert reports it as :attr:`mode`.
        layout: the init state the episode starts from (plans are laid out from it).
        noise: standard deviation of the Gaussian noise added to the xyz action.
        rng: random generator for the noise (seed it for reproducible demos).

    Example:
        >>> from torchrl_extoken.envs.suites import get_task
        >>> task = get_task("spatial", 0)
        >>> lay, var = task.sample_layout(np.random.default_rng(0))
        >>> mode = task.modes[int(np.flatnonzero(task.feasible_modes(lay, var))[0])]
        >>> expert = ScriptedExpert(task, mode, lay, rng=np.random.default_rng(0))
        >>> expert.act(np.zeros(31)).shape
        (4,)
    """

    def __init__(
        self,
        task: TaskFamily,
        mode: str,
        layout: np.ndarray,
        *,
        noise: float = 0.05,
        rng: np.random.Generator | None = None,
    ):
        self.task = task
        self.mode = mode
        self.mode_index = task.mode_index(mode)
        self.noise = float(noise)
        self.rng = rng if rng is not None else np.random.default_rng()
        self.segments: list[Segment] = task.plan(mode, layout)
        self._seg = 0
        self._steps_in_seg = 0
        self._holding = 0

    @property
    def finished(self) -> bool:
        """True once the last segment of the plan is done."""
        return self._seg >= len(self.segments)

    def act(self, state: np.ndarray) -> np.ndarray:
        """The action for the current state (a float64 ``[4]`` in ``[-1, 1]``)."""
        grip = self.segments[-1].grip if self.finished else self.segments[self._seg].grip
        while not self.finished:
            seg = self.segments[self._seg]
            grip = seg.grip
            target = seg.resolve(state)
            err = target - state[:3]
            reached = np.linalg.norm(err) < seg.tol
            if reached and self._holding >= seg.hold:
                self._advance()
                continue
            if reached:
                self._holding += 1
            self._steps_in_seg += 1
            if self._steps_in_seg > seg.max_steps:
                self._advance()
                continue
            xyz = np.clip(err / _P_RANGE, -1.0, 1.0) * seg.speed
            xyz = xyz + self.rng.normal(0.0, self.noise, 3)
            return np.concatenate([np.clip(xyz, -1.0, 1.0), [grip]])
        return np.array([0.0, 0.0, 0.0, grip])

    def _advance(self):
        self._seg += 1
        self._steps_in_seg = 0
        self._holding = 0


def rollout_experts(
    suite: str,
    task_id: int,
    init_ids,
    modes,
    *,
    split: str = "train",
    noise: float = 0.05,
    rng: np.random.Generator | None = None,
    render: bool = False,
    max_steps: int | None = None,
) -> dict:
    """Runs one expert episode per ``(init id, mode index)`` pair, all in one batched sim.

    Episodes end at success, at divergence or at the suite's ``max_steps``; later rows
    repeat the final observation.

    Args:
        suite: suite name.
        task_id: the task.
        init_ids: init-state ids (in ``split``), one per episode.
        modes: mode indices, one per episode.
        split: init-state split.
        noise: expert action noise.
        rng: random generator for the noise.
        render: also return ``[n, T + 1, 3, 64, 64]`` frames.
        max_steps: override the suite's episode length.

    Returns:
        A dict of numpy arrays: ``states [n, T + 1, 31]``, ``actions [n, T + 1, 4]``,
        ``images`` (or ``None``), ``length [n]`` and ``success [n]``.

    Example:
        >>> out = rollout_experts("spatial", 0, [0], [2], rng=np.random.default_rng(0))
        >>> out["states"].shape[-1], out["success"].shape
        (31, (1,))
    """
    s = get_suite(suite)
    task = s.tasks[task_id]
    layouts, _ = init_states(suite, task_id, split)
    rng = rng if rng is not None else np.random.default_rng(0)
    n, horizon = len(init_ids), int(max_steps or s.max_steps)
    sim = BatchedSim(n)
    sim.reset(range(n), [layouts[i] for i in init_ids])
    experts = [
        ScriptedExpert(task, task.modes[m], layouts[i], noise=noise, rng=rng)
        for i, m in zip(init_ids, modes)
    ]
    states = np.zeros((n, horizon + 1, STATE_DIM))
    actions = np.zeros((n, horizon + 1, ACTION_DIM))
    images = np.zeros((n, horizon + 1, 3, 64, 64), np.uint8) if render else None
    length = np.full(n, horizon)
    success = np.zeros(n, dtype=bool)
    alive = np.ones(n, dtype=bool)
    states[:, 0] = sim.states()
    if render:
        images[:, 0] = sim.render()
    for t in range(horizon):
        act = np.stack([e.act(x) for e, x in zip(experts, states[:, t])])
        act[~alive] = 0.0
        actions[:, t] = act
        nxt, diverged = sim.step(act)
        # finished episodes are frozen: their later rows repeat the final observation
        states[:, t + 1] = np.where(alive[:, None], nxt, states[:, t])
        if render:
            frames = sim.render()
            images[:, t + 1] = np.where(alive[:, None, None, None], frames, images[:, t])
        ok = task.success(nxt) & alive & ~diverged
        ended = alive & (ok | diverged)
        success |= ok
        length[ended] = t + 1
        alive &= ~ended
        if not alive.any():
            break
    sim.close()
    return {"states": states, "actions": actions, "images": images, "length": length,
            "success": success}
