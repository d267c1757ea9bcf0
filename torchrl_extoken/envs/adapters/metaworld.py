"""Meta-World (v3) as a GRPO-contract env, and demos from its scripted expert policies.

Optional: needs the ``[metaworld]`` extra (``pip install -e ".[metaworld]"``, Meta-World
3.1.1, which pins the project's mujoco 3.3.0). Importing this module does not import
Meta-World; building an env or demos without it raises an ``ImportError`` naming the
extra.

* :func:`make_metaworld_env`: Meta-World tasks (default ``reach-v3``, ``push-v3``,
  ``pick-place-v3``; or ``"MT10"``) as a :class:`~.gym.GymGRPOEnv`, with seeded
  init states (below). ``check_grpo_env`` passes on it.
* :func:`metaworld_demos`: Meta-World's own scripted policies (``metaworld.policies``)
  run through that env, with Gaussian action noise, as a
  :class:`~..dataset.DemoDataset` in the project's demo layout.

**Init states.** Each task env is Meta-World's *goal-observable* variant (the MT
benchmarks' observation: the goal position is in ``obs[36:39]``, which the scripted
policies read), with the random reset vector (object and goal positions) drawn from the
env's seeded RNG at every reset. Init state ``k`` of the ``"train"`` split is the reset
seed ``TRAIN_SEED_OFFSET + k = k``; of the ``"eval"`` split, ``EVAL_SEED_OFFSET + k =
1_000_000 + k``. The ranges are disjoint for any ``n_init_states <= 1_000_000``, and the
same seed gives the same start on every machine and in every sub-env. (Meta-World's own
MT1 benchmark instead fixes 50 goals per task with one benchmark seed and has no
held-out goals; its ``SawyerXYZEnv.reset`` ignores gymnasium's ``seed=`` argument, which
:class:`SeededMetaWorldEnv` restores.)

**Observation** (39 floats, Meta-World's layout): ``[0:3]`` end-effector position,
``[3]`` gripper opening, ``[4:7]`` first object position, ``[7:11]`` its quaternion,
``[11:18]`` a second object (zeros when the task has one), ``[18:36]`` the previous
frame's ``[0:18]``, ``[36:39]`` goal position. Action: ``[-1, 1]^4`` (end-effector
displacement, gripper).
"""

from __future__ import annotations

import dataclasses
import functools
import os
import warnings
from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import torch

from ...validation import check_one_of
from ..dataset import DemoDataset
from ..user_demos import StateLayout, collect_demos
from .gym import GymGRPOEnv

__all__ = [
    "make_metaworld_env",
    "metaworld_env_spec",
    "MetaWorldExperts",
    "METAWORLD_LAYOUT",
    "metaworld_demos",
    "metaworld_task_env",
    "SeededMetaWorldEnv",
    "resolve_metaworld_tasks",
    "DEFAULT_TASKS",
    "MT10_TASKS",
    "TRAIN_SEED_OFFSET",
    "EVAL_SEED_OFFSET",
    "MAX_PATH_LENGTH",
    "STATE_DIM",
    "ACTION_DIM",
]

DEFAULT_TASKS = ("reach-v3", "push-v3", "pick-place-v3")
#: Meta-World's MT10 task list (``metaworld.env_dict.MT10_V3``)
MT10_TASKS = ("reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-open-v3",
              "drawer-close-v3", "button-press-topdown-v3", "peg-insert-side-v3",
              "window-open-v3", "window-close-v3")
#: seed of init state 0 per split: init ``k`` of split ``s`` resets with seed ``offset + k``
TRAIN_SEED_OFFSET = 0
EVAL_SEED_OFFSET = 1_000_000
SEED_OFFSETS = {"train": TRAIN_SEED_OFFSET, "eval": EVAL_SEED_OFFSET}
#: Meta-World's episode cap (``SawyerXYZEnv.max_path_length``): stepping past it raises
MAX_PATH_LENGTH = 500
STATE_DIM = 39
ACTION_DIM = 4
_EE, _GRIPPER, _OBJECT, _GOAL = slice(0, 3), slice(3, 4), slice(4, 7), slice(36, 39)

