"""The evaluation rollout: every (task, init state) pair of a split once, in batched envs.

:func:`evaluate` runs every pair exactly once, all in one natively batched
:class:`~torchrl_extoken.envs.LiberoLikeEnv` (or a few batches), with the policy's argmax
action by default; :func:`evaluate_tokens` repeats that for every fixed token. A periodic
evaluation during RL needs this module only (and the result containers it returns).

``split="eval"`` (the default) uses the eval init states, which are disjoint from the
``"train"`` states that demos and RL use.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import Transform
from torchrl.envs.utils import ExplorationType, set_exploration_type

from ..arguments import check_arguments, choice, count, flag, optional, task_list
from ..envs.spec import SPLITS, GRPOEnvSpec, env_spec
from ..envs.suite.layout import STATE_DIM
from ..envs.suite.suites import init_states
from ..progress import progress_bar
from ..transforms import ExplorationTokenTransform, make_chunked_env
from ..validation import (
    PolicyInterface,
    allowed_tokens,
    check_action_bounds,
    check_int,
    check_one_of,
    check_token_mask,
    num_tokens_of,
    policy_interface,
)
from .results import NO_TOKEN, EvalResult, TokenSweep
from .token_plan import TokenPlan, TokenTable, plan_tokens

__all__ = ["evaluate", "evaluate_tokens"]


# ----------------------------------------------------------------------------- env pieces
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


@dataclass
class _Episodes:
    """The outcome of every (task row, init) episode, filled batch by batch."""

    success: torch.Tensor
    diverged: torch.Tensor
    lengths: torch.Tensor
    tokens: torch.Tensor
    paths: torch.Tensor | None

    @classmethod
    def empty(cls, n_tasks: int, n_init: int, horizon: int, record_paths: bool) -> _Episodes:
        def zeros(dtype):
            return torch.zeros(n_tasks, n_init, dtype=dtype)

        return cls(
            success=zeros(torch.bool), diverged=zeros(torch.bool), lengths=zeros(torch.long),
            tokens=torch.full((n_tasks, n_init), NO_TOKEN, dtype=torch.long),
            paths=torch.zeros(n_tasks, n_init, horizon + 1, STATE_DIM) if record_paths else None,
        )

    def store(self, cells, ok, div, tok, log: dict) -> None:
        """Writes batch episode ``j`` into cell ``cells[j] = (row, init)``."""
        states = torch.stack(log["states"], 1) if self.paths is not None else None
        for j, (r, i) in enumerate(cells):
            self.success[r, i], self.diverged[r, i] = ok[j], div[j]
            self.lengths[r, i], self.tokens[r, i] = log["steps"][j], tok[j]
            if states is not None:
                p = states[j, : self.paths.shape[2]]
                self.paths[r, i, : p.shape[0]] = p
                self.paths[r, i, p.shape[0]:] = p[-1]


# ----------------------------------------------------------------------------- evaluate
#: the rules of :func:`evaluate`'s scalar arguments
EVALUATE_ARGUMENTS = {
    "n_init_states": count(1), "tasks": optional(task_list()), "seed": count(None),
    "deterministic": flag(), "record_paths": flag(), "progress": choice(True, False, "lines"),
    "num_envs": optional(count(1)), "max_steps": optional(count(1)),
}


def _task_ids(s: GRPOEnvSpec, tasks: Sequence[int | str] | None) -> list[int]:
    """The env's ids of ``tasks`` (ids or names), in the given order."""
    if tasks is None:
        return s.task_ids(None)
    if len(tasks) == 0:
        raise ValueError(f"tasks is empty: give task ids of {s.name!r} "
                         f"(0..{s.num_tasks - 1}) or None for all of them.")
    try:
        task_ids = s.task_ids(tasks)
    except ValueError as err:
        raise ValueError(f"tasks={list(tasks)!r}: {err}") from None
    if len(set(task_ids)) != len(task_ids):
        raise ValueError(f"tasks must be distinct, got {task_ids}.")
    return task_ids


def _check_policy(actor, s: GRPOEnvSpec, task_ids: list[int]) -> PolicyInterface:
    """The policy's declared interface, checked against the tasks it is evaluated on."""
    policy = policy_interface(actor)
    table = policy.task_table_size
    if table is not None and max(task_ids) >= table:
        raise ValueError(
            f"The policy looks tasks up in a table of num_tasks={table}, but suite "
            f"{s.name!r} task id {max(task_ids)} is evaluated: build it with num_tasks >= "
            f"{max(task_ids) + 1} (it has {s.num_tasks} tasks)."
        )
    return policy


