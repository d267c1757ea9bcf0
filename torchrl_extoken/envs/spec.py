"""What the pipeline needs to build the envs of a benchmark: :class:`GRPOEnvSpec`.

The trainer, the evaluation, the step planner and the recipes never build an env class
themselves: they ask a spec for one, ``spec.make(num_envs, split=..., group_repeats=...)``.
A spec is a picklable env factory plus the few facts the pipeline reads without building
an env: the task names, the episode length, the init states per task and split.

* a registered name (:func:`register_env_names`; the embedded suites register theirs,
  ``"spatial"`` and the others, for :func:`~torchrl_extoken.envs.suite_env_spec`) stands
  for the spec its builder returns;
* :func:`~torchrl_extoken.envs.metaworld_env_spec` is Meta-World's;
* any other env that meets the GRPO env contract (docs/CONTRACTS.md) gets one from
  :class:`GRPOEnvSpec` and a factory of the keyword signature below.

The factory must be picklable (a module-level function, a class instance or a
``functools.partial`` of one): the multi-process collectors send it to their workers.
"""

from __future__ import annotations

import dataclasses
import numbers
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import torch
from torchrl.envs import EnvBase

from ..validation import check_bool, check_int, check_one_of
from .contract import require_reset_targets

__all__ = ["GRPOEnvSpec", "env_spec", "env_sizes", "register_env_names", "FACTORY_KEYWORDS",
           "N_INIT_STATES", "SPLITS"]

#: the splits of init states: ``"train"`` (the default) and the disjoint ``"eval"``
SPLITS = ("train", "eval")
#: init states per task and split, as LIBERO ships them
N_INIT_STATES = 50

#: the keywords a spec's factory is called with (``None``: the env's default)
FACTORY_KEYWORDS = ("tasks", "split", "n_init_states", "init_state_mode", "group_repeats",
                    "group_id_offset", "instruction_key", "max_steps")


