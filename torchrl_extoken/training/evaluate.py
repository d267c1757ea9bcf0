"""Batched evaluation on the fixed init states of a suite, with or without exploration tokens.

:func:`evaluate` runs every (task, init state) pair of a split exactly once, all in one
natively batched :class:`~torchrl_extoken.envs.LiberoLikeEnv` (or a few batches), with the
policy's argmax action by default. :func:`evaluate_tokens` repeats that for every fixed
token, which gives the per-task argmax-mode token and the best-of-K oracle, and
:func:`token_distinctness` measures whether tokens change *behaviour* (end-effector paths)
more than sampling noise does.

**The success metric.** An episode succeeds iff ``"success"`` is set on its final step.
The suite terminates an episode on the step its success predicate first holds, so this is
the same as "success at any time", and there is no other metric in this module.

**No eval leakage.** ``split="eval"`` (the default) uses the eval init states, which are
disjoint from the ``"train"`` states demos and RL use. Anything chosen from evaluation
results (e.g. the argmax-mode token) must be chosen on ``split="train"`` results and only
then evaluated on ``"eval"``: :meth:`TokenSweep.best_token_per_task` takes the sweep to
choose on explicitly.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data.vla.schema import INSTRUCTION_KEY
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import Transform
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm.auto import tqdm

from ..envs.batched_env import LiberoLikeEnv
from ..envs.demos import demo_steps
from ..envs.layout import STATE_DIM
from ..envs.suites import N_INIT_STATES, SPLITS, get_suite, init_states
from ..modules.chunking import make_chunked_env
from ..tokens.paths import resample, to_task_frame
from ..transforms import ExplorationTokenTransform
from ..utils import check_one_of, num_tokens_of

__all__ = [
    "EvalResult",
    "TokenSweep",
    "Distinctness",
    "evaluate",
    "evaluate_tokens",
    "token_distinctness",
    "path_distance",
    "uniform_tokens",
    "SUCCESS_METRIC",
]

#: the one success metric reported by this module (see the module docstring)
SUCCESS_METRIC = "success_at_episode_end (== success at any time: the env terminates on success)"

_NO_TOKEN = -1


# ----------------------------------------------------------------------------- results
@dataclass
class EvalResult:
    """Outcome of :func:`evaluate`: one episode per (task, init state).

    Attributes:
        suite (str): the suite name.
        split (str): the init-state split (``"eval"`` or ``"train"``).
        task_ids (list of int): suite-local ids of the evaluated tasks (row order).
        task_names (list of str): their names.
        success (torch.Tensor): bool ``[n_tasks, n_init]``, ``"success"`` at the episode's
            end (== at any time, see :data:`SUCCESS_METRIC`).
        tokens (torch.Tensor): int64 ``[n_tasks, n_init]``, the exploration token of each
            episode (``-1``: the policy takes no token).
        lengths (torch.Tensor): int64 ``[n_tasks, n_init]``, env steps (actions) executed.
        diverged (torch.Tensor): bool ``[n_tasks, n_init]``, episodes cut by a simulation
            blow-up (counted as failures).
        token_source (str): ``"none"``, ``"uniform"``, ``"fixed"``, ``"per_task"`` or
            ``"per_episode"``.
        deterministic (bool): whether the argmax action was used.
        seed (int): the evaluation seed.
        max_steps (int): episode horizon in env steps.
        chunk_size (int): env steps per policy decision.
        wall_time_s (float): seconds the evaluation took.
        state_paths (torch.Tensor, optional): float32 ``[n_tasks, n_init, max_steps + 1, 31]``,
            the state at every step (``record_paths=True``); rows past ``lengths`` repeat
            the final state.
        frame_origin (torch.Tensor): float32 ``[n_tasks, n_init, 3]``, each episode's task
            frame origin (the manipulated object's start).
        frame_yaw (torch.Tensor): float32 ``[n_tasks, n_init]``, the task frame heading.

    Example:
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> actor = ExTokenActor(num_tokens=3, instruction="none", chunk_size=8, seed=0)
        >>> r = evaluate(actor, "spatial", tasks=[0], n_init_states=2, max_steps=16,
        ...              progress=False)
        >>> r.success.shape, r.mean, list(r.per_task())
        (torch.Size([1, 2]), 0.0, ['red_cube_to_plate'])
    """

    suite: str
    split: str
    task_ids: list[int]
    task_names: list[str]
    success: torch.Tensor
    tokens: torch.Tensor
    lengths: torch.Tensor
    diverged: torch.Tensor
    token_source: str
    deterministic: bool
    seed: int
    max_steps: int
    chunk_size: int
    wall_time_s: float = 0.0
    state_paths: torch.Tensor | None = None
    frame_origin: torch.Tensor | None = None
    frame_yaw: torch.Tensor | None = None
    extra: dict = field(default_factory=dict)

    @property
    def n_tasks(self) -> int:
        """Number of evaluated tasks."""
        return int(self.success.shape[0])

    @property
    def n_init_states(self) -> int:
        """Init states per task."""
        return int(self.success.shape[1])

    @property
    def mean(self) -> float:
        """Success rate over every episode (all tasks weigh alike: same count per task)."""
        return float(self.success.float().mean())

    def per_task(self) -> dict[str, float]:
        """Success rate per task name."""
        rates = self.success.float().mean(1).tolist()
        return dict(zip(self.task_names, rates))

    @property
    def ee_paths(self) -> torch.Tensor | None:
        """End-effector paths ``[n_tasks, n_init, max_steps + 1, 3]`` (world frame), or ``None``.

        Valid up to index ``lengths`` (inclusive); later rows repeat the final position.
        """
        return None if self.state_paths is None else self.state_paths[..., 0:3]

    def _need_paths(self, what: str) -> torch.Tensor:
        if self.state_paths is None:
            raise ValueError(f"{what} needs the recorded paths: evaluate with record_paths=True.")
        return self.state_paths

    def task_frame_paths(self, num_points: int = 32) -> torch.Tensor:
        """End-effector paths in each episode's task frame, resampled in time.

        The task frame (origin at the manipulated object's start, x toward its goal) takes
        the layout out of the path, so paths from different init states compare by how
        the arm moved (DESIGN.md, section 4).

        Args:
            num_points (int): points per path. Defaults to ``32``.

        Returns:
            float64 ``[n_tasks, n_init, num_points, 3]``.

        Example:
            >>> r.task_frame_paths(16).shape  # doctest: +SKIP
            torch.Size([6, 50, 16, 3])
        """
        paths = self._need_paths("task_frame_paths()")[..., 0:3]
        n, m = self.n_tasks, self.n_init_states
        flat = resample(paths.reshape(n * m, *paths.shape[2:]), self.lengths.reshape(-1),
                        num_points)
        flat = to_task_frame(flat, self.frame_origin.reshape(n * m, 3),
                             self.frame_yaw.reshape(n * m))
        return flat.reshape(n, m, num_points, 3)

    def trajectories(self) -> TensorDict:
        """The episodes as a demo-layout TensorDict (docs/CONTRACTS.md), batch ``[n_tasks * n_init]``.

        Holds ``task_id``, ``init_id``, ``token``, ``success``, ``length``, ``frame_origin``,
        ``frame_yaw`` and ``steps`` (``("observation", "state")``, ``ee_pos``, ``gripper``,
        ``object_pos``, ``mask``), so a fitted
        :class:`~torchrl_extoken.tokens.StatePathEncoder` embeds rollouts in the space its
        tokens were fitted in. Actions are not recorded.

        Example:
            >>> td = r.trajectories()  # doctest: +SKIP
            >>> book.assign(td)  # doctest: +SKIP
        """
        states = self._need_paths("trajectories()")
        n, m = self.n_tasks, self.n_init_states
        length = self.lengths.reshape(-1)
        steps = demo_steps(states.reshape(n * m, states.shape[2], STATE_DIM), length)
        return TensorDict(
            {
                "task_id": torch.tensor(self.task_ids).repeat_interleave(m),
                "init_id": torch.arange(m).repeat(n),
                "exploration_token": self.tokens.reshape(-1),
                "success": self.success.reshape(-1),
                "length": length,
                "frame_origin": self.frame_origin.reshape(n * m, 3),
                "frame_yaw": self.frame_yaw.reshape(n * m),
                "steps": steps,
            },
            batch_size=[n * m],
        )

    def to_dict(self, *, episodes: bool = False) -> dict:
        """A JSON-ready summary.

        Args:
            episodes (bool): also include the per-episode ``success``/``tokens``/``lengths``
                lists. Defaults to ``False``.

        Example:
            >>> sorted(r.to_dict())[:3]  # doctest: +SKIP
            ['chunk_size', 'deterministic', 'diverged']
        """
        out = {
            "suite": self.suite,
            "split": self.split,
            "metric": SUCCESS_METRIC,
            "success_rate": self.mean,
            "per_task": self.per_task(),
            "n_tasks": self.n_tasks,
            "n_init_states": self.n_init_states,
            "n_episodes": int(self.success.numel()),
            "mean_length": float(self.lengths.float().mean()),
            "diverged": int(self.diverged.sum()),
            "token_source": self.token_source,
            "deterministic": self.deterministic,
            "seed": self.seed,
            "max_steps": self.max_steps,
            "chunk_size": self.chunk_size,
            "wall_time_s": round(self.wall_time_s, 3),
        }
        if self.token_source in ("fixed", "per_task"):
            out["token_per_task"] = dict(zip(self.task_names, self.tokens[:, 0].tolist()))
        out.update(self.extra)
        if episodes:
            out["episodes"] = {
                "success": self.success.int().tolist(),
                "tokens": self.tokens.tolist(),
                "lengths": self.lengths.tolist(),
            }
        return out

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(suite={self.suite!r}, split={self.split!r}, "
            f"tokens={self.token_source!r}, episodes={self.success.numel()}, "
            f"success={self.mean:.3f})"
        )


@dataclass
class TokenSweep:
    """Every fixed token evaluated on the same init states (:func:`evaluate_tokens`).

    Args:
        results (list of EvalResult): ``results[k]``: every episode with token ``k``.

    Example:
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> actor = ExTokenActor(num_tokens=2, instruction="none", chunk_size=8, seed=0)
        >>> sweep = evaluate_tokens(actor, "spatial", 2, tasks=[0], n_init_states=2,
        ...                         max_steps=8, progress=False)
        >>> sweep.success.shape, sweep.best_token_per_task().tolist()
        (torch.Size([2, 1, 2]), [0])
    """

    results: list[EvalResult]

    def __post_init__(self):
        if not self.results:
            raise ValueError("A TokenSweep needs at least one EvalResult.")
        first = self.results[0]
        for k, r in enumerate(self.results):
            if r.success.shape != first.success.shape or r.task_ids != first.task_ids:
                raise ValueError(
                    f"Result {k} covers tasks {r.task_ids} x {r.n_init_states} init states; "
                    f"result 0 covers {first.task_ids} x {first.n_init_states}."
                )

    @property
    def K(self) -> int:
        """Number of tokens swept."""
        return len(self.results)

    @property
    def task_names(self) -> list[str]:
        """Task names, row order."""
        return self.results[0].task_names

    @property
    def task_ids(self) -> list[int]:
        """Suite-local task ids, row order."""
        return self.results[0].task_ids

    @property
    def success(self) -> torch.Tensor:
        """bool ``[K, n_tasks, n_init]``."""
        return torch.stack([r.success for r in self.results])

    @property
    def lengths(self) -> torch.Tensor:
        """int64 ``[K, n_tasks, n_init]``."""
        return torch.stack([r.lengths for r in self.results])

    def rates(self) -> torch.Tensor:
        """Success rate per token and task, float ``[K, n_tasks]``."""
        return self.success.float().mean(-1)

    def best_token_per_task(self, on: TokenSweep | Sequence[int] | torch.Tensor | None = None
                            ) -> torch.Tensor:
        """The argmax-mode token of each task: the token with the highest success rate.

        Choose it on *train* init states and evaluate it on eval states, or the reported
        number is selected on the test set. Ties go to the lowest token id.

        Args:
            on: what to choose on: ``None`` (this sweep's episodes), another
                :class:`TokenSweep` over the same tasks and tokens (e.g. the
                ``split="train"`` sweep, when ``self`` is the eval one), or init-state
                indices of this sweep (a held-out part of its states).

        Returns:
            int64 ``[n_tasks]``.

        Example:
            >>> best = train_sweep.best_token_per_task()  # doctest: +SKIP
            >>> evaluate(actor, "spatial", tokens=best)  # doctest: +SKIP
        """
        if on is None:
            success = self.success
        elif isinstance(on, TokenSweep):
            if on.K != self.K or on.task_ids != self.task_ids:
                raise ValueError(
                    f"The sweep to choose on has K={on.K} and tasks {on.task_ids}; this one has "
                    f"K={self.K} and tasks {self.task_ids}."
                )
            success = on.success
        else:
            idx = torch.as_tensor(on, dtype=torch.long).reshape(-1)
            n = self.results[0].n_init_states
            if idx.numel() == 0 or ((idx < 0) | (idx >= n)).any():
                raise ValueError(f"on= init-state indices must be non-empty and in [0, {n}), "
                                 f"got {idx.tolist()}.")
            success = self.success[..., idx]
        rates = success.float().mean(-1)  # [K, n_tasks]
        # argmax returns the first maximum: ties go to the lowest token id
        return rates.argmax(0)

    def select(self, tokens: torch.Tensor) -> EvalResult:
        """The episodes of a token choice, read from the sweep (no new rollouts).

        With a deterministic policy, token ``k`` on init state ``i`` gives the very same
        episode whether it ran in the sweep or alone (up to floating-point differences
        between batch sizes), so this equals ``evaluate(..., tokens=tokens)``.

        Args:
            tokens (torch.Tensor): int64 ``[n_tasks]`` or ``[n_tasks, n_init]``.

        Example:
            >>> sweep.select(torch.tensor([0])).mean  # doctest: +SKIP
        """
        first = self.results[0]
        tok = _token_table(tokens, self.K, first.n_tasks, first.n_init_states)
        source = "per_task" if torch.as_tensor(tokens).ndim == 1 else "per_episode"
        return self._gather(tok, source)

    def oracle(self) -> EvalResult:
        """Best-of-K per init state: an episode counts as a success if *any* token succeeds.

        An **upper bound**, not a policy: it picks the token after seeing the outcome. The
        token reported per episode is the lowest successful one (token 0 if none is).

        Example:
            >>> sweep.oracle().mean >= sweep.rates().max(0).values.mean()  # doctest: +SKIP
            True
        """
        success = self.success  # [K, n, m]
        # argmax over bool-as-int: the first successful token, 0 when none
        tok = success.int().argmax(0)
        out = self._gather(tok, "oracle")
        out.extra = {**out.extra, "note": "upper bound: best-of-K chosen per init state after "
                     "seeing the outcomes"}
        return out

    def _gather(self, tok: torch.Tensor, source: str) -> EvalResult:
        first = self.results[0]
        idx = tok.unsqueeze(0)

        def pick(x):
            return x.gather(0, idx).squeeze(0)

        paths = None
        if all(r.state_paths is not None for r in self.results):
            stacked = torch.stack([r.state_paths for r in self.results])
            shape = (1, *tok.shape, *stacked.shape[3:])
            paths = stacked.gather(0, tok.view(1, *tok.shape, 1, 1).expand(shape)).squeeze(0)
        return EvalResult(
            suite=first.suite, split=first.split, task_ids=first.task_ids,
            task_names=first.task_names, success=pick(self.success), tokens=tok.clone(),
            lengths=pick(self.lengths),
            diverged=pick(torch.stack([r.diverged for r in self.results])),
            token_source=source, deterministic=first.deterministic, seed=first.seed,
            max_steps=first.max_steps, chunk_size=first.chunk_size,
            wall_time_s=sum(r.wall_time_s for r in self.results), state_paths=paths,
            frame_origin=first.frame_origin, frame_yaw=first.frame_yaw,
        )

    def to_dict(self) -> dict:
        """JSON-ready: success rate per token (overall and per task), best tokens, oracle."""
        rates = self.rates()
        return {
            "suite": self.results[0].suite,
            "split": self.results[0].split,
            "K": self.K,
            "success_per_token": self.success.float().mean((1, 2)).tolist(),
            "success_per_token_per_task": {
                name: rates[:, i].tolist() for i, name in enumerate(self.task_names)
            },
            "best_token_per_task": dict(zip(self.task_names, self.best_token_per_task().tolist())),
            "oracle_success_rate": self.oracle().mean,
        }


def uniform_tokens(K: int, n_tasks: int, n_init_states: int, seed: int = 0) -> torch.Tensor:
    """The uniform random tokens :func:`evaluate` uses for ``tokens="uniform"``.

    One draw per (task row, init state), from a generator seeded with ``seed``, so the
    tokens do not depend on how episodes are batched. Pass the result to
    :meth:`TokenSweep.select` to read the uniform-token episodes from a sweep.

    Args:
        K (int): number of tokens.
        n_tasks (int): task rows.
        n_init_states (int): init states per task.
        seed (int): the evaluation seed. Defaults to ``0``.

    Returns:
        int64 ``[n_tasks, n_init_states]`` in ``[0, K)``.

    Example:
        >>> uniform_tokens(6, 2, 3, seed=0).shape
        torch.Size([2, 3])
    """
    K = _check_int("K", num_tokens_of(K))
    gen = torch.Generator().manual_seed(int(seed))
    return torch.randint(K, (_check_int("n_tasks", n_tasks), _check_int("n_init_states", n_init_states)),
                         generator=gen)


# ----------------------------------------------------------------------------- internals
class _TokenTable(TensorDictModuleBase):
    """A token selector that looks an episode's token up by ``(task_id, init_id)``.

    It plugs a precomputed token table into :class:`ExplorationTokenTransform`'s selector
    interface, so evaluation assigns tokens through the same transform RL uses.
    """

    def __init__(self, table: torch.Tensor, log_prob: float, token_key, log_prob_key):
        super().__init__()
        self.in_keys = ["task_id", "init_id"]
        self.out_keys = [token_key, log_prob_key]
        self.table = table  # [n_suite_tasks, n_init], -1 where a task is not evaluated
        self.log_prob = float(log_prob)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        task = td.get("task_id").reshape(-1)
        init = td.get("init_id").reshape(-1)
        tok = self.table[task, init]
        td.set(self.out_keys[0], tok.reshape(-1, 1))
        td.set(self.out_keys[1], torch.full((tok.numel(), 1), self.log_prob))
        return td


class _EpisodeRecorder(Transform):
    """Counts executed env steps (and optionally keeps the states) of every sub-env.

    It sits *before* the chunking transform, so it runs once per env step, and reads the
    partial-step mask (``"_step"``) that marks the sub-envs actually stepped. Its buffers
    live in one dict that is mutated in place: TorchRL rebuilds a transform's parent env
    from shallow copies of the preceding transforms, and the copies must share the buffers.
    """

    def __init__(self, record_states: bool):
        super().__init__(in_keys=[], out_keys=[])
        self.log = {"record": bool(record_states), "steps": None, "states": []}

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        # evaluation always resets the whole batch at once
        n = tensordict_reset.batch_size[0]
        self.log["steps"] = torch.zeros(n, dtype=torch.int64)
        self.log["states"].clear()
        if self.log["record"]:
            self.log["states"].append(tensordict_reset.get(("observation", "state")).clone())
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase):
        active = tensordict.get("_step", None)
        n = next_tensordict.batch_size[0]
        active = (torch.ones(n, dtype=torch.bool) if active is None
                  else active.reshape(n, -1).any(-1).cpu())
        self.log["steps"] += active
        if self.log["record"]:
            # masked sub-envs are frozen by the env, so their state simply repeats
            self.log["states"].append(next_tensordict.get(("observation", "state")).clone())
        return next_tensordict


def _actor_attr(actor, name, default=None):
    value = getattr(actor, name, None)
    if value is None:
        value = getattr(getattr(actor, "net", None), name, default)
    return value


def _reads_instruction(actor) -> NestedKey | None:
    """The instruction key the actor reads, or ``None`` when it does not read one."""
    net = getattr(actor, "net", None)
    if net is not None and hasattr(net, "instruction"):
        return net.tensor_keys.instruction if net.instruction == "hash" else None
    in_keys = getattr(actor, "in_keys", None) or []
    return INSTRUCTION_KEY if INSTRUCTION_KEY in in_keys else None


def _token_table(tokens, k: int, n_tasks: int, n_init: int) -> torch.Tensor:
    """Validates a per-task ``[n_tasks]`` or per-episode ``[n_tasks, n_init]`` token tensor."""
    if isinstance(tokens, bool) or not isinstance(tokens, (int, torch.Tensor, np.ndarray, list, tuple)):
        raise TypeError(
            "tokens must be None, 'uniform', an int, or an int64 tensor of shape "
            f"[n_tasks] or [n_tasks, n_init_states]; got {type(tokens).__name__}."
        )
    t = torch.as_tensor(tokens)
    if t.dtype.is_floating_point or t.dtype == torch.bool or t.is_complex():
        raise TypeError(f"tokens must be integers, got dtype {t.dtype}.")
    t = t.long()
    if t.ndim == 0:
        t = t.expand(n_tasks, n_init)
    elif t.shape == (n_tasks,):
        t = t[:, None].expand(n_tasks, n_init)
    elif t.shape != (n_tasks, n_init):
        raise ValueError(
            f"tokens must have shape [n_tasks] = [{n_tasks}] (one per task) or "
            f"[n_tasks, n_init_states] = [{n_tasks}, {n_init}] (one per episode), "
            f"got {list(t.shape)}."
        )
    bad = (t < 0) | (t >= k)
    if bad.any():
        raise ValueError(
            f"Exploration tokens must lie in [0, {k}) (the policy's K), got the value(s) "
            f"{t[bad].unique().tolist()}."
        )
    return t.contiguous()


def _check_int(name: str, value, low: int = 1) -> int:
    if isinstance(value, bool) or int(value) != value or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}.")
    return int(value)


# ----------------------------------------------------------------------------- evaluate
def evaluate(
    actor,
    suite: str,
    *,
    tokens: str | int | torch.Tensor | None = "uniform",
    split: str = "eval",
    n_init_states: int = 50,
    tasks: Sequence[int | str] | None = None,
    seed: int = 0,
    deterministic: bool = True,
    record_paths: bool = False,
    progress: bool = True,
    num_envs: int | None = None,
    max_steps: int | None = None,
) -> EvalResult:
    """Evaluates a policy once on every (task, init state) pair of a split.

    One :class:`~torchrl_extoken.envs.LiberoLikeEnv` steps ``num_envs`` episodes together,
    wrapped in :func:`~torchrl_extoken.modules.make_chunked_env` (one decision executes
    ``actor.chunk_size`` env steps) and an
    :class:`~torchrl_extoken.transforms.ExplorationTokenTransform`. Every pair runs exactly
    once: each batch is reset onto its pairs (``reset_task_id`` / ``reset_init_id``, in the
    env's ``"cycle"`` order) and the ids the env reports are checked. A batch runs until
    every episode is done, with finished episodes frozen (TorchRL's ``"_step"`` mask), so
    they cost no simulation; a short last batch is padded with episodes frozen from the
    start.

    Success is ``"success"`` at the episode's end, which equals success at any time (the
    env terminates on success), see :data:`SUCCESS_METRIC`.

    **Reproducibility.** Init states are fixed per split; ``"uniform"`` tokens are drawn
    from ``seed`` per (task, init) pair, independently of ``num_envs``. With
    ``deterministic=True`` (default; per-element argmax bins) nothing else is random.
    With ``deterministic=False`` actions are sampled from torch's generator seeded with
    ``seed`` (the global RNG state is restored afterwards); the draws then also depend on
    ``num_envs``.

    Args:
        actor: the policy, e.g. an :class:`~torchrl_extoken.modules.ExTokenActor`. Any
            TensorDict module works that has ``chunk_size`` and writes an action chunk
            ``[N, chunk_size, 4]``; ``use_token``/``num_tokens`` say whether and how many
            tokens it reads (``False``/``0`` when absent).
        suite (str): ``"spatial"``, ``"object"``, ``"goal"`` or ``"long"``.

    Keyword Args:
        tokens: the exploration token of each episode:

            * ``None``: no token (the ``use_token=False`` baseline);
            * ``"uniform"``: a uniform random token in ``[0, K)`` per episode (default);
            * an ``int`` ``k``: token ``k`` for every episode;
            * an int64 tensor ``[n_tasks]``: one token per task (e.g. the argmax-mode
              token from :meth:`TokenSweep.best_token_per_task`);
            * an int64 tensor ``[n_tasks, n_init_states]``: one token per episode.

        split (str): ``"eval"`` (default; disjoint from the train states) or ``"train"``.
        n_init_states (int): the first ``n`` init states of each task. Defaults to ``50``.
        tasks (sequence of int or str, optional): task ids or names; default: every task.
            Rows of the result follow this order.
        seed (int): seeds the uniform tokens and action sampling. Defaults to ``0``.
        deterministic (bool): argmax actions (``ExplorationType.DETERMINISTIC``) or
            samples (``RANDOM``). Defaults to ``True``.
        record_paths (bool): keep every state of every episode (for behaviour analysis,
            :meth:`EvalResult.task_frame_paths`, :meth:`EvalResult.trajectories`).
            Defaults to ``False``.
        progress (bool): show a tqdm bar of finished episodes. Defaults to ``True``.
        num_envs (int, optional): episodes stepped together; default: all pairs in one
            batch. Smaller values run several balanced batches.
        max_steps (int, optional): override the suite's episode length (tests, smoke runs).

    Returns:
        an :class:`EvalResult`.

    Raises:
        ValueError: unknown suite or split, a token out of ``[0, K)``, a token tensor of the
            wrong shape, tokens for a policy without tokens or none for one with tokens.

    Examples:
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> actor = ExTokenActor(num_tokens=3, instruction="none", chunk_size=8, seed=0)
        >>> r = evaluate(actor, "spatial", tasks=[0, 1], n_init_states=3, max_steps=16,
        ...              progress=False)
        >>> r.success.shape, r.tokens.shape, r.lengths.max().item()
        (torch.Size([2, 3]), torch.Size([2, 3]), 16)
        >>> evaluate(actor, "spatial", tokens=torch.tensor([0, 2]), tasks=[0, 1],
        ...          n_init_states=3, max_steps=16, progress=False).tokens[:, 0].tolist()
        [0, 2]
    """
    t0 = time.perf_counter()
    s = get_suite(suite)  # raises on an unknown suite
    check_one_of("split", split, SPLITS)
    n_init = _check_int("n_init_states", n_init_states)
    if n_init > N_INIT_STATES:
        raise ValueError(
            f"n_init_states={n_init} exceeds the {N_INIT_STATES} fixed init states per task "
            "and split."
        )
    if tasks is None:
        task_ids = list(range(len(s.tasks)))
    else:
        task_ids = [s.task_id(t) if isinstance(t, str) else int(t) for t in tasks]
        if not task_ids:
            raise ValueError("tasks must name at least one task.")
        bad = [t for t in task_ids if not 0 <= t < len(s.tasks)]
        if bad:
            raise ValueError(f"Task id(s) {bad} out of range for suite {suite!r}: expected "
                             f"0 <= id < {len(s.tasks)}.")
        if len(set(task_ids)) != len(task_ids):
            raise ValueError(f"tasks must be distinct, got {task_ids}.")
    chunk = _actor_attr(actor, "chunk_size")
    if chunk is None:
        raise TypeError(
            f"{type(actor).__name__} has no chunk_size: evaluate() needs to know how many env "
            "steps one decision executes."
        )
    chunk = _check_int("chunk_size", chunk)
    net = getattr(actor, "net", None)
    if getattr(net, "instruction", None) == "task_id" and max(task_ids) >= net.num_tasks:
        raise ValueError(
            f"The policy looks tasks up in a table of num_tasks={net.num_tasks}, but suite "
            f"{suite!r} task id {max(task_ids)} is evaluated: build it with num_tasks >= "
            f"{max(task_ids) + 1} (the suite has {len(s.tasks)} tasks)."
        )
    use_token = bool(_actor_attr(actor, "use_token", False))
    k = int(_actor_attr(actor, "num_tokens", 0) or 0) if use_token else 0

    # ---- tokens: validated here, before any env is built
    n_tasks = len(task_ids)
    token_key = getattr(getattr(actor, "net", None), "tensor_keys", None)
    token_key = token_key.exploration_token if token_key is not None else "exploration_token"
    if tokens is None:
        if use_token:
            raise ValueError(
                f"The policy is token-conditioned (K={k}) but tokens=None: pass tokens="
                "'uniform', a token id, or a token tensor (tokens=None is for the "
                "use_token=False baseline)."
            )
        table, source, log_prob = None, "none", 0.0
    else:
        if not use_token:
            raise ValueError(
                f"The policy takes no exploration token (use_token=False) but tokens={tokens!r} "
                "was given: pass tokens=None for the baseline."
            )
        if isinstance(tokens, str):
            if tokens != "uniform":
                raise ValueError(f"Unknown tokens {tokens!r}; expected None, 'uniform', an int or "
                                 "a LongTensor.")
            table = uniform_tokens(k, n_tasks, n_init, seed)
            source, log_prob = "uniform", -math.log(k)
        else:
            table = _token_table(tokens, k, n_tasks, n_init)
            ndim = torch.as_tensor(tokens).ndim
            source = {0: "fixed", 1: "per_task"}.get(ndim, "per_episode")
            log_prob = 0.0

    # ---- the env: every (task, init) pair once, in balanced batches
    pairs = [(t, i) for t in task_ids for i in range(n_init)]
    n_pairs = len(pairs)
    n_envs = n_pairs if num_envs is None else _check_int("num_envs", num_envs)
    n_batches = math.ceil(n_pairs / min(n_envs, n_pairs))
    n_envs = math.ceil(n_pairs / n_batches)
    instruction_key = _reads_instruction(actor)
    base = LiberoLikeEnv(
        suite, num_envs=n_envs, tasks=task_ids, split=split, init_state_mode="cycle",
        n_init_states=n_init, instruction_key=instruction_key, max_steps=max_steps,
    )
    horizon = base.max_steps
    recorder = _EpisodeRecorder(record_paths)
    env = make_chunked_env(TransformedEnv(base, recorder), chunk)
    if table is not None:
        full = torch.full((len(s.tasks), n_init), _NO_TOKEN, dtype=torch.long)
        full[torch.tensor(task_ids)] = table
        env.append_transform(ExplorationTokenTransform(
            k, source="selector", seed=seed, token_key=token_key,
            selector=_TokenTable(full, log_prob, token_key, "exploration_token_log_prob"),
        ))
    env.set_seed(int(seed))

    success = torch.zeros(n_tasks, n_init, dtype=torch.bool)
    diverged = torch.zeros(n_tasks, n_init, dtype=torch.bool)
    lengths = torch.zeros(n_tasks, n_init, dtype=torch.long)
    used = torch.full((n_tasks, n_init), _NO_TOKEN, dtype=torch.long)
    paths = (torch.zeros(n_tasks, n_init, horizon + 1, STATE_DIM) if record_paths else None)
    row_of = {t: r for r, t in enumerate(task_ids)}
    max_decisions = math.ceil(horizon / chunk) + 1

    was_training = getattr(actor, "training", False)
    if hasattr(actor, "eval"):
        actor.eval()
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    bar = tqdm(total=n_pairs, desc=f"eval[{suite}/{split}/{source}]", disable=not progress,
               leave=False)
    try:
        with torch.random.fork_rng(devices=[]), torch.no_grad(), set_exploration_type(mode):
            torch.manual_seed(int(seed))
            for b in range(n_batches):
                # sub-env j of batch b runs pair b * n_envs + j; a short last batch is
                # padded with wrapped-around pairs that stay frozen from the start. The pairs
                # are forced with set_reset_targets, which reaches the base env through the
                # wrappers; the check below makes sure every sub-env starts where it must.
                first = b * n_envs
                n_real = min(n_envs, n_pairs - first)
                batch = [pairs[(first + j) % n_pairs] for j in range(n_envs)]
                want_task = torch.tensor([p[0] for p in batch])
                want_init = torch.tensor([p[1] for p in batch])
                env.set_reset_targets(want_task, want_init)
                td = env.reset()
                if (td["task_id"].reshape(-1) != want_task).any() or (
                    td["init_id"].reshape(-1) != want_init
                ).any():
                    raise RuntimeError(
                        f"The env did not start from the forced (task, init) pairs {batch} but "
                        f"from {list(zip(td['task_id'].reshape(-1).tolist(), td['init_id'].reshape(-1).tolist()))}."
                    )
                done = torch.zeros(n_envs, dtype=torch.bool)
                done[n_real:] = True
                ok = torch.zeros(n_envs, dtype=torch.bool)
                div = torch.zeros(n_envs, dtype=torch.bool)
                tok = (td.get(token_key).reshape(-1) if table is not None
                       else torch.full((n_envs,), _NO_TOKEN))
                for _ in range(max_decisions):
                    if done.all():
                        break
                    td.set("_step", ~done)
                    td = actor(td)
                    td = env.step(td)
                    nxt = td.get("next")
                    ended = nxt.get("done").reshape(-1) & ~done
                    ok |= nxt.get("success").reshape(-1) & ended
                    div |= nxt.get("diverged").reshape(-1) & ended
                    done |= ended
                    bar.update(int(ended[:n_real].sum()))
                    td = env.step_mdp(td)
                if not done.all():
                    raise RuntimeError(
                        f"{int((~done).sum())} episodes did not end within {max_decisions} "
                        f"decisions of {chunk} steps (max_steps={horizon})."
                    )
                steps = recorder.log["steps"]
                states = torch.stack(recorder.log["states"], 1) if record_paths else None
                for j, (t, i) in enumerate(batch[:n_real]):
                    r = row_of[t]
                    success[r, i], diverged[r, i] = ok[j], div[j]
                    lengths[r, i], used[r, i] = steps[j], tok[j]
                    if record_paths:
                        p = states[j, : horizon + 1]
                        paths[r, i, : p.shape[0]] = p
                        paths[r, i, p.shape[0]:] = p[-1]
    finally:
        bar.close()
        env.close()
        if was_training and hasattr(actor, "train"):
            actor.train()

    origin = torch.zeros(n_tasks, n_init, 3)
    yaw = torch.zeros(n_tasks, n_init)
    for r, t in enumerate(task_ids):
        layouts = init_states(suite, t, split, n_init)[0]
        for i in range(n_init):
            o, y = s.tasks[t].frame(layouts[i])
            origin[r, i] = torch.as_tensor(np.asarray(o), dtype=torch.float32)
            yaw[r, i] = float(y)
    return EvalResult(
        suite=suite, split=split, task_ids=task_ids, task_names=[s.task_names[t] for t in task_ids],
        success=success, tokens=used, lengths=lengths, diverged=diverged, token_source=source,
        deterministic=bool(deterministic), seed=int(seed), max_steps=horizon, chunk_size=chunk,
        wall_time_s=time.perf_counter() - t0, state_paths=paths, frame_origin=origin,
        frame_yaw=yaw,
    )


def evaluate_tokens(actor, suite: str, K: int | None = None, **kwargs) -> TokenSweep:
    """Evaluates every fixed token ``k`` in ``0 .. K-1`` on the same init states.

    Args:
        actor: a token-conditioned policy (see :func:`evaluate`).
        suite (str): the suite.
        K (int or TokenBook, optional): tokens to sweep (an int, or a TokenBook-like
            object to read ``K`` from); default: the actor's ``num_tokens``.

    Keyword Args:
        **kwargs: forwarded to :func:`evaluate` (``split``, ``n_init_states``, ``tasks``,
            ``seed``, ``deterministic``, ``record_paths``, ``progress``, ``num_envs``,
            ``max_steps``); not ``tokens``.

    Returns:
        a :class:`TokenSweep`; ``.success`` is bool ``[K, n_tasks, n_init]``.

    Example:
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> actor = ExTokenActor(num_tokens=2, instruction="none", chunk_size=8, seed=0)
        >>> evaluate_tokens(actor, "spatial", tasks=[0], n_init_states=2, max_steps=8,
        ...                 progress=False).success.shape
        torch.Size([2, 1, 2])
    """
    if "tokens" in kwargs:
        raise TypeError("evaluate_tokens() sweeps every token itself: do not pass tokens=.")
    n_actor = int(_actor_attr(actor, "num_tokens", 0) or 0)
    if not _actor_attr(actor, "use_token", False) or n_actor == 0:
        raise ValueError("evaluate_tokens() needs a token-conditioned policy (use_token=True).")
    K = n_actor if K is None else _check_int("K", num_tokens_of(K))
    if K > n_actor:
        raise ValueError(f"K={K} exceeds the policy's num_tokens={n_actor}: tokens lie in "
                         f"[0, {n_actor}).")
    return TokenSweep([evaluate(actor, suite, tokens=k, **kwargs) for k in range(K)])


# ----------------------------------------------------------------------------- behaviour
def path_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """RMS distance between paths resampled to the same points: ``sqrt(mean_t |a_t - b_t|^2)``.

    Args:
        a, b: ``[..., P, 3]`` paths (e.g. :meth:`EvalResult.task_frame_paths`); the
            leading dims broadcast.

    Returns:
        ``[...]``, in the paths' unit (metres).

    Example:
        >>> a = torch.zeros(2, 4, 3); b = torch.ones(2, 4, 3)
        >>> path_distance(a, b).tolist()
        [1.7320508075688772, 1.7320508075688772]
    """
    a, b = torch.as_tensor(a, dtype=torch.float64), torch.as_tensor(b, dtype=torch.float64)
    try:
        ok = a.ndim >= 2 and b.ndim >= 2 and a.shape[-2:] == b.shape[-2:]
        ok = ok and bool(torch.broadcast_shapes(a.shape, b.shape))
    except RuntimeError:
        ok = False
    if not ok:
        raise ValueError(f"Paths must have the same shape [..., P, 3] (leading dims may "
                         f"broadcast), got {tuple(a.shape)} and {tuple(b.shape)}.")
    return ((a - b) ** 2).sum(-1).mean(-1).sqrt()


@dataclass
class Distinctness:
    """How much tokens change behaviour, against sampling noise (:func:`token_distinctness`).

    Attributes:
        between (float): mean task-frame EE-path distance between episodes with
            *different* tokens on the same init state (metres).
        within (float): mean distance between two sampled episodes with the *same* token
            on the same init state (metres): the policy's own noise.
        ratio (float): ``between / within``; above 1, tokens change behaviour more than
            resampling the actions does.
        per_task (dict): ``{task name: {"between", "within", "ratio"}}``.
        deterministic_between (float): the between-token distance of the argmax policy
            (its within-token distance is 0 by construction).
        config (dict): how it was measured.

    Example:
        >>> d = Distinctness(0.08, 0.02, 4.0, {}, 0.07, {})
        >>> d.to_dict()["ratio"]
        4.0
    """

    between: float
    within: float
    ratio: float
    per_task: dict
    deterministic_between: float
    config: dict

    def to_dict(self) -> dict:
        """JSON-ready."""
        return {"between_m": self.between, "within_m": self.within, "ratio": self.ratio,
                "deterministic_between_m": self.deterministic_between,
                "per_task": self.per_task, **self.config}


def _between_within(pa: torch.Tensor, pb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per task: mean d(a_k, b_k') over k != k' and mean d(a_k, b_k); paths [K, n, m, P, 3]."""
    K = pa.shape[0]
    d = path_distance(pa[:, None], pb[None, :])  # [K, K, n, m]
    eye = torch.eye(K, dtype=torch.bool)
    within = d[eye].mean((0, 2))  # [n]
    between = d[~eye].mean((0, 2))
    return between, within


def token_distinctness(
    actor,
    suite: str,
    K: int | None = None,
    *,
    tasks: Sequence[int | str] | None = None,
    split: str = "eval",
    n_init_states: int = 10,
    seed: int = 0,
    num_points: int = 32,
    progress: bool = True,
    num_envs: int | None = None,
    max_steps: int | None = None,
) -> Distinctness:
    """Do different tokens give different behaviour? Between- vs within-token path distance.

    For every token ``k`` the policy *samples* two episodes on each init state (action
    seeds ``seed`` and ``seed + 1``; the env is deterministic). Paths are end-effector
    positions in the task frame, resampled in time to ``num_points`` points, and compared
    by :func:`path_distance`:

    * **within**: ``d(a_k, b_k)``, two samples with the same token: sampling noise;
    * **between**: ``d(a_k, b_k')`` for ``k != k'``: noise plus the token's effect.

    Both pairs differ by the action seed, so the noise is matched and
    ``ratio = between / within > 1`` means the token changes behaviour. The argmax
    policy's between-token distance is reported too.

    Args:
        actor: a token-conditioned policy.
        suite (str): the suite.
        K (int or TokenBook, optional): tokens to compare (at least 2); default: the
            actor's ``num_tokens``.

    Keyword Args:
        tasks, split, n_init_states, num_envs, max_steps, progress: as in :func:`evaluate`
            (``n_init_states`` defaults to ``10``).
        seed (int): the first action seed. Defaults to ``0``.
        num_points (int): points per resampled path. Defaults to ``32``.

    Returns:
        a :class:`Distinctness`.

    Example:
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> actor = ExTokenActor(num_tokens=2, instruction="none", chunk_size=8, seed=0)
        >>> d = token_distinctness(actor, "spatial", tasks=[0], n_init_states=2, max_steps=16,
        ...                        progress=False)
        >>> d.within > 0
        True
    """
    K = _actor_attr(actor, "num_tokens", 0) if K is None else num_tokens_of(K)
    if not isinstance(K, int) or K < 2:
        raise ValueError(f"token_distinctness() compares tokens: it needs K >= 2, got K={K!r}.")
    kw = dict(tasks=tasks, split=split, n_init_states=n_init_states, record_paths=True,
              progress=progress, num_envs=num_envs, max_steps=max_steps)
    sweeps = [evaluate_tokens(actor, suite, K, deterministic=False, seed=seed + j, **kw)
              for j in range(2)]
    det = evaluate_tokens(actor, suite, K, deterministic=True, seed=seed, **kw)

    def frame_paths(sweep):
        return torch.stack([r.task_frame_paths(num_points) for r in sweep.results])

    pa, pb = frame_paths(sweeps[0]), frame_paths(sweeps[1])
    between, within = _between_within(pa, pb)
    pd = frame_paths(det)
    det_between, _ = _between_within(pd, pd)
    names = sweeps[0].task_names
    per_task = {
        name: {"between_m": float(between[i]), "within_m": float(within[i]),
               "ratio": float(between[i] / within[i]) if within[i] > 0 else math.inf}
        for i, name in enumerate(names)
    }
    b, w = float(between.mean()), float(within.mean())
    return Distinctness(
        between=b, within=w, ratio=b / w if w > 0 else math.inf, per_task=per_task,
        deterministic_between=float(det_between.mean()),
        config={"K": sweeps[0].K, "split": split, "n_init_states": n_init_states,
                "tasks": names, "seeds": [seed, seed + 1], "num_points": num_points,
                "frame": "task", "distance": "RMS over resampled points"},
    )
