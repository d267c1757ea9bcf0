"""Real LIBERO as the pipeline's env: :func:`libero_env_spec`, a spec of :class:`~.libero.RealLiberoEnv`.

The spec's splits halve each task's 50 bundled init states (:data:`LIBERO_SPLITS`):
LIBERO's benchmarks evaluate on all 50, so the held-out protocol trains on the first half
and evaluates on the second, and the peer protocol trains on ``"eval"`` too.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ...validation import check_int, check_one_of
from .libero import RealLiberoEnv
from .libero_scenes import (
    DEFAULT_MAX_STEPS,
    MAX_STEPS,
    import_libero,
    libero_available,
    load_suite,
)

if TYPE_CHECKING:
    from ..spec import GRPOEnvSpec

__all__ = ["LIBERO_SPLITS", "libero_env_spec"]


#: the bundled init states of each split: LIBERO ships 50 per task, which its benchmarks
#: evaluate on; the held-out protocol trains on the first half and evaluates on the second
LIBERO_SPLITS = {"train": range(0, 25), "eval": range(25, 50), "all": range(0, 50)}


class _LiberoFactory:
    """A picklable :class:`~..spec.GRPOEnvSpec` factory of :class:`RealLiberoEnv`."""

    def __init__(self, suite: str, max_steps: int, env_kwargs: dict):
        self.suite, self.max_steps, self.env_kwargs = suite, max_steps, dict(env_kwargs)

    def __call__(self, num_envs, *, tasks=None, split="train", n_init_states=None,
                 init_state_mode="random", group_repeats=None, group_id_offset=0,
                 instruction_key=None, max_steps=None):
        check_one_of("split", split, tuple(LIBERO_SPLITS))
        ids = list(LIBERO_SPLITS[split])
        if n_init_states is not None:
            if not 1 <= int(n_init_states) <= len(ids):
                raise ValueError(f"n_init_states={n_init_states!r}: the {split!r} split of "
                                 f"{self.suite!r} holds {len(ids)} init states per task.")
            ids = ids[: int(n_init_states)]
        # the spec's contract: None writes no instruction (RealLiberoEnv's own default
        # writes one, a string the multi-process collectors would have to ship)
        kwargs = {**self.env_kwargs, "instruction_key": instruction_key}
        return RealLiberoEnv(self.suite, num_envs, tasks=tasks, init_state_mode=init_state_mode,
                             init_ids=ids, group_repeats=group_repeats,
                             group_id_offset=group_id_offset,
                             max_steps=self.max_steps if max_steps is None else max_steps,
                             **kwargs)


def libero_env_spec(suite: str = "libero_spatial", *, max_steps: int | None = None,
                    **env_kwargs) -> GRPOEnvSpec:
    """Real LIBERO as the pipeline's env: a :class:`~..spec.GRPOEnvSpec` of :class:`RealLiberoEnv`.

    Pass it wherever the pipeline takes a suite name (``GRPOConfig(suite=spec)``,
    ``prepare_rl(spec, demos=...)``, ``evaluate``). Task ids are the suite's (pick some
    with ``tasks=``); the ``"train"`` split is bundled init states 0-24 of each task, the
    ``"eval"`` split 25-49 (:data:`LIBERO_SPLITS`; the peer protocol trains on ``"eval"``).
    Building the spec reads the suite's task list, not a simulation.

    Args:
        suite (str): a LIBERO suite of the package. Defaults to ``"libero_spatial"``.

    Keyword Args:
        max_steps (int, optional): the episode length (default: the suite's
            :data:`MAX_STEPS`).
        **env_kwargs: more :class:`RealLiberoEnv` keyword arguments (``proprio_keys``,
            ``object_state``, ``from_pixels``, ``settle_steps``, ...).

    Raises:
        ImportError: without the ``[libero]`` extra, naming the install command.

    Example:
        >>> spec = libero_env_spec("libero_spatial", max_steps=60)  # doctest: +SKIP
        >>> spec.num_tasks, spec.n_init_states  # doctest: +SKIP
        (10, 25)
    """
    from ..spec import GRPOEnvSpec

    benchmark, _, _ = import_libero(libero_available())
    loaded = load_suite(benchmark, str(suite))
    names = tuple(str(loaded.get_task(t).name) for t in range(int(loaded.n_tasks)))
    instructions = tuple(str(loaded.get_task(t).language) for t in range(int(loaded.n_tasks)))
    steps = check_int("max_steps", max_steps if max_steps is not None
                      else MAX_STEPS.get(str(suite), DEFAULT_MAX_STEPS))
    return GRPOEnvSpec(f"libero:{suite}", _LiberoFactory(str(suite), steps, env_kwargs), names, steps,
                       n_init_states=len(LIBERO_SPLITS["train"]), instructions=instructions,
                       selects_tasks=True)
