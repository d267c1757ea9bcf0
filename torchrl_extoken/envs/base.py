"""The shared base of the batched envs that step their own simulations: :class:`BatchedContractEnv`.

:class:`~torchrl_extoken.envs.LiberoLikeEnv` (the embedded suite) and
:class:`~torchrl_extoken.envs.RealLiberoEnv` (real LIBERO scenes) step ``N`` simulations in
one process and meet the GRPO env contract (docs/CONTRACTS.md) the same way. This base
holds what they share: the specs, the reset (which start each sub-env takes, from
:class:`~.starts.StartDrawer`), the checks of an action, TorchRL's partial-step mask and
the outputs. A subclass starts its simulations (:meth:`BatchedContractEnv._start_episodes`)
and advances them (:meth:`BatchedContractEnv._advance`).

:func:`done_spec`, :func:`sim_observation` and :func:`set_step_outcome` are the pieces for
any contract env (:class:`~torchrl_extoken.envs.GymGRPOEnv` uses :func:`done_spec`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from ..validation import check_int, check_one_of
from .starts import INIT_STATE_MODES, InstructionCache, StartDrawer, check_grouping, reset_env_ids

__all__ = ["BatchedContractEnv", "done_spec", "sim_observation", "set_step_outcome"]


def done_spec(num_envs: int, device=None) -> Composite:
    """The contract envs' done spec: ``done``, ``terminated``, ``truncated``, bool ``[N, 1]``.

    Args:
        num_envs (int): N, the sub-envs.
        device: the spec's device.

    Example:
        >>> sorted(done_spec(2).keys())
        ['done', 'terminated', 'truncated']
    """
    n = int(num_envs)
    return Composite(
        done=Categorical(2, shape=(n, 1), dtype=torch.bool, device=device),
        terminated=Categorical(2, shape=(n, 1), dtype=torch.bool, device=device),
        truncated=Categorical(2, shape=(n, 1), dtype=torch.bool, device=device),
        shape=(n,),
    )


def sim_observation(starts: StartDrawer, states: np.ndarray, success: np.ndarray,
                    diverged: np.ndarray, *, image=None, device=None,
                    instruction_key=None, instructions=None) -> TensorDict:
    """The reset or step output of a simulator-backed contract env, before the step's reward.

    Every entry is a ``torch.tensor`` copy: the arrays are updated in place by the next step
    or reset, and outputs sharing their memory would rewrite already-collected steps.

    Args:
        starts (StartDrawer): the env's starts (their ``task_id`` / ``init_id`` /
            ``group_id`` entries).
        states (np.ndarray): ``[N, S]`` state vectors.
        success, diverged (np.ndarray): bool ``[N]`` flags.

    Keyword Args:
        image (array, optional): ``[N, 3, H, W]`` uint8 images.
        device: the output device.
        instruction_key (NestedKey, optional): where the instruction goes.
        instructions (callable, optional): ``instructions(task_ids) -> entry``.

    Example:
        >>> starts = StartDrawer(2, np.array([0]), 3)
        >>> _ = starts.draw(np.arange(2))
        >>> td = sim_observation(starts, np.zeros((2, 4)), np.zeros(2, bool), np.zeros(2, bool))
        >>> td["observation", "state"].shape, td["success"].shape
        (torch.Size([2, 4]), torch.Size([2, 1]))
    """
    obs = {"state": torch.tensor(states, dtype=torch.float32, device=device)}
    if image is not None:
        obs["image"] = torch.tensor(image, device=device)
    out = TensorDict(
        {
            "observation": obs,
            **starts.entries(device),
            "success": torch.tensor(success, device=device).unsqueeze(-1),
            "diverged": torch.tensor(diverged, device=device).unsqueeze(-1),
        },
        batch_size=[len(states)],
        device=device,
    )
    if instruction_key is not None:
        out.set(instruction_key, instructions(starts.task))
    return out


def set_step_outcome(out: TensorDict, reward: np.ndarray, success: np.ndarray,
                     truncated: np.ndarray) -> TensorDict:
    """Adds ``reward`` (float32) and ``terminated`` (= success), ``truncated``, ``done``
    (bool), each ``[N, 1]`` and a copy, to a step output; returns it.

    Args:
        out (TensorDict): the step output (:func:`sim_observation`).
        reward, success, truncated (np.ndarray): ``[N]`` flags.

    Example:
        >>> out = set_step_outcome(TensorDict({}, [2]), np.ones(2), np.array([True, False]),
        ...                        np.array([False, True]))
        >>> out["done"].flatten().tolist()
        [True, True]
    """
    dev = out.device
    out.set("reward", torch.tensor(reward, dtype=torch.float32, device=dev).unsqueeze(-1))
    out.set("terminated", torch.tensor(success, device=dev).unsqueeze(-1))
    out.set("truncated", torch.tensor(truncated, device=dev).unsqueeze(-1))
    out.set("done", torch.tensor(success | truncated, device=dev).unsqueeze(-1))
    return out


class BatchedContractEnv(EnvBase):
    """Base of a batched contract env that steps ``N`` simulations in this process.

    A subclass calls this ``__init__`` first, then :meth:`_init_starts` and, once it
    knows its state size, :meth:`_set_specs`; it sets :attr:`action_names` and implements
    :meth:`_start_episodes` (restore the drawn starts), :meth:`_advance` (one step of the
    active simulations) and :meth:`_images` (when ``from_pixels``). It keeps
    ``self._states`` (``[N, S]``) current. The base does the rest: drawing the starts at a
    reset, checking and clipping actions, honouring TorchRL's partial-step mask
    (``"_step"``: masked sub-envs are frozen, get no reward and keep reporting the end
    they reached) and writing the outputs.

    Args:
        num_envs (int): N, the simulations stepped together.

    Keyword Args:
        init_state_mode (str): ``"random"`` or ``"cycle"`` (see :class:`~.starts.StartDrawer`).
        group_repeats (int, optional): G, rollouts per GRPO group (must divide N).
        group_id_offset (int): added to every ``group_id``.
        from_pixels (bool): also render ``("observation", "image")``.
        instruction_key (NestedKey, optional): where the instruction goes; ``None``: none.
        device: the output device (the simulations run on the CPU).

    Example:
        >>> from torchrl_extoken.envs import LiberoLikeEnv
        >>> env = LiberoLikeEnv("spatial", num_envs=2)
        >>> isinstance(env, BatchedContractEnv), env.action_names[-1]
        (True, 'gripper')
    """

    batch_locked = True
    #: the name of each action dim, for the message of a wrongly shaped action
    action_names: tuple[str, ...] = ()

    def __init__(self, num_envs: int, *, init_state_mode: str, group_repeats: int | None,
                 group_id_offset: int, from_pixels: bool, instruction_key, device=None):
        n = check_int("num_envs", num_envs)
        check_one_of("init_state_mode", init_state_mode, INIT_STATE_MODES)
        group_repeats = check_grouping(n, group_repeats)
        super().__init__(device=device, batch_size=torch.Size([n]))
        self.num_envs = n
        self.init_state_mode = init_state_mode
        self.group_repeats = group_repeats
        self.group_id_offset = int(group_id_offset)
        self.from_pixels = bool(from_pixels)
        self.instruction_key = instruction_key

    # ------------------------------------------------------------------ construction
    def _init_starts(self, task_ids: Sequence[int], n_init_states: int | Mapping[int, int],
                     texts, *, init_text: str | None = None) -> None:
        """Builds the start drawer, the instruction cache and the per-sub-env flags."""
        n = self.num_envs
        # the start of every sub-env: (task, init state, group), its draws and its targets
        self._starts = StartDrawer(
            n, task_ids, n_init_states, init_state_mode=self.init_state_mode,
            group_repeats=self.group_repeats, group_id_offset=self.group_id_offset,
            init_text=init_text)
        self._instructions = InstructionCache(texts, n, self.device)
        self._elapsed = np.zeros(n, dtype=np.int64)
        self._terminated = np.zeros(n, dtype=bool)
        self._truncated = np.zeros(n, dtype=bool)
        self._diverged = np.zeros(n, dtype=bool)

    def _set_specs(self, *, state_dim: int, num_tasks: int, num_init_states: int,
                   instruction_example: str, image_size: int | None) -> None:
        """Sets the contract's observation, action, reward and done specs."""
        n, dev = self.num_envs, self.device
        observation = Composite(
            state=Unbounded(shape=(n, state_dim), dtype=torch.float32, device=dev),
            shape=(n,),
        )
        if self.from_pixels:
            observation["image"] = Bounded(
                low=0, high=255, shape=(n, 3, image_size, image_size), dtype=torch.uint8,
                device=dev)
        self.observation_spec = Composite(
            observation=observation,
            task_id=Categorical(num_tasks, shape=(n, 1), dtype=torch.int64, device=dev),
            init_id=Categorical(num_init_states, shape=(n, 1), dtype=torch.int64, device=dev),
            group_id=Unbounded(shape=(n, 1), dtype=torch.int64, device=dev),
            success=Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev),
            diverged=Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev),
            shape=(n,),
        )
        if self.instruction_key is not None:
            self.observation_spec[self.instruction_key] = NonTensor(
                shape=(n,), example_data=instruction_example, device=dev
            )
        self.action_spec = Bounded(low=-1.0, high=1.0, shape=(n, len(self.action_names)),
                                   dtype=torch.float32, device=dev)
        self.reward_spec = Bounded(low=0.0, high=1.0, shape=(n, 1), dtype=torch.float32,
                                   device=dev)
        self.done_spec = done_spec(n, dev)

    # ------------------------------------------------------------------ subclass hooks
    def _start_episodes(self, env_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Restores the drawn starts of sub-envs ``env_ids``; returns the reset output's
        ``(success, diverged)`` flags, bool ``[N]``."""
        raise NotImplementedError

    def _advance(self, action: np.ndarray, active: np.ndarray):
        """Steps the ``active`` simulations with the clipped float64 ``[N, A]`` ``action``.

        Returns:
            ``(reward, success, truncated, diverged)``, bool ``[N]``; inactive sub-envs
            keep their last ``success`` / ``truncated`` / ``diverged``.
        """
        raise NotImplementedError

    def _images(self) -> np.ndarray:
        """The ``[N, 3, H, W]`` uint8 images of the current states (``from_pixels`` only)."""
        raise NotImplementedError

    def _repr_fields(self) -> dict:
        """The ``name: value`` pairs :func:`repr` shows."""
        return {"num_envs": self.num_envs}

    def __repr__(self) -> str:
        fields = ", ".join(f"{k}={v!r}" for k, v in self._repr_fields().items())
        return f"{type(self).__name__}({fields})"

    # ------------------------------------------------------------------ seeding / targets
    def _set_seed(self, seed: int | None) -> None:
        self._starts.set_seed(0 if seed is None else int(seed))

    def set_reset_targets(self, task_ids=None, init_ids=None) -> None:
        """Forces the (task, init state) of every sub-env at the next reset only.

        The same as passing ``reset_task_id`` / ``reset_init_id`` to :meth:`reset`, but it
        also works through wrappers: TorchRL's ``TransformedEnv`` forwards only reset and
        state keys to the base env's reset and would drop those entries, while it
        forwards unknown attributes, so ``transformed_env.set_reset_targets(...)`` reaches
        this env.

        Args:
            task_ids: ``[N]`` task ids, each one of this env's tasks (``-1``: choose as
                usual), or ``None``.
            init_ids: ``[N]`` init-state ids, each in range for its task (``-1``: choose
                as usual), or ``None``.

        Raises:
            ValueError: for a wrong shape, a task id that is not one of this env's tasks, an
                init-state id out of range (for the forced task, or for every task when the
                task is not forced), or a negative id other than ``-1``.

        Example:
            >>> from torchrl_extoken.envs import LiberoLikeEnv
            >>> env = LiberoLikeEnv("spatial", num_envs=2)
            >>> env.set_reset_targets([3, 3], [7, 8])
            >>> env.reset()["init_id"].squeeze(-1).tolist()
            [7, 8]
        """
        self._starts.set_targets(task_ids, init_ids)

    # ------------------------------------------------------------------ reset / step
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        env_ids = reset_env_ids(tensordict, self.num_envs)
        self._starts.draw(env_ids, tensordict)  # targets and reset entries, groups, draws
        self._elapsed[env_ids] = 0
        self._terminated[env_ids] = False
        self._truncated[env_ids] = False
        self._diverged[env_ids] = False
        out = self._observation(*self._start_episodes(env_ids))
        out.update(self.full_done_spec.zero())
        return out

    def _checked_action(self, action: torch.Tensor) -> np.ndarray:
        """``action`` as a float64 ``[N, A]`` array, clipped to ``[-1, 1]``; raises on a
        wrong shape or a non-finite value."""
        shape = (self.num_envs, len(self.action_names))
        if action.shape != shape:
            raise ValueError(
                f"Expected an action of shape {shape} ([num_envs, {shape[1]}]: "
                f"{', '.join(self.action_names)}), got {tuple(action.shape)}."
            )
        action = action.detach().to("cpu", torch.float64).numpy()
        if not np.isfinite(action).all():
            bad = np.argwhere(~np.isfinite(action))[0]
            raise ValueError(
                f"Non-finite action {action[tuple(bad)]} at sub-env {bad[0]}, dim {bad[1]}; "
                "actions must be finite values in [-1, 1]."
            )
        return np.clip(action, -1.0, 1.0)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self._checked_action(tensordict.get("action"))
        # TorchRL's partial-step mask (e.g. MultiAction after a done inside a chunk):
        # batch-locked envs must honour it themselves
        active = tensordict.get("_step", None)
        if active is not None:
            active = active.reshape(self.num_envs, -1).any(-1).cpu().numpy()
        else:
            active = np.ones(self.num_envs, dtype=bool)
        reward, success, truncated, diverged = self._advance(action, active)
        self._terminated, self._truncated, self._diverged = success, truncated, diverged
        return set_step_outcome(self._observation(success, diverged), reward, success,
                                truncated)

    def _observation(self, success: np.ndarray, diverged: np.ndarray) -> TensorDict:
        return sim_observation(self._starts, self._states, success, diverged,
                               image=self._images() if self.from_pixels else None,
                               device=self.device, instruction_key=self.instruction_key,
                               instructions=self._instructions)
