"""The embedded LIBERO-like suite as a natively batched TorchRL env, and its spec.

One :class:`LiberoLikeEnv` steps ``num_envs`` MuJoCo simulations in one process, so
TorchRL's per-step overhead (about 0.25 ms) is paid once per batch rather than once per
simulation. Wrap it in :class:`~torchrl.envs.ParallelEnv` to use more cores.
:func:`suite_env_spec` is the :class:`~..spec.GRPOEnvSpec` that builds it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import torch

from ...validation import check_one_of
from ..base import BatchedContractEnv
from ..spec import N_INIT_STATES, SPLITS, GRPOEnvSpec
from .layout import STATE_DIM
from .scene import SceneConfig
from .sim import BatchedSim
from .suites import get_suite, init_states

__all__ = ["LiberoLikeEnv", "suite_env_spec"]


class LiberoLikeEnv(BatchedContractEnv):
    """The embedded LIBERO-like suite as a batched TorchRL environment (``batch_size=[N]``).

    Observations follow TorchRL's VLA schema (``torchrl.data.vla``) and
    :class:`~torchrl.envs.LiberoEnv`: ``("observation", "state")`` (31 floats, see
    docs/CONTRACTS.md), optionally ``("observation", "image")`` (``uint8 [3, 64, 64]``),
    the ``"language_instruction"`` string, and ``"task_id"``, ``"init_id"``, ``"group_id"``,
    ``"success"`` and ``"diverged"`` entries of shape ``[N, 1]``.

    **Actions** are ``[N, 4]`` in ``[-1, 1]``: a fingertip displacement command (scaled
    by 5 cm) and a gripper command (``+1`` closes). Values outside the box are clipped;
    a wrong shape or a non-finite value raises.

    **Rewards and ends.** The reward is sparse and binary: 1 on the step the task's
    success predicate first holds, where the episode ``terminated``. ``truncated`` is set
    at the suite's ``max_steps``, and when a simulation diverges (then ``diverged`` is
    also set). The single success metric of the suite is therefore ``success`` on the
    final step, which equals success at any time.

    **Init states.** Each reset starts a sub-env from one (task, init-state id) of the
    chosen ``split``. ``"train"`` is the default; the ``"eval"`` states are disjoint and
    are only used when asked for. Ways to choose:

    * ``init_state_mode="random"`` (default): uniform over the tasks and their states;
    * ``init_state_mode="cycle"``: walk through every (task, state) pair in order, the
      fixed-trials evaluation protocol;
    * explicit: :meth:`set_reset_targets` before a reset (works through any
      ``TransformedEnv``), or ``"reset_task_id"`` / ``"reset_init_id"`` entries
      (``int64 [N, 1]``, ``-1`` for "choose as usual") in the tensordict passed to the
      bare env's :meth:`reset` (TorchRL's ``TransformedEnv`` drops such entries).

    **GRPO groups.** With ``group_repeats=G``, consecutive blocks of ``G`` sub-envs form
    groups: the ``k``-th episode of every member of a block starts from the same init
    state and carries the same ``group_id``, even when members finish at different
    times. Complete groups therefore come out of a standard TorchRL ``Collector`` and
    feed :class:`~torchrl.objectives.llm.MCAdvantage` (``prompt_key="group_id"``) with
    no extra glue. Without grouping every episode has its own ``group_id``.

    Args:
        suite: ``"spatial"``, ``"object"``, ``"goal"`` or ``"long"``.
        num_envs: N, simulations stepped together.

    Keyword Args:
        tasks: task ids or names to draw from (default: every task of the suite).
        split: ``"train"`` or ``"eval"``.
        init_state_mode: ``"random"`` or ``"cycle"``.
        n_init_states: init states per task in the split (at most 50... any n works,
            the first ``n`` of the fixed sequence are used).
        group_repeats: G, rollouts per GRPO group (must divide ``num_envs``).
        group_id_offset: added to every ``group_id`` (give each collecting worker a
            disjoint offset; seeding also separates workers).
        from_pixels: also render ``("observation", "image")``.
        instruction_key: where the instruction string goes; ``None`` leaves it out.
            The instruction is a function of ``task_id``, and string entries cost about
            as much as the physics in mixed-task batches, so pipelines that embed the
            task id (like the flagship example) can skip them.
        max_steps: override the suite's episode length.
        scene_config: physics settings.
        device: output device (simulation runs on CPU).

    Example:
        >>> env = LiberoLikeEnv("spatial", num_envs=4, group_repeats=2)
        >>> td = env.reset()
        >>> td["observation", "state"].shape, td["group_id"].squeeze(-1).tolist()[:2]
        (torch.Size([4, 31]), [0, 0])
        >>> td = env.rand_step(td)
        >>> td["next", "reward"].shape
        torch.Size([4, 1])
    """

    action_names = ("dx", "dy", "dz", "gripper")

    def __init__(
        self,
        suite: str = "spatial",
        num_envs: int = 1,
        *,
        split: str = "train",
        tasks: Sequence[int | str] | None = None,
        init_state_mode: str = "random",
        n_init_states: int = N_INIT_STATES,
        group_repeats: int | None = None,
        group_id_offset: int = 0,
        from_pixels: bool = False,
        instruction_key: str | None = "language_instruction",
        max_steps: int | None = None,
        scene_config: SceneConfig = SceneConfig(),
        device: torch.device | str | None = None,
    ):
        self.suite = get_suite(suite)  # raises on an unknown suite
        check_one_of("split", split, SPLITS)
        super().__init__(num_envs, init_state_mode=init_state_mode, group_repeats=group_repeats,
                         group_id_offset=group_id_offset, from_pixels=from_pixels,
                         instruction_key=instruction_key, device=device)
        n = self.num_envs
        self.split = split
        self.max_steps = int(max_steps) if max_steps is not None else self.suite.max_steps
        if tasks is None:
            tasks = range(len(self.suite.tasks))
        self.task_ids = np.array([self.suite.resolve_task(t) for t in tasks], dtype=np.int64)
        if len(self.task_ids) == 0:
            raise ValueError(
                f"tasks is empty: give at least one task id or name of suite "
                f"{self.suite.name!r} (or None for all {len(self.suite.tasks)} tasks)."
            )
        self.n_init_states = int(n_init_states)
        self._layouts = {
            int(t): init_states(suite, int(t), split, self.n_init_states)[0]
            for t in self.task_ids
        }
        self._init_starts(
            self.task_ids, self.n_init_states, self.suite.instructions,
            init_text=f"an init-state id in [0, {self.n_init_states}) ({split!r} split)")
        self.sim = BatchedSim(n, scene_config)
        self._states = np.zeros((n, STATE_DIM))
        self._set_specs(state_dim=STATE_DIM, num_tasks=len(self.suite.tasks),
                        num_init_states=self.n_init_states,
                        instruction_example=self.suite.instructions[0],
                        image_size=self.sim.config.image_size)

    # ------------------------------------------------------------------ simulation
    def _start_episodes(self, env_ids):
        starts = self._starts
        self.sim.reset(env_ids, [self._layouts[int(starts.task[i])][starts.init[i]]
                                 for i in env_ids])
        self._states = self.sim.states()
        false = np.zeros(self.num_envs, dtype=bool)
        return false, false

    def _advance(self, action, active):
        states, diverged = self.sim.step(action, active)
        self._states = states
        self._elapsed[active] += 1
        success = np.zeros(self.num_envs, dtype=bool)
        task = self._starts.task
        for t in np.unique(task):
            sel = task == t
            success[sel] = self.suite.tasks[t].success(states[sel])
        success &= ~diverged
        truncated = ((self._elapsed >= self.max_steps) | diverged) & ~success
        reward = success & active
        success = np.where(active, success, self._terminated)
        truncated = np.where(active, truncated, self._truncated)
        diverged = np.where(active, diverged, self._diverged)
        return reward, success, truncated, diverged

    def _images(self):
        return self.sim.render()

    def close(self, *, raise_if_closed: bool = True):
        self.sim.close()
        super().close(raise_if_closed=raise_if_closed)

    def _repr_fields(self) -> dict:
        return {"suite": self.suite.name, "num_envs": self.num_envs, "split": self.split,
                "group_repeats": self.group_repeats, "max_steps": self.max_steps}


@dataclasses.dataclass(frozen=True)
class _SuiteFactory:
    """Builds :class:`LiberoLikeEnv` of one embedded suite (picklable)."""

    suite: str

    def __call__(self, num_envs, *, tasks=None, split="train", n_init_states=None,
                 init_state_mode="random", group_repeats=None, group_id_offset=0,
                 instruction_key=None, max_steps=None):
        # only what the caller set: the env's own defaults stay the env's
        kwargs = {} if n_init_states is None else {"n_init_states": int(n_init_states)}
        return LiberoLikeEnv(self.suite, num_envs=num_envs, tasks=tasks, split=split,
                             init_state_mode=init_state_mode, group_repeats=group_repeats,
                             group_id_offset=group_id_offset, instruction_key=instruction_key,
                             max_steps=max_steps, **kwargs)


def suite_env_spec(suite: str) -> GRPOEnvSpec:
    """The spec of an embedded suite (``"spatial"``, ``"object"``, ``"goal"``, ``"long"``,
    ``"held_out"``).

    Args:
        suite (str): the suite's name.

    Example:
        >>> suite_env_spec("long").warmup_per_cluster
        6
    """
    s = get_suite(suite)  # raises on an unknown suite
    return GRPOEnvSpec(s.name, _SuiteFactory(s.name), tuple(s.task_names), s.max_steps,
                       n_init_states=N_INIT_STATES, instructions=tuple(s.instructions),
                       selects_tasks=True, warmup_per_cluster=s.warmup_per_cluster, suite=s)