def _make_env(s: GRPOEnvSpec, task_ids, split, n_init, n_envs, max_steps,
              policy: PolicyInterface, plan: TokenPlan, seed: int, record_paths: bool):
    """The chunked, token-assigning eval env and the recorder inside it."""
    base = s.make(n_envs, tasks=task_ids, split=split, init_state_mode="cycle",
                  n_init_states=n_init, instruction_key=policy.instruction_key,
                  max_steps=max_steps)
    check_action_bounds(policy.action_range, base.action_spec)
    recorder = _EpisodeRecorder(record_paths)
    env = make_chunked_env(TransformedEnv(base, recorder), policy.chunk_size)
    if plan.selector is not None:
        env.append_transform(ExplorationTokenTransform(
            policy.num_tokens, source="selector", seed=seed, token_key=policy.token_key,
            selector=plan.selector))
    elif plan.table is not None:
        full = torch.full((s.num_tasks, n_init), NO_TOKEN, dtype=torch.long)
        full[torch.tensor(task_ids)] = plan.table
        env.append_transform(ExplorationTokenTransform(
            policy.num_tokens, source="selector", seed=seed, token_key=policy.token_key,
            selector=TokenTable(full, plan.log_prob, policy.token_key,
                                 "exploration_token_log_prob"),
        ))
    env.set_seed(int(seed))
    return env, recorder, base.max_steps


