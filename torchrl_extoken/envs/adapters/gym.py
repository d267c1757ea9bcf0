"""Any gymnasium env with seeded resets, as a batched env that meets the GRPO env contract.

:class:`GymGRPOEnv` turns a list of gymnasium env factories (one per task, task id =
index) into a batched TorchRL env that :func:`~torchrl_extoken.envs.check_grpo_env`
accepts (docs/CONTRACTS.md, "The GRPO env contract"). The **init state** ``k`` of a task
is the gymnasium reset seed ``seeds[k]`` (by default ``seed_offset + k``), so a train and
an eval split are two disjoint seed ranges, and the ``G`` members of a GRPO group start
from the same state because they reset onto the same (task, seed).

How it is built, from the bottom up:

1. **per sub-env, a gymnasium env** (:class:`TaskSwitchingGymEnv`) holding one env per
   task (made lazily, on the first reset onto that task), switched at
   ``reset(seed=s, options={"task_id": t})``. It reports ``info["success"]`` (read from
   the task env's ``info`` by ``success_key``, or computed by ``success_fn``),
   terminates on success, truncates at ``max_steps`` and casts observations to float32;
2. **TorchRL's** :class:`~torchrl.envs.GymWrapper` around it (Box to ``Bounded`` action
   spec, gymnasium's 5-tuple to ``terminated`` / ``truncated`` / ``done``, and the
   ``"success"`` info entry through :class:`~torchrl.envs.default_info_dict_reader`);
3. **TorchRL's** :class:`~torchrl.envs.SerialEnv` (or :class:`~torchrl.envs.ParallelEnv`,
   ``parallel=True``) batching ``N`` of those;
4. :class:`GymGRPOEnv` on top, an :class:`~torchrl.envs.EnvBase` whose ``_reset`` plans
   every reset (targets from :meth:`GymGRPOEnv.set_reset_targets`, GRPO groups, the
   env's own draws) and hands each sub-env its seed and task through the batched env's
   ``list_of_kwargs`` reset argument. It reports the contract's entries:
   ``("observation", "state")`` float32, ``"task_id"``, ``"init_id"``, ``"group_id"``
   (int64 ``[N, 1]``) and ``"success"`` (bool ``[N, 1]``).

Why the TorchRL pieces that look closer to the job are not used:

* ``GymEnv(env_name, num_envs=N)`` (a gymnasium ``VectorEnv``) auto-resets sub-envs
  itself, without a seed or a task choice, and holds one task;
* ``env.set_seed(s)`` seeds a *stream*: ``SerialEnv`` / ``ParallelEnv`` give sub-env
  ``i`` the seed ``s + i`` once, and later resets continue each sub-env's own RNG, so
  neither a reset onto a chosen init state nor identical starts within a group follow;
* a ``Transform`` on a ``TransformedEnv`` can rewrite the reset tensordict but not add
  per-sub-env keyword arguments to the base env's reset, and ``GymWrapper`` passes a
  seed to gymnasium only as a keyword (``reset(seed=...)``), never from a tensordict
  entry. Hence the small ``_reset`` of :class:`GymGRPOEnv`, the one custom piece.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, GymWrapper, ParallelEnv, SerialEnv
from torchrl.envs.gym_like import default_info_dict_reader

from ...validation import check_integer, check_one_of
from ..base import done_spec
from ..starts import INIT_STATE_MODES, StartDrawer, check_grouping

__all__ = ["GymGRPOEnv", "TaskSwitchingGymEnv", "SuccessFn"]

#: ``success_fn(obs, reward, terminated, truncated, info) -> bool``, called after every step
SuccessFn = Callable[[np.ndarray, float, bool, bool, dict], bool]

_REWARDS = ("success", "env")


# --------------------------------------------------------------------------- spaces
def _task_label(task_id: int, task_names: Sequence[str] | None) -> str:
    if task_names is not None:
        return f"task {task_id} ({task_names[task_id]!r})"
    return f"task {task_id}"


def _check_spaces(env, task_id: int, task_names=None, expected=None) -> dict:
    """The spaces of one task env, checked: 1-D Box observation and bounded 1-D Box action.

    Returns ``{"obs_shape", "low", "high", "max_episode_steps"}``; with ``expected`` (task
    0's), also checks that they agree with it.
    """
    label = _task_label(task_id, task_names)
    for attr in ("reset", "step", "action_space", "observation_space"):
        if not hasattr(env, attr):
            raise TypeError(f"The factory of {label} returned a {type(env).__name__}, not a "
                            f"gymnasium env (it has no {attr!r}).")
    act, obs = env.action_space, env.observation_space
    if not isinstance(act, gym.spaces.Box):
        raise TypeError(
            f"{label} has a {type(act).__name__} action space ({act}); the GRPO env "
            "contract needs a continuous gymnasium Box (the policy's bins span its bounds)."
        )
    if len(act.shape) != 1:
        raise ValueError(f"{label}'s action space must be 1-D, got shape {act.shape}.")
    low, high = np.asarray(act.low, np.float64), np.asarray(act.high, np.float64)
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        raise ValueError(
            f"{label}'s action space {act} is unbounded; the contract needs finite bounds "
            "(the policy's bins span them)."
        )
    if not isinstance(obs, gym.spaces.Box) or len(obs.shape) != 1:
        raise TypeError(
            f"{label} must observe a 1-D gymnasium Box, got {obs}; flatten it first (e.g. "
            "gymnasium.wrappers.FlattenObservation)."
        )
    spec = getattr(env, "spec", None)
    info = {"obs_shape": tuple(obs.shape), "low": low, "high": high,
            "max_episode_steps": getattr(spec, "max_episode_steps", None)}
    if expected is not None:
        if info["obs_shape"] != expected["obs_shape"]:
            raise ValueError(f"{label} observes shape {info['obs_shape']}, task 0 "
                             f"{expected['obs_shape']}: all tasks must share their spaces.")
        if low.shape != expected["low"].shape or not (
                np.array_equal(low, expected["low"]) and np.array_equal(high, expected["high"])):
            raise ValueError(f"{label}'s action space {act} differs from task 0's "
                             f"(low {expected['low'].tolist()}, high {expected['high'].tolist()}): "
                             "all tasks must share their spaces.")
    return info


# --------------------------------------------------------------------------- sub-env
class TaskSwitchingGymEnv(gym.Env):
    """One sub-env of :class:`GymGRPOEnv`: a gymnasium env over several task envs.

    ``reset(seed=s, options={"task_id": t})`` resets task ``t``'s env with seed ``s`` (its
    env is made on the first reset onto ``t``); steps go to the current task's env. Every
    step reports ``info["success"]`` (a bool array of shape ``(1,)``), terminates on
    success and truncates after ``max_steps`` steps. Observations are cast to float32.

    Args:
        env_fns: one gymnasium env factory per task.
        obs_shape: the (common) observation shape.
        action_low, action_high: the (common) action bounds.

    Keyword Args:
        success_key: the task envs' ``info`` key holding success (e.g. Meta-World's
            ``"success"``); read as ``bool(info[success_key])``.
        success_fn: instead of ``success_key``, ``success_fn(obs, reward, terminated,
            truncated, info) -> bool`` after every step.
        max_steps: steps per episode before truncation.
        reward: ``"success"`` (1 on the success step, else 0) or ``"env"`` (the task env's).
        task_names: names for error messages.

    Example:
        >>> import functools, gymnasium as gym, numpy as np
        >>> env = TaskSwitchingGymEnv(
        ...     [functools.partial(gym.make, "MountainCarContinuous-v0")], (2,),
        ...     np.array([-1.0]), np.array([1.0]), success_fn=lambda o, r, te, tr, i: te,
        ...     max_steps=10)
        >>> obs, info = env.reset(seed=3, options={"task_id": 0})
        >>> obs.dtype, info["success"]
        (dtype('float32'), array([False]))
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        env_fns: Sequence[Callable[[], gym.Env]],
        obs_shape: tuple[int, ...],
        action_low: np.ndarray,
        action_high: np.ndarray,
        *,
        success_key: str | None = "success",
        success_fn: SuccessFn | None = None,
        max_steps: int,
        reward: str = "success",
        task_names: Sequence[str] | None = None,
    ):
        check_one_of("reward", reward, _REWARDS)
        if success_fn is None and success_key is None:
            raise ValueError("Give success_key (an info key) or success_fn (a predicate).")
        self.env_fns = list(env_fns)
        self.task_names = None if task_names is None else list(task_names)
        self.success_key, self.success_fn = success_key, success_fn
        self.max_steps = int(max_steps)
        self.reward_mode = reward
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, tuple(obs_shape), np.float32)
        self.action_space = gym.spaces.Box(np.asarray(action_low, np.float32),
                                           np.asarray(action_high, np.float32),
                                           dtype=np.float32)
        self._expected = {"obs_shape": tuple(obs_shape), "low": np.asarray(action_low, np.float64),
                          "high": np.asarray(action_high, np.float64)}
        self._envs: list[gym.Env | None] = [None] * len(self.env_fns)
        self._task = 0
        self._elapsed = 0

    def _env(self, task: int) -> gym.Env:
        if self._envs[task] is None:
            env = self.env_fns[task]()
            _check_spaces(env, task, self.task_names, self._expected)
            self._envs[task] = env
        return self._envs[task]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Resets task ``options["task_id"]`` (default: the current task) with ``seed``."""
        task = self._task if not options or "task_id" not in options else int(options["task_id"])
        if not 0 <= task < len(self.env_fns):
            raise ValueError(f"task_id {task} out of range: this env has {len(self.env_fns)} "
                             "tasks.")
        self._task, self._elapsed = task, 0
        obs, _ = self._env(task).reset(seed=seed)
        return np.asarray(obs, np.float32), {"success": np.zeros(1, dtype=bool)}

    def step(self, action):
        """Steps the current task's env; reports success, terminates on it, truncates."""
        env = self._envs[self._task]
        if env is None:
            raise RuntimeError("Call reset() before step().")
        obs, reward, terminated, truncated, info = env.step(action)
        self._elapsed += 1
        if self.success_fn is not None:
            success = bool(self.success_fn(obs, reward, terminated, truncated, info))
        else:
            if self.success_key not in info:
                raise ValueError(
                    f"{_task_label(self._task, self.task_names)}'s step info has no "
                    f"{self.success_key!r} key (success_key={self.success_key!r}; its keys: "
                    f"{sorted(info)}): pass the key that holds success, or success_fn=."
                )
            success = bool(info[self.success_key])
        terminated = bool(terminated) or success
        truncated = (bool(truncated) or self._elapsed >= self.max_steps) and not terminated
        reward = float(success) if self.reward_mode == "success" else float(reward)
        info = {"success": np.array([success])}
        return np.asarray(obs, np.float32), reward, terminated, truncated, info

    def close(self):
        for env in self._envs:
            if env is not None:
                env.close()
        self._envs = [None] * len(self.env_fns)


