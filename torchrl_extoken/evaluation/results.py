"""Evaluation results: one episode per (task, init state), and sweeps over fixed tokens.

:class:`EvalResult` holds what :func:`~torchrl_extoken.evaluation.evaluate` measured;
:class:`TokenSweep` holds one result per fixed token and reads token choices (per task,
per episode, best-of-K) from them without new rollouts.

**The success metric.** An episode succeeds iff ``"success"`` is set on its final step.
The suite terminates an episode on the step its success predicate first holds, so this is
the same as "success at any time", and there is no other metric in this package.

**No eval leakage.** Anything chosen from evaluation results (e.g. the argmax-mode token)
must be chosen on ``split="train"`` results and only then evaluated on ``"eval"``:
:meth:`TokenSweep.best_token_per_task` takes the sweep to choose on explicitly.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDict

from ..envs.suite.demos import demo_steps
from ..envs.suite.layout import STATE_DIM
from ..tokens.paths import resample, to_task_frame
from ..validation import check_index, check_integer

__all__ = ["EvalResult", "TokenSweep", "token_table", "SUCCESS_METRIC", "NO_TOKEN"]

#: the one success metric reported by this package (see the module docstring)
SUCCESS_METRIC = "success_at_episode_end (== success at any time: the env terminates on success)"

#: the token recorded for an episode of a policy that takes none
NO_TOKEN = -1


@dataclass
class EvalResult:
    """Outcome of :func:`~torchrl_extoken.evaluation.evaluate`: one episode per (task, init state).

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
        token_source (str): ``"none"``, ``"uniform"``, ``"fixed"``, ``"per_task"``,
            ``"per_episode"`` or ``"selector"``.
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
        >>> from torchrl_extoken.evaluation import evaluate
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
        the arm moved.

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
    """Every fixed token evaluated on the same init states (:func:`~torchrl_extoken.evaluation.evaluate_tokens`).

    Args:
        results (list of EvalResult): ``results[k]``: every episode with token ``k``.
        token_mask (torch.Tensor, optional): bool ``[K, n_tasks]``, whether task row ``t``
            has token ``k`` (a per-task token mask's rows; the episodes of a token a task
            lacks were not run and count as failures). ``None``: every task has all K.

    Example:
        >>> from torchrl_extoken.evaluation import evaluate_tokens
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> actor = ExTokenActor(num_tokens=2, instruction="none", chunk_size=8, seed=0)
        >>> sweep = evaluate_tokens(actor, "spatial", 2, tasks=[0], n_init_states=2,
        ...                         max_steps=8, progress=False)
        >>> sweep.success.shape, sweep.best_token_per_task().tolist()
        (torch.Size([2, 1, 2]), [0])
    """

    results: list[EvalResult]
    token_mask: torch.Tensor | None = None

    def __post_init__(self):
        if not self.results:
            raise ValueError("A TokenSweep needs at least one EvalResult.")
        if self.token_mask is not None:
            want = (len(self.results), self.results[0].n_tasks)
            if tuple(self.token_mask.shape) != want or self.token_mask.dtype != torch.bool:
                raise ValueError(f"token_mask must be bool [K, n_tasks] = {list(want)}, got "
                                 f"{self.token_mask.dtype} {list(self.token_mask.shape)}.")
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
        if self.token_mask is not None:
            rates = rates.masked_fill(~self.token_mask, -1.0)  # a missing token never wins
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
        tok = token_table(tokens, self.K, first.n_tasks, first.n_init_states)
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


def token_table(tokens, k: int, n_tasks: int, n_init: int) -> torch.Tensor:
    """Expands a token choice to one token per episode ``[n_tasks, n_init]``, validated.

    Args:
        tokens: an int (every episode), an int tensor ``[n_tasks]`` (one per task) or
            ``[n_tasks, n_init]`` (one per episode).
        k (int): ``K``; every token must lie in ``[0, K)``.
        n_tasks (int): task rows.
        n_init (int): init states per task.

    Returns:
        int64 ``[n_tasks, n_init]``.

    Example:
        >>> token_table(torch.tensor([0, 2]), 3, 2, 2).tolist()
        [[0, 0], [2, 2]]
    """
    if isinstance(tokens, bool) or not isinstance(tokens, (int, torch.Tensor, np.ndarray, list, tuple)):
        raise TypeError(
            "tokens must be None, 'uniform', an int, or an int64 tensor of shape "
            f"[n_tasks] or [n_tasks, n_init_states]; got {type(tokens).__name__}."
        )
    t = check_integer(tokens, what="Exploration tokens")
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
    return check_index(t, k, what="Exploration tokens", hint=" (the policy's K)").contiguous()