@dataclasses.dataclass(frozen=True)
class GRPOEnvSpec:
    """A benchmark's env factory and the facts the pipeline reads without an env.

    Args:
        name (str): the benchmark's name (logs, result files, the config's record).
        factory (callable): ``factory(num_envs, *, tasks, split, n_init_states,
            init_state_mode, group_repeats, group_id_offset, instruction_key, max_steps)
            -> EnvBase``, an env that meets the GRPO env contract (``None`` values mean
            the env's default). Picklable.
        task_names (sequence of str): task ``t`` is ``task_names[t]``.
        max_steps (int): the episode length in env steps.

    Keyword Args:
        n_init_states (int): init states per task and split. Defaults to ``50``.
        instructions (sequence of str, optional): one language instruction per task,
            for policies that read one; ``None``: the env writes none (use
            ``instruction="task_id"``).
        selects_tasks (bool): the env draws its starts from ``tasks`` only. When ``False``
            (a :class:`~torchrl_extoken.envs.GymGRPOEnv` always holds every task), the trainer
            plans every start itself, in every mode. Defaults to ``False``.
        warmup_per_cluster (int): the warm-up's demos per token (the paper's 2).
        suite (Suite, optional): the embedded suite this spec builds
            (:class:`~torchrl_extoken.envs.Suite`; its state layout enables path recording
            and task frames at evaluation).

    Example:
        >>> spec = env_spec("spatial")
        >>> spec.name, spec.num_tasks, spec.max_steps, spec.n_init_states
        ('spatial', 10, 110, 50)
        >>> spec.make(4, tasks=[2], group_repeats=2).batch_size
        torch.Size([4])
    """

    name: str
    factory: Callable[..., EnvBase]
    task_names: tuple[str, ...]
    max_steps: int
    n_init_states: int = N_INIT_STATES
    instructions: tuple[str, ...] | None = None
    selects_tasks: bool = False
    warmup_per_cluster: int = 2
    suite: Any = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"GRPOEnvSpec name must be a non-empty string, got {self.name!r}.")
        check_bool(f"GRPOEnvSpec {self.name!r}: selects_tasks", self.selects_tasks)
        if not callable(self.factory):
            raise TypeError(f"GRPOEnvSpec {self.name!r}: factory must be callable, got "
                            f"{type(self.factory).__name__}.")
        object.__setattr__(self, "task_names", tuple(str(t) for t in self.task_names))
        if not self.task_names:
            raise ValueError(f"GRPOEnvSpec {self.name!r}: task_names is empty; give one name "
                             "per task id.")
        if self.instructions is not None:
            object.__setattr__(self, "instructions", tuple(self.instructions))
            if len(self.instructions) != len(self.task_names):
                raise ValueError(f"GRPOEnvSpec {self.name!r}: {len(self.instructions)} "
                                 f"instructions for {len(self.task_names)} tasks.")
        for field in ("max_steps", "n_init_states", "warmup_per_cluster"):
            check_int(f"GRPOEnvSpec {self.name!r}: {field}", getattr(self, field), strict=True)

    @property
    def label(self) -> str:
        """How messages name it: ``"suite 'spatial'"``, or the quoted name."""
        return f"suite {self.name!r}" if self.suite is not None else repr(self.name)

    @property
    def num_tasks(self) -> int:
        """The number of task ids, ``len(task_names)``."""
        return len(self.task_names)

    def resolve_task(self, task: int | str) -> int:
        """The task id of ``task``, given by id or by name, checked against this spec.

        Example:
            >>> env_spec("spatial").resolve_task("blue_cube_to_plate")
            1
        """
        if isinstance(task, str):
            if task not in self.task_names:
                raise ValueError(f"Unknown task {task!r} in {self.label}; expected one of "
                                 f"{list(self.task_names)}.")
            return self.task_names.index(task)
        if isinstance(task, torch.Tensor) and task.numel() == 1 and not task.is_floating_point():
            task = task.item()
        if isinstance(task, bool) or not isinstance(task, numbers.Integral):
            raise ValueError(f"Task id {task!r} of {self.label} must be an int in "
                             f"[0, {self.num_tasks}) or a task name, got {type(task).__name__}.")
        if not 0 <= int(task) < self.num_tasks:
            raise ValueError(f"Task id {task} out of range for {self.label}: expected "
                             f"0 <= id < {self.num_tasks}.")
        return int(task)

    def task_ids(self, tasks: Sequence[int | str] | None = None) -> list[int]:
        """The ids of ``tasks`` (ids or names), in order; every task for ``None``.

        Example:
            >>> env_spec("spatial").task_ids(["red_cube_to_plate", 3])
            [0, 3]
        """
        if tasks is None:
            return list(range(self.num_tasks))
        ids = [self.resolve_task(t) for t in tasks]
        if not ids:
            raise ValueError(f"tasks is empty: give task ids of {self.name!r} "
                             f"(0..{self.num_tasks - 1}) or None for all of them.")
        return ids

    def make(self, num_envs: int, *, tasks: Sequence[int | str] | None = None,
             split: str = "train", n_init_states: int | None = None,
             init_state_mode: str = "random", group_repeats: int | None = None,
             group_id_offset: int = 0, instruction_key=None,
             max_steps: int | None = None) -> EnvBase:
        """Builds ``num_envs`` sub-envs of the benchmark (see the class docstring).

        Args:
            num_envs (int): sub-envs stepped together.

        Keyword Args:
            tasks: the task ids the env starts from (an env with ``selects_tasks=False``
                holds all of them; the pipeline then forces its starts).
            split (str): ``"train"`` or ``"eval"``.
            n_init_states (int, optional): init states per task (default: the spec's; the
                factory always receives an int).
            init_state_mode (str): ``"random"`` or ``"cycle"``.
            group_repeats (int, optional): G, sub-envs per group sharing a start.
            group_id_offset (int): added to the group ids.
            instruction_key (NestedKey, optional): where the env writes each sub-env's
                instruction; ``None``: none.
            max_steps (int, optional): episode length (default: the spec's).

        Returns:
            the env.
        """
        if split not in SPLITS:
            raise ValueError(f"split must be one of {list(SPLITS)}, got {split!r}.")
        if n_init_states is not None and not 1 <= int(n_init_states) <= self.n_init_states:
            raise ValueError(f"n_init_states must be in [1, {self.n_init_states}] (the init "
                             f"states per task and split of {self.name!r}), got "
                             f"{n_init_states}.")
        if instruction_key is not None and self.instructions is None:
            raise ValueError(
                f"{self.name!r} envs write no language instruction, but the policy reads one "
                f"at {instruction_key!r}: build the policy with instruction='task_id'.")
        # the spec's count unless narrowed: the planner draws init ids from the same range
        n_init = self.n_init_states if n_init_states is None else int(n_init_states)
        env = self.factory(int(num_envs), tasks=None if tasks is None else self.task_ids(tasks),
                           split=split, n_init_states=n_init,
                           init_state_mode=init_state_mode, group_repeats=group_repeats,
                           group_id_offset=group_id_offset, instruction_key=instruction_key,
                           max_steps=max_steps)
        try:
            require_reset_targets(env, who=f"GRPOEnvSpec {self.name!r}: its factory")
            self.check_episode_length(env, self.max_steps if max_steps is None
                                      else int(max_steps))
        except ValueError:
            if callable(getattr(env, "close", None)):
                env.close()
            raise
        return env

    def check_episode_length(self, env, max_steps: int) -> None:
        """Raises if ``env`` declares episodes longer than ``max_steps`` env steps.

        The pipeline sizes a step's collection and an evaluation's horizon by the spec's
        ``max_steps``; an env whose episodes run longer would leave them unfinished (a
        collector waiting for whole episodes never returns). An env that declares no
        ``max_steps`` attribute is not checked.

        Args:
            env (EnvBase): the env the factory built.
            max_steps (int): the episode length it was asked for.

        Example:
            >>> spec = env_spec("spatial")
            >>> spec.check_episode_length(spec.make(1, max_steps=20), 12)
            Traceback (most recent call last):
            ...
            ValueError: GRPOEnvSpec 'spatial' expects episodes of at most max_steps=12 env steps, but its factory built an env whose episodes run 20 (env.max_steps): a collection sized for 12 steps would wait for episodes that have not ended. Give the spec max_steps=20, or make the factory honour its max_steps argument.
        """
        length = getattr(env, "max_steps", None)
        if isinstance(length, numbers.Integral) and length > max_steps:
            raise ValueError(
                f"GRPOEnvSpec {self.name!r} expects episodes of at most max_steps={max_steps} "
                f"env steps, but its factory built an env whose episodes run {length} "
                f"(env.max_steps): a collection sized for {max_steps} steps would wait for "
                f"episodes that have not ended. Give the spec max_steps={length}, or make the "
                "factory honour its max_steps argument.")