def _run_batch(env, actor, batch, n_real: int, *, token_key, with_tokens: bool,
               max_decisions: int, chunk: int, bar) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rolls one batch of forced (task, init) pairs out until every episode has ended.

    Returns ``(success, diverged, token)``, each ``[n_envs]``.
    """
    # a short last batch is padded with wrapped-around pairs that stay frozen from the
    # start; set_reset_targets reaches the base env through the wrappers, and the check
    # below makes sure every sub-env starts where it must
    n_envs = len(batch)
    want_task = torch.tensor([p[0] for p in batch])
    want_init = torch.tensor([p[1] for p in batch])
    env.set_reset_targets(want_task, want_init)
    td = env.reset()
    got_task, got_init = td["task_id"].reshape(-1), td["init_id"].reshape(-1)
    if (got_task != want_task).any() or (got_init != want_init).any():
        raise RuntimeError(
            f"The env did not start from the forced (task, init) pairs {batch} but from "
            f"{list(zip(got_task.tolist(), got_init.tolist()))}."
        )
    done = torch.zeros(n_envs, dtype=torch.bool)
    done[n_real:] = True
    ok = torch.zeros(n_envs, dtype=torch.bool)
    div = torch.zeros(n_envs, dtype=torch.bool)
    tok = td.get(token_key).reshape(-1) if with_tokens else torch.full((n_envs,), NO_TOKEN)
    for _ in range(max_decisions):
        if done.all():
            break
        td.set("_step", ~done)
        td = env.step(actor(td))
        nxt = td.get("next")
        ended = nxt.get("done").reshape(-1) & ~done
        ok |= nxt.get("success").reshape(-1) & ended
        # "diverged" is the embedded suite's own entry (a simulation that blew up)
        diverged = nxt.get("diverged", None)
        if diverged is not None:
            div |= diverged.reshape(-1) & ended
        done |= ended
        bar.update(int(ended[:n_real].sum()))
        td = env.step_mdp(td)
    if not done.all():
        raise RuntimeError(
            f"{int((~done).sum())} episodes did not end within {max_decisions} decisions "
            f"of {chunk} steps."
        )
    return ok, div, tok


@contextlib.contextmanager
def _eval_mode(actor):
    """Puts a module policy in eval mode, and back in train mode afterwards if it was."""
    was_training = getattr(actor, "training", False)
    if hasattr(actor, "eval"):
        actor.eval()
    try:
        yield
    finally:
        if was_training and hasattr(actor, "train"):
            actor.train()


def _task_frames(s: GRPOEnvSpec, task_ids, split: str, n_init: int):
    """Each episode's task frame: origin ``[n_tasks, n_init, 3]`` and yaw ``[n_tasks, n_init]``
    (the embedded suite's; ``(None, None)`` for another env)."""
    if s.suite is None:
        return None, None
    origin = torch.zeros(len(task_ids), n_init, 3)
    yaw = torch.zeros(len(task_ids), n_init)
    for r, t in enumerate(task_ids):
        layouts = init_states(s.name, t, split, n_init)[0]
        for i in range(n_init):
            o, y = s.suite.tasks[t].frame(layouts[i])
            origin[r, i] = torch.as_tensor(np.asarray(o), dtype=torch.float32)
            yaw[r, i] = float(y)
    return origin, yaw


def evaluate(
    actor,
    suite: str | GRPOEnvSpec,
    *,
    tokens: str | int | torch.Tensor | TensorDictModuleBase | None = "uniform",
    split: str = "eval",
    n_init_states: int = 50,
    tasks: Sequence[int | str] | None = None,
    seed: int = 0,
    deterministic: bool = True,
    record_paths: bool = False,
    progress: bool = True,
    num_envs: int | None = None,
    max_steps: int | None = None,
    token_mask: torch.Tensor | None = None,
) -> EvalResult:
    """Evaluates a policy once on every (task, init state) pair of a split.

    One :class:`~torchrl_extoken.envs.LiberoLikeEnv` steps ``num_envs`` episodes together,
    wrapped in :func:`~torchrl_extoken.transforms.make_chunked_env` (one decision executes
    ``actor.chunk_size`` env steps) and an
    :class:`~torchrl_extoken.transforms.ExplorationTokenTransform`. Every pair runs exactly
    once: each batch is reset onto its pairs (:meth:`~torchrl_extoken.envs.LiberoLikeEnv.set_reset_targets`)
    and the ids the env reports are checked. A batch runs until
    every episode is done, with finished episodes frozen (TorchRL's ``"_step"`` mask), so
    they cost no simulation; a short last batch is padded with episodes frozen from the
    start.

    Success is ``"success"`` at the episode's end, which equals success at any time (the
    env terminates on success), see :data:`~torchrl_extoken.evaluation.SUCCESS_METRIC`.

    **Reproducibility.** Init states are fixed per split; ``"uniform"`` tokens are drawn
    from ``seed`` per (task, init) pair, independently of ``num_envs``. With
    ``deterministic=True`` (default; per-element argmax bins) nothing else is random.
    With ``deterministic=False`` actions are sampled from torch's generator seeded with
    ``seed`` (the global RNG state is restored afterwards); the draws then also depend on
    ``num_envs``.

    Args:
        actor: the policy, e.g. an :class:`~torchrl_extoken.modules.ExTokenActor`: a
            :class:`~torchrl_extoken.validation.TokenPolicy`, or any
            :class:`~torchrl_extoken.validation.ChunkPolicy` (a TensorDict module with
            ``chunk_size`` that writes an action chunk ``[N, chunk_size, 4]``), which is
            then run without tokens.
        suite (str or GRPOEnvSpec): an embedded suite (``"spatial"``, ``"object"``,
            ``"goal"``, ``"long"``, ``"held_out"``), or the spec of any env that meets the
            GRPO env contract (:class:`~torchrl_extoken.envs.GRPOEnvSpec`, e.g.
            :func:`~torchrl_extoken.envs.metaworld_env_spec`).

    Keyword Args:
        tokens: the exploration token of each episode:

            * ``None``: no token (the ``use_token=False`` baseline);
            * ``"uniform"``: a uniform random token in ``[0, K)`` per episode (default);
            * an ``int`` ``k``: token ``k`` for every episode;
            * an int64 tensor ``[n_tasks]``: one token per task (e.g. the argmax-mode
              token from :meth:`~torchrl_extoken.evaluation.TokenSweep.best_token_per_task`);
            * an int64 tensor ``[n_tasks, n_init_states]``: one token per episode;
            * a token selector (a TensorDict module, e.g.
              :class:`~torchrl_extoken.modules.TokenSelector`): called on each episode's
              initial observation; with ``deterministic=True`` it picks its argmax token.

        split (str): ``"eval"`` (default; disjoint from the train states) or ``"train"``.
        n_init_states (int): the first ``n`` init states of each task. Defaults to ``50``.
        tasks (sequence of int or str, optional): task ids or names; default: every task.
            Rows of the result follow this order.
        seed (int): seeds the uniform tokens and action sampling. Defaults to ``0``.
        deterministic (bool): argmax actions (``ExplorationType.DETERMINISTIC``) or
            samples (``RANDOM``). Defaults to ``True``.
        record_paths (bool): keep every state of every episode (for behaviour analysis,
            :meth:`~torchrl_extoken.evaluation.EvalResult.task_frame_paths`, :meth:`~torchrl_extoken.evaluation.EvalResult.trajectories`).
            Defaults to ``False``.
        progress (bool or str): finished episodes, as a bar or log lines
            (:func:`~torchrl_extoken.progress.progress_bar`). Defaults to ``True``.
        num_envs (int, optional): episodes stepped together; default: all pairs in one
            batch. Smaller values run several balanced batches.
        max_steps (int, optional): override the suite's episode length (tests, smoke runs).
        token_mask (torch.Tensor, optional): bool ``[num_tasks, K]``, the tokens each task
            id has (``book.token_mask()`` of a book fitted with ``K="auto"``): a uniform
            draw picks only a task's own tokens, and a given token that a task lacks is an
            error. (A selector masks its own logits.)

    Returns:
        an :class:`~torchrl_extoken.evaluation.EvalResult`.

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
    s = env_spec(suite)  # raises on an unknown suite
    check_one_of("split", split, SPLITS)
    check_arguments(EVALUATE_ARGUMENTS, n_init_states=n_init_states, tasks=tasks, seed=seed,
                    deterministic=deterministic, record_paths=record_paths, progress=progress,
                    num_envs=num_envs, max_steps=max_steps)
    n_init = int(n_init_states)
    if n_init > s.n_init_states:
        raise ValueError(
            f"n_init_states={n_init} exceeds the {s.n_init_states} fixed init states per task "
            "and split."
        )
    if record_paths and s.suite is None:
        raise ValueError(f"record_paths=True records the embedded suite's state layout; "
                         f"{s.name!r} has its own: evaluate it with record_paths=False.")
    task_ids = _task_ids(s, tasks)
    policy = _check_policy(actor, s, task_ids)
    allowed = None
    if token_mask is not None and policy.use_token:
        mask = check_token_mask(token_mask, policy.num_tokens)
        allowed = allowed_tokens(mask, torch.tensor(task_ids), what="The evaluated task ids")
    plan = plan_tokens(tokens, policy, len(task_ids), n_init, seed, allowed)

    # every (task, init) pair once, in balanced batches; sub-env j of batch b runs pair
    # b * n_envs + j
    pairs = [(r, t, i) for r, t in enumerate(task_ids) for i in range(n_init)]
    n_pairs = len(pairs)
    n_envs = n_pairs if num_envs is None else check_int("num_envs", num_envs)
    n_batches = math.ceil(n_pairs / min(n_envs, n_pairs))
    n_envs = math.ceil(n_pairs / n_batches)
    env, recorder, horizon = _make_env(s, task_ids, split, n_init, n_envs, max_steps, policy,
                                       plan, seed, record_paths)
    episodes = _Episodes.empty(len(task_ids), n_init, horizon, record_paths)
    max_decisions = math.ceil(horizon / policy.chunk_size) + 1
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    bar = progress_bar(total=n_pairs, desc=f"eval[{s.name}/{split}/{plan.source}]", progress=progress,
               leave=False)
    try:
        with (_eval_mode(actor), torch.random.fork_rng(devices=[]), torch.no_grad(),
              set_exploration_type(mode)):
            torch.manual_seed(int(seed))
            for b in range(n_batches):
                first = b * n_envs
                n_real = min(n_envs, n_pairs - first)
                batch = [pairs[(first + j) % n_pairs] for j in range(n_envs)]
                ok, div, tok = _run_batch(
                    env, actor, [(t, i) for _, t, i in batch], n_real,
                    token_key=policy.token_key,
                    with_tokens=plan.table is not None or plan.selector is not None,
                    max_decisions=max_decisions, chunk=policy.chunk_size, bar=bar,
                )
                episodes.store([(r, i) for r, _, i in batch[:n_real]], ok, div, tok,
                               recorder.log)
    finally:
        bar.close()
        env.close()

    origin, yaw = _task_frames(s, task_ids, split, n_init)
    return EvalResult(
        suite=s.name, split=split, task_ids=task_ids,
        task_names=[s.task_names[t] for t in task_ids],
        success=episodes.success, tokens=episodes.tokens, lengths=episodes.lengths,
        diverged=episodes.diverged, token_source=plan.source, deterministic=bool(deterministic),
        seed=int(seed), max_steps=horizon, chunk_size=policy.chunk_size,
        wall_time_s=time.perf_counter() - t0, state_paths=episodes.paths, frame_origin=origin,
        frame_yaw=yaw,
    )


def evaluate_tokens(actor, suite: str | GRPOEnvSpec, K: int | None = None, *,
                    token_mask: torch.Tensor | None = None, **kwargs) -> TokenSweep:
    """Evaluates every fixed token ``k`` in ``0 .. K-1`` on the same init states.

    Args:
        actor: a token-conditioned policy (see :func:`evaluate`).
        suite (str or GRPOEnvSpec): the suite, or an env's spec (see :func:`evaluate`).
        K (int or TokenBook, optional): tokens to sweep (an int, or a TokenBook-like
            object to read ``K`` from); default: the actor's ``num_tokens``.

    Keyword Args:
        token_mask (torch.Tensor, optional): bool ``[num_tasks, K]``, the tokens each task
            id has (a book fitted with ``K="auto"``): token ``k`` runs only on the tasks
            that have it; the episodes of the others are not run, count as failures and
            are marked in the sweep's ``token_mask`` (never a task's best token).
        **kwargs: forwarded to :func:`evaluate` (``split``, ``n_init_states``, ``tasks``,
            ``seed``, ``deterministic``, ``record_paths``, ``progress``, ``num_envs``,
            ``max_steps``); not ``tokens``.

    Returns:
        a :class:`~torchrl_extoken.evaluation.TokenSweep`; ``.success`` is bool ``[K, n_tasks, n_init]``.

    Example:
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> actor = ExTokenActor(num_tokens=2, instruction="none", chunk_size=8, seed=0)
        >>> evaluate_tokens(actor, "spatial", tasks=[0], n_init_states=2, max_steps=8,
        ...                 progress=False).success.shape
        torch.Size([2, 1, 2])
    """
    if "tokens" in kwargs:
        raise TypeError("evaluate_tokens() sweeps every token itself: do not pass tokens=.")
    policy = policy_interface(actor)
    if not policy.use_token:
        raise ValueError("evaluate_tokens() needs a token-conditioned policy (use_token=False).")
    n_actor = policy.num_tokens
    K = n_actor if K is None else check_int("K", num_tokens_of(K))
    if K > n_actor:
        raise ValueError(f"K={K} exceeds the policy's num_tokens={n_actor}: tokens lie in "
                         f"[0, {n_actor}).")
    if token_mask is None:
        return TokenSweep([evaluate(actor, suite, tokens=k, **kwargs) for k in range(K)])
    spec = env_spec(suite)
    task_ids = _task_ids(spec, kwargs.pop("tasks", None))
    mask = check_token_mask(token_mask, n_actor)
    rows = allowed_tokens(mask, torch.tensor(task_ids), what="The evaluated task ids")[:, :K]
    results = []
    for k in range(K):
        have = [t for t, ok in zip(task_ids, rows[:, k].tolist()) if ok]
        if len(have) == len(task_ids):
            results.append(evaluate(actor, spec, tokens=k, tasks=task_ids, **kwargs))
            continue
        part = evaluate(actor, spec, tokens=k, tasks=have, **kwargs) if have else None
        results.append(_expand_rows(part, spec, task_ids, have, k, kwargs))
    return TokenSweep(results, token_mask=rows.T.clone())


def _expand_rows(part: EvalResult | None, spec: GRPOEnvSpec, task_ids: list[int],
                 have: list[int], k: int, kwargs: dict) -> EvalResult:
    """Token ``k``'s result on every task row: the rows of ``have`` from ``part``, failures
    (not run) elsewhere."""
    split = kwargs.get("split", "eval")
    n_init = int(kwargs.get("n_init_states", 50))
    n = len(task_ids)
    index = torch.tensor([task_ids.index(t) for t in have], dtype=torch.long)

    success = torch.zeros(n, n_init, dtype=torch.bool)
    lengths = torch.zeros(n, n_init, dtype=torch.long)
    diverged = torch.zeros(n, n_init, dtype=torch.bool)
    tokens = torch.full((n, n_init), k, dtype=torch.long)
    origin, yaw = _task_frames(spec, task_ids, split, n_init)
    paths = None
    if part is not None:
        success[index], lengths[index] = part.success, part.lengths
        diverged[index], tokens[index] = part.diverged, part.tokens
        if part.state_paths is not None:
            paths = torch.zeros(n, *part.state_paths.shape[1:])
            paths[index] = part.state_paths
    return EvalResult(
        suite=spec.name, split=split, task_ids=list(task_ids),
        task_names=[spec.task_names[t] for t in task_ids], success=success, tokens=tokens,
        lengths=lengths, diverged=diverged, token_source="fixed",
        deterministic=bool(kwargs.get("deterministic", True)), seed=int(kwargs.get("seed", 0)),
        max_steps=part.max_steps if part is not None
        else int(kwargs.get("max_steps") or spec.max_steps),
        chunk_size=part.chunk_size if part is not None else 0,
        wall_time_s=0.0 if part is None else part.wall_time_s, state_paths=paths,
        frame_origin=origin, frame_yaw=yaw,
    )