_INSTALL_HINT = 'pip install -e ".[metaworld]"'


def _require_metaworld():
    try:
        import metaworld  # noqa: F401
        import metaworld.policies  # noqa: F401
    except ImportError as err:
        raise ImportError(
            f"Meta-World is not installed; install the extra: {_INSTALL_HINT} "
            "(metaworld 3.1.1, which pins mujoco 3.3.0)."
        ) from err
    import metaworld.env_dict

    return metaworld


def resolve_metaworld_tasks(tasks: str | Sequence[str]) -> list[str]:
    """Meta-World task names, checked: ``"MT10"`` or a sequence of v3 names.

    Args:
        tasks: ``"MT10"``, one task name, or a sequence of names (e.g. ``"push-v3"``).

    Raises:
        ValueError: for an unknown or duplicated name, or no task.

    Example:
        >>> resolve_metaworld_tasks("MT10")[:2]  # doctest: +SKIP
        ['reach-v3', 'push-v3']
    """
    if isinstance(tasks, str):
        tasks = list(MT10_TASKS) if tasks == "MT10" else [tasks]
    tasks = list(tasks)
    if not tasks:
        raise ValueError("tasks is empty: give Meta-World task names (e.g. 'push-v3') or 'MT10'.")
    known = list(_require_metaworld().env_dict.ALL_V3_ENVIRONMENTS)
    bad = [t for t in tasks if t not in known]
    if bad:
        raise ValueError(f"Unknown Meta-World task(s) {bad}; expected v3 names such as "
                         f"{known[:4]}... ({len(known)} in all) or 'MT10'.")
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"tasks has duplicates: {tasks}.")
    return tasks