#: the spec builder of each name :func:`env_spec` accepts, in registration order
_NAMED_BUILDERS: dict[str, Callable[[str], GRPOEnvSpec]] = {}


def register_env_names(names: Iterable[str], build: Callable[[str], GRPOEnvSpec]) -> None:
    """Lets :func:`env_spec` (and every pipeline argument) name a spec by a string.

    ``torchrl_extoken.envs`` registers the embedded suites' names at import, with
    :func:`~torchrl_extoken.envs.suite_env_spec` as their builder.

    Args:
        names (iterable of str): the names.
        build (callable): ``build(name) -> GRPOEnvSpec``.

    Example:
        >>> from torchrl_extoken.envs import suite_env_spec
        >>> register_env_names(["spatial"], suite_env_spec)  # already done at import
        >>> env_spec("spatial").name
        'spatial'
    """
    if not callable(build):
        raise TypeError(f"build must be callable, got {type(build).__name__}.")
    for name in names:
        _NAMED_BUILDERS[str(name)] = build


def env_spec(env: str | GRPOEnvSpec) -> GRPOEnvSpec:
    """The spec a pipeline argument stands for: a suite name or a :class:`GRPOEnvSpec`.

    Args:
        env (str or GRPOEnvSpec): a registered name (:func:`register_env_names`, e.g. an
            embedded suite's) or a spec.

    Raises:
        ValueError: for an unknown name, listing the registered ones.
        TypeError: for anything else, naming what was given.

    Example:
        >>> env_spec("spatial") == env_spec(env_spec("spatial"))
        True
    """
    if isinstance(env, GRPOEnvSpec):
        return env
    if isinstance(env, str):
        check_one_of("suite", env, tuple(_NAMED_BUILDERS))
        return _NAMED_BUILDERS[env](env)
    raise TypeError(f"Expected an embedded suite name (e.g. 'spatial') or a GRPOEnvSpec, got "
                    f"{type(env).__name__} {env!r}.")


def env_sizes(env: str | GRPOEnvSpec | EnvBase, *, state_key=("observation", "state"),
              ) -> tuple[int, int]:
    """``(state_dim, action_dim)`` read from an env's specs (a spec builds one sub-env).

    Args:
        env: a suite name, a :class:`GRPOEnvSpec` or a built env.

    Keyword Args:
        state_key (NestedKey): the observation the policy reads. Defaults to
            ``("observation", "state")``.

    Example:
        >>> env_sizes("spatial")
        (31, 4)
    """
    built = None
    if not isinstance(env, EnvBase):
        built = env = env_spec(env).make(1)
    try:
        spec = env.observation_spec
        if state_key not in spec.keys(True):
            raise ValueError(f"The env has no observation {state_key!r} (it has "
                             f"{sorted(map(str, spec.keys(True, True)))}).")
        return int(spec[state_key].shape[-1]), int(env.action_spec.shape[-1])
    finally:
        if built is not None:
            built.close()