def _make_sub_env(env_fns, obs_shape, low, high, success_key, success_fn, max_steps, reward,
                  task_names) -> GymWrapper:
    """One batched sub-env: TorchRL's GymWrapper around a :class:`TaskSwitchingGymEnv`.

    Device-less (``device=None``): its outputs are CPU tensors either way, and
    ``SerialEnv(use_buffers=False)`` needs it for partial resets (see ``GymGRPOEnv``).
    """
    env = GymWrapper(TaskSwitchingGymEnv(
        env_fns, obs_shape, low, high, success_key=success_key, success_fn=success_fn,
        max_steps=max_steps, reward=reward, task_names=task_names))
    env.set_info_dict_reader(default_info_dict_reader(
        ["success"], spec=[Categorical(2, shape=(1,), dtype=torch.bool)]))
    return env


# --------------------------------------------------------------------------- batched env
class GymGRPOEnv(EnvBase):
    """Gymnasium envs with seeded resets as a batched env that meets the GRPO env contract.

    ``N`` sub-envs (a TorchRL :class:`~torchrl.envs.SerialEnv` or
    :class:`~torchrl.envs.ParallelEnv` of :class:`~torchrl.envs.GymWrapper` envs, see the
    module docstring) each run one of the tasks; task id ``t`` is ``env_fns[t]``. The
    init state ``k`` of every task is the reset seed ``seeds[k]``: a reset onto
    (task ``t``, init ``k``) calls ``env_fns[t]``'s env's ``reset(seed=seeds[k])``, so the
    gym env must make its start a function of the seed (gymnasium's reset contract;
    Meta-World, for one, ignores it: :mod:`.metaworld` fixes that).

    Entries: ``("observation", "state")`` (float32 ``[N, D]``), ``"task_id"``,
    ``"init_id"``, ``"group_id"`` (int64 ``[N, 1]``) and ``"success"`` (bool ``[N, 1]``);
    the action spec is the (common) Box of the tasks as a ``Bounded`` spec. Episodes
    terminate on success (so success at the end equals success at any time), or when the
    task env terminates, and are truncated after ``max_steps`` steps.

    Choosing init states, as in :class:`~torchrl_extoken.envs.LiberoLikeEnv`:
    ``init_state_mode="random"`` (uniform over tasks and init states, from the env's own
    seeded RNG) or ``"cycle"`` (every (task, init) pair in order), unless
    :meth:`set_reset_targets` forces them for the next reset (``-1``: choose as usual), or
    ``"reset_task_id"`` / ``"reset_init_id"`` entries (int64 ``[N, 1]``) of the tensordict
    given to the bare env's :meth:`reset` do (the shared :class:`~..starts.StartDrawer`).
    With ``group_repeats=G``, consecutive blocks of ``G`` sub-envs are GRPO groups: the
    ``k``-th episode of every member of a block starts from the same (task, init state),
    hence the same seed, and carries the same ``group_id``.

    Args:
        env_fns: a gymnasium env factory, or a sequence of them, one per task (task id =
            index). Factories must be picklable with ``parallel=True`` (a
            ``functools.partial`` of a module-level function is).
        num_envs: N, sub-envs stepped together.

    Keyword Args:
        n_init_states: init states per task (seeds ``seed_offset .. seed_offset + n - 1``).
            Defaults to 50.
        seed_offset: the seed of init state 0 (a split's start; use disjoint ranges for
            train and eval).
        seeds: instead of ``n_init_states`` / ``seed_offset``, the seed of every init
            state (``seeds[k]`` for init ``k``): distinct ints ``>= 0``.
        group_repeats: G, rollouts per GRPO group (must divide ``num_envs``).
        group_id_offset: added to every ``group_id`` (disjoint offsets per worker).
        init_state_mode: ``"random"`` or ``"cycle"``.
        success_key: the ``info`` key holding success (e.g. Meta-World's ``"success"``).
        success_fn: instead of ``success_key``, a predicate ``success_fn(obs, reward,
            terminated, truncated, info) -> bool`` (for envs without a success entry).
        max_steps: episode length before truncation (default: the task envs'
            ``spec.max_episode_steps``, which must then be set).
        reward: ``"success"`` (sparse: 1 on the success step; default) or ``"env"``.
        task_names: names of the tasks, for messages and :attr:`task_names`.
        parallel: a ``ParallelEnv`` (one process per sub-env) instead of a ``SerialEnv``.
        seed: seeds the env's own draws (``set_seed`` also does).
        device: output device (the gym envs run on CPU).

    Raises:
        TypeError / ValueError: naming the task and the value, for a non-Box or unbounded
            action space, a non-1-D observation, tasks whose spaces differ, or bad
            arguments.

    Example:
        >>> import functools, gymnasium as gym
        >>> def reached(obs, reward, terminated, truncated, info):
        ...     return terminated  # MountainCar terminates exactly at the goal
        >>> env = GymGRPOEnv(functools.partial(gym.make, "MountainCarContinuous-v0"), 4,
        ...                  group_repeats=2, success_fn=reached, max_steps=200)
        >>> env.set_reset_targets([0, 0, 0, 0], [7, 7, 3, 3])
        >>> td = env.reset()
        >>> td["init_id"].squeeze(-1).tolist(), td["observation", "state"].dtype
        ([7, 7, 3, 3], torch.float32)
        >>> bool((td["observation", "state"][0] == td["observation", "state"][1]).all())
        True
    """

    batch_locked = True

    def __init__(
        self,
        env_fns: Callable[[], gym.Env] | Sequence[Callable[[], gym.Env]],
        num_envs: int = 1,
        *,
        n_init_states: int | None = None,
        seed_offset: int = 0,
        seeds: Sequence[int] | None = None,
        group_repeats: int | None = None,
        group_id_offset: int = 0,
        init_state_mode: str = "random",
        success_key: str | None = "success",
        success_fn: SuccessFn | None = None,
        max_steps: int | None = None,
        reward: str = "success",
        task_names: Sequence[str] | None = None,
        parallel: bool = False,
        seed: int = 0,
        device: torch.device | str | None = None,
    ):
        env_fns = [env_fns] if callable(env_fns) else list(env_fns)
        if not env_fns or not all(callable(f) for f in env_fns):
            raise TypeError("env_fns must be a gymnasium env factory or a non-empty sequence "
                            f"of them (one per task), got {env_fns!r}.")
        if task_names is not None and len(task_names) != len(env_fns):
            raise ValueError(f"task_names has {len(task_names)} names for {len(env_fns)} tasks.")
        n = int(num_envs)
        if n < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}.")
        check_one_of("init_state_mode", init_state_mode, INIT_STATE_MODES)
        check_one_of("reward", reward, _REWARDS)
        if success_fn is None and success_key is None:
            raise ValueError("Give success_key (the info key holding success) or success_fn.")
        group_repeats = check_grouping(n, group_repeats)
        seed_table = self._seed_table(n_init_states, seed_offset, seeds)
        super().__init__(device=device, batch_size=torch.Size([n]))
        self.seeds = seed_table
        self.num_envs = n
        self.task_ids = np.arange(len(env_fns), dtype=np.int64)
        self.task_names = (list(task_names) if task_names is not None
                           else [f"task_{t}" for t in self.task_ids])
        self.n_init_states = len(self.seeds)
        self.group_repeats = group_repeats
        self.group_id_offset = int(group_id_offset)
        self.init_state_mode = init_state_mode
        self.reward_mode = reward
        # each task env once, to read and check its spaces (the sub-envs make theirs lazily)
        spaces = None
        steps = []
        for t, fn in enumerate(env_fns):
            env = fn()
            try:
                spaces = _check_spaces(env, t, task_names, spaces)
            finally:
                if callable(getattr(env, "close", None)):
                    env.close()
            steps.append(spaces["max_episode_steps"])
        if max_steps is None:
            if any(s is None for s in steps):
                raise ValueError("max_steps=None needs every task env to set "
                                 f"spec.max_episode_steps (got {steps}); pass max_steps=.")
            max_steps = min(steps)
        if int(max_steps) < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}.")
        self.max_steps = int(max_steps)
        self.obs_dim = spaces["obs_shape"][0]
        make = functools.partial(
            _make_sub_env, env_fns, spaces["obs_shape"], spaces["low"], spaces["high"],
            success_key, success_fn, self.max_steps, reward,
            None if task_names is None else list(task_names))
        self.parallel = bool(parallel)
        # SerialEnv without shared buffers steps about a third faster (0.31 vs 0.46 ms per
        # sub-env step on MountainCar), and one process needs no shared memory. (Its partial
        # resets need device-less sub-envs: in TorchRL 0.15 the placeholder of a sub-env
        # left alone has its device cleared, and stacking it with a "cpu" sub-env's reset
        # output raises "devices differ".) ParallelEnv keeps its buffers (its transport).
        self.envs = (ParallelEnv(n, make) if self.parallel
                     else SerialEnv(n, make, use_buffers=False))
        self._make_specs(spaces["low"], spaces["high"])
        # the start of every sub-env: (task, init state, group), its draws and its targets
        self._starts = StartDrawer(
            n, self.task_ids, self.n_init_states, init_state_mode=init_state_mode,
            group_repeats=group_repeats, group_id_offset=self.group_id_offset,
            task_text=f"a task id of this env in [0, {len(self.task_ids)})")
        self._obs = torch.zeros(n, self.obs_dim, dtype=torch.float32)
        self._flags = {k: torch.zeros(n, 1, dtype=torch.bool)
                       for k in ("success", "terminated", "truncated", "done")}
        self._set_seed(seed)

    # ------------------------------------------------------------------ set-up
    @staticmethod
    def _seed_table(n_init_states, seed_offset, seeds) -> np.ndarray:
        if seeds is not None:
            table = check_integer(seeds, what="seeds").reshape(-1).numpy()
            if n_init_states is not None and int(n_init_states) != len(table):
                raise ValueError(f"n_init_states={n_init_states} disagrees with the "
                                 f"{len(table)} seeds given; give one of the two.")
            if len(table) == 0:
                raise ValueError("seeds is empty: give at least one init-state seed.")
            if (table < 0).any():
                raise ValueError(f"seeds must be >= 0 (gymnasium seeds), got "
                                 f"{table[table < 0][:5].tolist()}.")
            if len(np.unique(table)) != len(table):
                raise ValueError("seeds must be distinct: two init ids with one seed are one "
                                 "init state.")
            return table.astype(np.int64)
        n_init = 50 if n_init_states is None else int(n_init_states)
        if n_init < 1:
            raise ValueError(f"n_init_states must be >= 1, got {n_init_states}.")
        if int(seed_offset) < 0:
            raise ValueError(f"seed_offset must be >= 0 (gymnasium seeds), got {seed_offset}.")
        return np.arange(int(seed_offset), int(seed_offset) + n_init, dtype=np.int64)

    def _make_specs(self, low, high) -> None:
        n, dev = self.num_envs, self.device
        self.observation_spec = Composite(
            observation=Composite(
                state=Unbounded(shape=(n, self.obs_dim), dtype=torch.float32, device=dev),
                shape=(n,)),
            task_id=Categorical(len(self.task_ids), shape=(n, 1), dtype=torch.int64, device=dev),
            init_id=Categorical(self.n_init_states, shape=(n, 1), dtype=torch.int64, device=dev),
            group_id=Unbounded(shape=(n, 1), dtype=torch.int64, device=dev),
            success=Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev),
            shape=(n,),
        )
        self.action_spec = Bounded(
            low=torch.as_tensor(low, dtype=torch.float32).expand(n, -1).clone(),
            high=torch.as_tensor(high, dtype=torch.float32).expand(n, -1).clone(),
            shape=(n, len(low)), dtype=torch.float32, device=dev)
        if self.reward_mode == "success":
            self.reward_spec = Bounded(low=0.0, high=1.0, shape=(n, 1), dtype=torch.float32,
                                       device=dev)
        else:
            self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32, device=dev)
        self.done_spec = done_spec(n, dev)

    def _set_seed(self, seed: int | None) -> None:
        # Seeds the env's own (task, init) draws only: the sub-envs need no seeding, every
        # reset hands them the seed of the init state it starts from.
        seed = 0 if seed is None else int(seed)
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}.")
        self._starts.set_seed(seed)

    # ------------------------------------------------------------------ init states
    def reset_seed(self, init_id: int) -> int:
        """The gymnasium reset seed of init state ``init_id`` (the same for every task).

        Example:
            >>> import functools, gymnasium as gym
            >>> env = GymGRPOEnv(functools.partial(gym.make, "MountainCarContinuous-v0"),
            ...                  seed_offset=1000, success_key="success")
            >>> env.reset_seed(3)
            1003
        """
        if not 0 <= int(init_id) < self.n_init_states:
            raise ValueError(f"init_id {init_id} out of range [0, {self.n_init_states}).")
        return int(self.seeds[int(init_id)])

    def set_reset_targets(self, task_ids=None, init_ids=None) -> None:
        """Forces the (task, init state) of every sub-env at the next reset only.

        Works through a ``TransformedEnv`` (which forwards unknown attributes).

        Args:
            task_ids: ``[N]`` task ids in ``[0, n_tasks)`` (``-1``: choose as usual), or
                ``None`` (all ``-1``).
            init_ids: ``[N]`` init-state ids in ``[0, n_init_states)`` (``-1``: choose as
                usual), or ``None``.

        Raises:
            ValueError: naming the values and sub-envs, for a wrong shape, an unknown task
                id, an init id out of range, or a negative id other than ``-1``.
            TypeError: for non-integer ids.

        Example:
            >>> import functools, gymnasium as gym
            >>> env = GymGRPOEnv(functools.partial(gym.make, "MountainCarContinuous-v0"), 2,
            ...                  success_key="success", max_steps=50)
            >>> env.set_reset_targets([0, 0], [5, -1])
            >>> env.reset()["init_id"][0].item()
            5
        """
        self._starts.set_targets(task_ids, init_ids)

    def _reset_kwargs(self, i: int) -> dict:
        """The reset keyword arguments of sub-env ``i``: its task and its init state's seed."""
        return {"seed": int(self.seeds[self._starts.init[i]]),
                "options": {"task_id": int(self._starts.task[i])}}

    # ------------------------------------------------------------------ reset / step
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        n = self.num_envs
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is not None:
            mask = mask.reshape(n, -1).any(-1).cpu()
        env_ids = np.arange(n) if mask is None else np.flatnonzero(mask.numpy())
        # targets and "reset_task_id" / "reset_init_id" entries, groups, the env's draws
        self._starts.draw(env_ids, tensordict)
        reset_ids = set(env_ids.tolist())
        per_env = [self._reset_kwargs(i) if i in reset_ids else {} for i in range(n)]
        sub_td = None
        if mask is not None:
            sub_td = TensorDict({"_reset": mask.reshape(n, 1)}, batch_size=[n])
        res = self.envs._reset(sub_td, list_of_kwargs=per_env)
        idx = torch.as_tensor(env_ids)
        self._obs[idx] = res.get("observation")[idx].to(torch.float32)
        for flags in self._flags.values():
            flags[idx] = False
        return self._output(reward=None)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = self.num_envs
        action = tensordict.get("action")
        if action.shape != self.action_spec.shape:
            raise ValueError(f"Expected an action of shape {tuple(self.action_spec.shape)} "
                             f"([num_envs, action_dim]), got {tuple(action.shape)}.")
        sub_td = TensorDict({"action": action.detach().to("cpu", torch.float32)},
                            batch_size=[n])
        # TorchRL's partial-step mask (e.g. after a done inside an action chunk): masked
        # sub-envs are not stepped, earn no reward, and keep reporting the end they reached
        active = tensordict.get("_step", None)
        if active is not None:
            active = active.reshape(n, -1).any(-1).cpu()
            sub_td.set("_step", active)
        res = self.envs._step(sub_td)
        act = torch.ones(n, dtype=torch.bool) if active is None else active
        self._obs[act] = res.get("observation")[act].to(torch.float32)
        for key, flags in self._flags.items():
            flags[act] = res.get(key)[act].reshape(-1, 1)
        reward = torch.zeros(n, 1, dtype=torch.float32)
        reward[act] = res.get("reward")[act].reshape(-1, 1).to(torch.float32)
        return self._output(reward=reward)

    def _output(self, reward) -> TensorDict:
        dev = self.device
        # clones / torch.tensor copies: the buffers are updated in place by later steps
        out = TensorDict(
            {
                "observation": {"state": self._obs.clone()},
                **self._starts.entries(),
                "success": self._flags["success"].clone(),
                "terminated": self._flags["terminated"].clone(),
                "truncated": self._flags["truncated"].clone(),
                "done": self._flags["done"].clone(),
            },
            batch_size=[self.num_envs],
        )
        if reward is not None:
            out.set("reward", reward)
        return out if dev is None else out.to(dev)

    def close(self, *, raise_if_closed: bool = True):
        if not self.envs.is_closed:
            self.envs.close()
        super().close(raise_if_closed=raise_if_closed)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(tasks={self.task_names}, num_envs={self.num_envs}, "
                f"n_init_states={self.n_init_states}, seeds={self.seeds[0]}.."
                f"{self.seeds[-1]}, group_repeats={self.group_repeats}, "
                f"max_steps={self.max_steps}, parallel={self.parallel})")