class SeededMetaWorldEnv(gym.Wrapper):
    """A goal-observable Meta-World env whose ``reset(seed=s)`` start is a function of ``s``.

    Meta-World's ``SawyerXYZEnv.reset`` ignores gymnasium's ``seed`` argument, and its
    goal-observable classes freeze the random reset vector after construction, so every
    reset would start from one state. This wrapper unfreezes the vector, draws it from
    the env's RNG (``seeded_rand_vec``) and seeds that RNG (``env.seed(s)``) on a seeded
    reset; an unseeded reset continues the RNG. It also exposes the env's actual
    observation bounds (the class's ``observation_space`` is stale).

    Args:
        env: a Meta-World ``SawyerXYZEnv`` (goal-observable variant).

    Example:
        >>> env = metaworld_task_env("push-v3")  # doctest: +SKIP
        >>> a, _ = env.reset(seed=3)  # doctest: +SKIP
        >>> b, _ = env.reset(seed=3)  # doctest: +SKIP
        >>> bool((a == b).all())  # doctest: +SKIP
        True
    """

    def __init__(self, env: gym.Env):
        super().__init__(env)
        base = env.unwrapped
        base._freeze_rand_vec = False
        base.seeded_rand_vec = True
        self.observation_space = base.sawyer_observation_space

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Resets the env; with ``seed``, from the start that seed selects."""
        if seed is not None:
            self.env.unwrapped.seed(int(seed))
        return self.env.reset()


def metaworld_task_env(task: str, *, render_mode: str | None = None) -> gym.Env:
    """One Meta-World task as a gymnasium env with seeded resets (:class:`SeededMetaWorldEnv`).

    Module-level (hence picklable through ``functools.partial``), so it serves as a
    :class:`~.gym.GymGRPOEnv` factory, also with ``parallel=True``.

    Args:
        task: a Meta-World v3 task name, e.g. ``"push-v3"``.
        render_mode: Meta-World's ``render_mode`` (``None``, ``"rgb_array"``, ...).

    Raises:
        ImportError: without Meta-World, naming the ``[metaworld]`` extra.
        ValueError: for an unknown task name.

    Example:
        >>> env = metaworld_task_env("reach-v3")  # doctest: +SKIP
        >>> env.reset(seed=0)[0].shape, env.action_space.shape  # doctest: +SKIP
        ((39,), (4,))
    """
    metaworld = _require_metaworld()
    (task,) = resolve_metaworld_tasks([task])
    cls = metaworld.env_dict.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{task}-goal-observable"]
    return SeededMetaWorldEnv(cls(render_mode=render_mode))


def make_metaworld_env(
    tasks: str | Sequence[str] = DEFAULT_TASKS,
    num_envs: int = 1,
    *,
    group_repeats: int | None = None,
    group_id_offset: int = 0,
    split: str = "train",
    n_init_states: int = 50,
    init_state_mode: str = "random",
    max_steps: int = MAX_PATH_LENGTH,
    reward: str = "success",
    parallel: bool = False,
    seed: int = 0,
    device: torch.device | str | None = None,
) -> GymGRPOEnv:
    """Meta-World tasks as a batched env that meets the GRPO env contract.

    Task id ``t`` is ``tasks[t]``; init state ``k`` of ``split`` is the reset seed
    ``SEED_OFFSETS[split] + k`` (train: ``k``, eval: ``1_000_000 + k``; see the module
    docstring). Success is Meta-World's ``info["success"]``; episodes terminate on it.

    Args:
        tasks: Meta-World v3 task names, or ``"MT10"``. Defaults to ``("reach-v3",
            "push-v3", "pick-place-v3")``.
        num_envs: N, sub-envs stepped together.

    Keyword Args:
        group_repeats: G, rollouts per GRPO group (must divide ``num_envs``).
        group_id_offset: added to every ``group_id``.
        split: ``"train"`` or ``"eval"`` (disjoint seed ranges).
        n_init_states: init states per task. Defaults to 50 (LIBERO's count).
        init_state_mode: ``"random"`` or ``"cycle"``.
        max_steps: episode length, at most Meta-World's 500. Defaults to 500.
        reward: ``"success"`` (sparse, default) or ``"env"`` (Meta-World's dense reward).
        parallel: one process per sub-env (``ParallelEnv``) instead of a ``SerialEnv``.
        seed: seeds the env's own (task, init) draws.
        device: output device.

    Raises:
        ImportError: without Meta-World, naming ``pip install -e ".[metaworld]"``.
        ValueError: for unknown tasks, a bad split, or ``max_steps`` above 500.

    Example:
        >>> from torchrl_extoken.envs import check_grpo_env  # doctest: +SKIP
        >>> env = make_metaworld_env(["reach-v3", "push-v3"], num_envs=4, group_repeats=2)  # doctest: +SKIP
        >>> check_grpo_env(env)  # doctest: +SKIP
        >>> env.observation_spec["observation", "state"].shape  # doctest: +SKIP
        torch.Size([4, 39])
    """
    _require_metaworld()
    names = resolve_metaworld_tasks(tasks)
    check_one_of("split", split, tuple(SEED_OFFSETS))
    if not 1 <= int(max_steps) <= MAX_PATH_LENGTH:
        raise ValueError(f"max_steps must be in [1, {MAX_PATH_LENGTH}] (Meta-World's "
                         f"max_path_length; stepping past it raises), got {max_steps}.")
    if not 1 <= int(n_init_states) <= EVAL_SEED_OFFSET - TRAIN_SEED_OFFSET:
        raise ValueError(f"n_init_states must be in [1, {EVAL_SEED_OFFSET}] (keeps the train "
                         f"and eval seed ranges disjoint), got {n_init_states}.")
    env = GymGRPOEnv(
        [functools.partial(metaworld_task_env, name) for name in names],
        num_envs,
        n_init_states=int(n_init_states),
        seed_offset=SEED_OFFSETS[split],
        group_repeats=group_repeats,
        group_id_offset=group_id_offset,
        init_state_mode=init_state_mode,
        success_key="success",
        max_steps=int(max_steps),
        reward=reward,
        task_names=names,
        parallel=parallel,
        seed=seed,
        device=device,
    )
    env.split = split
    env.suite = "metaworld"
    return env


@dataclasses.dataclass(frozen=True)
class _MetaWorldFactory:
    """The factory of :func:`metaworld_env_spec` (picklable: the workers rebuild envs)."""

    tasks: tuple[str, ...]
    max_steps: int
    reward: str = "success"

    def __call__(self, num_envs, *, tasks=None, split="train", n_init_states=None,
                 init_state_mode="random", group_repeats=None, group_id_offset=0,
                 instruction_key=None, max_steps=None):
        # every task of the spec, so that task ids stay the spec's: the trainer plans
        # the starts of a task subset itself (GRPOEnvSpec.selects_tasks=False)
        return make_metaworld_env(
            list(self.tasks), num_envs, group_repeats=group_repeats,
            group_id_offset=group_id_offset, split=split,
            n_init_states=50 if n_init_states is None else int(n_init_states),
            init_state_mode=init_state_mode,
            max_steps=self.max_steps if max_steps is None else int(max_steps),
            reward=self.reward)


def metaworld_env_spec(tasks: str | Sequence[str] = DEFAULT_TASKS, *,
                       max_steps: int = MAX_PATH_LENGTH, n_init_states: int = 50,
                       reward: str = "success"):
    """Meta-World as the pipeline's env: a :class:`~..spec.GRPOEnvSpec` of
    :func:`make_metaworld_env`.

    Pass it wherever the pipeline takes a suite name (``GRPOConfig(suite=spec)``,
    :func:`~torchrl_extoken.evaluation.evaluate`, ``prepare_rl``). Its envs write no
    language instruction: policies read the task id (``instruction="task_id"``).

    Args:
        tasks: Meta-World v3 task names, or ``"MT10"``. Defaults to :data:`DEFAULT_TASKS`.

    Keyword Args:
        max_steps (int): the episode length, at most 500. Defaults to 500.
        n_init_states (int): init states (reset seeds) per task and split. Defaults to 50.
        reward (str): ``"success"`` (sparse, what GRPO reads) or ``"env"``.

    Raises:
        ImportError: without Meta-World, naming the ``[metaworld]`` extra.

    Example:
        >>> spec = metaworld_env_spec(["push-v3"], max_steps=150)  # doctest: +SKIP
        >>> spec.make(2, group_repeats=2).batch_size  # doctest: +SKIP
        torch.Size([2])
    """
    from ..spec import GRPOEnvSpec

    names = resolve_metaworld_tasks(tasks)
    if not 1 <= int(max_steps) <= MAX_PATH_LENGTH:
        raise ValueError(f"max_steps must be in [1, {MAX_PATH_LENGTH}] (Meta-World's "
                         f"max_path_length), got {max_steps}.")
    check_one_of("reward", reward, ("success", "env"))
    return GRPOEnvSpec("metaworld", _MetaWorldFactory(tuple(names), int(max_steps), reward),
                       tuple(names), int(max_steps), n_init_states=int(n_init_states),
                       instructions=None, selects_tasks=False)


def _instruction(task: str) -> str:
    # Meta-World has no language instructions: a stand-in from the task name
    return task.rsplit("-v", 1)[0].replace("-", " ")


def metaworld_demos(
    tasks: str | Sequence[str] = DEFAULT_TASKS,
    demos_per_task: int = 50,
    *,
    action_noise: float = 0.1,
    seed: int = 0,
    split: str = "train",
    n_init_states: int = 50,
    max_steps: int = MAX_PATH_LENGTH,
    num_envs: int = 8,
    path: str | os.PathLike | None = None,
    progress: bool = False,
) -> DemoDataset:
    """Demos of Meta-World's scripted policies, run through :func:`make_metaworld_env`.

    Demo ``j`` of a task starts from init state ``j % n_init_states`` of ``split`` and
    runs ``metaworld.policies.ENV_POLICY_MAP[task]`` until success or ``max_steps``. The
    executed action is ``clip(a + e, -1, 1)``, ``a`` the policy's action and ``e ~
    N(0, action_noise^2 I_4)`` (the same std on the 3 displacement dims and the gripper),
    drawn from ``numpy.random.default_rng(seed)``; the recorded action is the executed one.

    The dataset follows the demo layout of docs/CONTRACTS.md ("Demo dataset"), with what
    Meta-World provides, and documented stand-ins for what it does not:

    * ``("steps", "observation", "state")`` ``[D, T, 39]`` (Meta-World's observation,
      ``T = max_steps + 1``; padded with the last observation after the end),
      ``("steps", "action")`` ``[D, T, 4]`` (zeros after the end), ``"mask"``;
    * ``"ee_pos"`` = ``obs[0:3]``, ``"gripper"`` = ``obs[3:4]``, ``"object_pos"`` =
      ``obs[4:7]`` as ``[D, T, 1, 3]`` (one object, not the embedded suite's four);
    * ``"frame_origin"``: the object's start ``obs[4:7]``; ``"frame_yaw"``: the heading
      from it to the goal ``obs[36:39]`` in the table plane (the embedded suite's task
      frame; reach-v3, which moves no object, uses the same definition);
    * ``"mode"`` = ``-1`` (unknown): the scripted policies have no modes, so
      ``meta["mode_names"]`` holds an empty list per task and ``meta["modes"]`` is
      ``"unknown"`` (token-quality scores against true modes do not apply);
    * ``meta["instructions"]``: the task name as words (``"pick place"``), since
      Meta-World has no language; ``meta["suite"]`` is ``"metaworld"``.

    Args:
        tasks: Meta-World v3 task names, or ``"MT10"``.
        demos_per_task: D per task.

    Keyword Args:
        action_noise: std of the Gaussian action noise (action units; the box is [-1, 1]).
        seed: seeds the noise.
        split: init states from ``"train"`` (default) or ``"eval"``.
        n_init_states: init states per task the demos cycle through.
        max_steps: episode cap (at most 500).
        num_envs: sub-envs run together.
        path: if given, the dataset is written there atomically and returned memory-mapped.
        progress: a progress bar over the tasks.

    Raises:
        ImportError: without Meta-World, naming ``pip install -e ".[metaworld]"``.

    Example:
        >>> ds = metaworld_demos(["push-v3"], demos_per_task=2, action_noise=0.0)  # doctest: +SKIP
        >>> bool(ds.td["success"].all()), ds.td["steps", "object_pos"].shape[-2:]  # doctest: +SKIP
        (True, torch.Size([1, 3]))
    """
    metaworld = _require_metaworld()
    names = resolve_metaworld_tasks(tasks)
    spec = metaworld_env_spec(names, max_steps=max_steps, n_init_states=n_init_states)
    return collect_demos(
        spec, MetaWorldExperts(names, metaworld), METAWORLD_LAYOUT,
        demos_per_task=demos_per_task, action_noise=action_noise, seed=seed, split=split,
        n_init_states=n_init_states, num_envs=num_envs,
        instructions=[_instruction(t) for t in names],
        meta={"metaworld_version": _metaworld_version()}, path=path, progress=progress)


#: Meta-World's observation in the demo layout: end effector, gripper, the first object,
#: and the goal (the task frame points from the object's start to it)
METAWORLD_LAYOUT = StateLayout(ee=_EE, gripper=_GRIPPER, objects=(_OBJECT,), goal=_GOAL)


class MetaWorldExperts:
    """Meta-World's scripted policy of each task, as a :data:`~..user_demos.ScriptedPolicy`.

    Args:
        tasks (sequence of str): the task of each task id.

    Example:
        >>> experts = MetaWorldExperts(["push-v3"])  # doctest: +SKIP
        >>> experts(metaworld_task_env("push-v3").reset(seed=0)[0], 0).shape  # doctest: +SKIP
        (4,)
    """

    def __init__(self, tasks: Sequence[str], metaworld=None):
        metaworld = _require_metaworld() if metaworld is None else metaworld
        self.tasks = list(tasks)
        self.policies = [metaworld.policies.ENV_POLICY_MAP[name]() for name in self.tasks]

    def __call__(self, observation: np.ndarray, task_id: int) -> np.ndarray:
        with warnings.catch_warnings():
            # the policies warn when their gains exceed the action box; the caller clips
            warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high",
                                    category=UserWarning)
            return np.asarray(self.policies[int(task_id)].get_action(observation), np.float64)


def _metaworld_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("metaworld")
    except PackageNotFoundError:  # pragma: no cover - imported from a source tree
        return "unknown"
