"""A natively batched TorchRL environment over the embedded LIBERO-like suite.

One :class:`LiberoLikeEnv` steps ``num_envs`` MuJoCo simulations in one process, so
TorchRL's per-step overhead (about 0.25 ms) is paid once per batch rather than once per
simulation. Wrap it in :class:`~torchrl.envs.ParallelEnv` to use more cores.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from ..validation import check_one_of
from .layout import STATE_DIM
from .scene import SceneConfig
from .sim import ACTION_DIM, BatchedSim
from .starts import (
    INIT_STATE_MODES,
    InstructionCache,
    StartDrawer,
    check_grouping,
    done_spec,
    reset_env_ids,
    set_step_outcome,
    sim_observation,
)
from .suites import N_INIT_STATES, SPLITS, get_suite, init_states

__all__ = ["LiberoLikeEnv"]


class LiberoLikeEnv(EnvBase):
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

    batch_locked = True

    def __init__(
        self,
        suite: str = "spatial",
        num_envs: int = 1,
        *,
        tasks: Sequence[int | str] | None = None,
        split: str = "train",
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
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}.")
        check_one_of("split", split, SPLITS)
        check_one_of("init_state_mode", init_state_mode, INIT_STATE_MODES)
        n = int(num_envs)
        group_repeats = check_grouping(n, group_repeats)
        super().__init__(device=device, batch_size=torch.Size([n]))
        self.num_envs = n
        self.split = split
        self.init_state_mode = init_state_mode
        self.group_repeats = group_repeats
        self.group_id_offset = int(group_id_offset)
        self.from_pixels = bool(from_pixels)
        self.instruction_key = instruction_key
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
        # the start of every sub-env: (task, init state, group), its draws and its targets
        self._starts = StartDrawer(
            n, self.task_ids, self.n_init_states, init_state_mode=init_state_mode,
            group_repeats=group_repeats, group_id_offset=self.group_id_offset,
            init_text=f"an init-state id in [0, {self.n_init_states}) ({split!r} split)")
        self._instructions = InstructionCache(self.suite.instructions, n, self.device)
        self.sim = BatchedSim(n, scene_config)
        self._elapsed = np.zeros(n, dtype=np.int64)
        self._terminated = np.zeros(n, dtype=bool)
        self._truncated = np.zeros(n, dtype=bool)
        self._diverged = np.zeros(n, dtype=bool)
        self._states = np.zeros((n, STATE_DIM))
        self._make_specs()

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        n, dev = self.num_envs, self.device
        observation = Composite(
            state=Unbounded(shape=(n, STATE_DIM), dtype=torch.float32, device=dev),
            shape=(n,),
        )
        if self.from_pixels:
            size = self.sim.config.image_size
            observation["image"] = Bounded(
                low=0, high=255, shape=(n, 3, size, size), dtype=torch.uint8, device=dev
            )
        self.observation_spec = Composite(
            observation=observation,
            task_id=Categorical(len(self.suite.tasks), shape=(n, 1), dtype=torch.int64, device=dev),
            init_id=Categorical(self.n_init_states, shape=(n, 1), dtype=torch.int64, device=dev),
            group_id=Unbounded(shape=(n, 1), dtype=torch.int64, device=dev),
            success=Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev),
            diverged=Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev),
            shape=(n,),
        )
        if self.instruction_key is not None:
            self.observation_spec[self.instruction_key] = NonTensor(
                shape=(n,), example_data=self.suite.instructions[0], device=dev
            )
        self.action_spec = Bounded(
            low=-1.0, high=1.0, shape=(n, ACTION_DIM), dtype=torch.float32, device=dev
        )
        self.reward_spec = Bounded(low=0.0, high=1.0, shape=(n, 1), dtype=torch.float32, device=dev)
        self.done_spec = done_spec(n, dev)

    # ------------------------------------------------------------------ seeding
    def _set_seed(self, seed: int | None) -> None:
        self._starts.set_seed(0 if seed is None else int(seed))

    # ------------------------------------------------------------------ reset / step
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        env_ids = reset_env_ids(tensordict, self.num_envs)
        starts = self._starts
        starts.draw(env_ids, tensordict)  # targets and reset entries, groups, draws
        self.sim.reset(env_ids, [self._layouts[int(starts.task[i])][starts.init[i]]
                                 for i in env_ids])
        self._elapsed[env_ids] = 0
        self._terminated[env_ids] = False
        self._truncated[env_ids] = False
        self._diverged[env_ids] = False
        self._states = self.sim.states()
        false = np.zeros(self.num_envs, dtype=bool)
        out = self._observation(false, false)
        out.update(self.full_done_spec.zero())
        return out

    def set_reset_targets(self, task_ids=None, init_ids=None) -> None:
        """Forces the (task, init state) of every sub-env at the next reset only.

        The same as passing ``reset_task_id`` / ``reset_init_id`` to :meth:`reset`, but it
        also works through wrappers: TorchRL's ``TransformedEnv`` forwards only reset and
        state keys to the base env's reset and would drop those entries, while it
        forwards unknown attributes, so ``transformed_env.set_reset_targets(...)`` reaches
        this env.

        Args:
            task_ids: ``[N]`` task ids of this env (``-1``: choose as usual), or ``None``.
            init_ids: ``[N]`` init-state ids in ``[0, n_init_states)`` (``-1``: choose as
                usual), or ``None``.

        Raises:
            ValueError: for a wrong shape, a task id that is not one of this env's tasks, an
                init-state id out of range, or a negative id other than ``-1``.

        Example:
            >>> env = LiberoLikeEnv("spatial", num_envs=2)
            >>> env.set_reset_targets([3, 3], [7, 8])
            >>> env.reset()["init_id"].squeeze(-1).tolist()
            [7, 8]
        """
        self._starts.set_targets(task_ids, init_ids)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        if action.shape != (self.num_envs, ACTION_DIM):
            raise ValueError(
                f"Expected an action of shape {(self.num_envs, ACTION_DIM)} "
                f"([num_envs, 4]: dx, dy, dz, gripper), got {tuple(action.shape)}."
            )
        action = action.detach().to("cpu", torch.float64).numpy()
        if not np.isfinite(action).all():
            bad = np.argwhere(~np.isfinite(action))[0]
            raise ValueError(
                f"Non-finite action {action[tuple(bad)]} at sub-env {bad[0]}, dim {bad[1]}; "
                "actions must be finite values in [-1, 1]."
            )
        # TorchRL's partial-step mask (e.g. MultiAction after a done inside a chunk):
        # batch-locked envs must honour it themselves. Masked sub-envs are frozen: not
        # simulated, no reward, and they keep reporting the end they reached.
        active = tensordict.get("_step", None)
        if active is not None:
            active = active.reshape(self.num_envs, -1).any(-1).cpu().numpy()
        else:
            active = np.ones(self.num_envs, dtype=bool)
        states, diverged = self.sim.step(np.clip(action, -1.0, 1.0), active)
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
        self._terminated, self._truncated, self._diverged = success, truncated, diverged
        return set_step_outcome(self._observation(success, diverged), reward, success,
                                truncated)

    def _observation(self, success: np.ndarray, diverged: np.ndarray) -> TensorDict:
        return sim_observation(self._starts, self._states, success, diverged,
                               image=self.sim.render() if self.from_pixels else None,
                               device=self.device, instruction_key=self.instruction_key,
                               instructions=self._instructions)

    def close(self, *, raise_if_closed: bool = True):
        self.sim.close()
        super().close(raise_if_closed=raise_if_closed)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(suite={self.suite.name!r}, num_envs={self.num_envs}, "
            f"split={self.split!r}, group_repeats={self.group_repeats}, "
            f"max_steps={self.max_steps})"
        )
