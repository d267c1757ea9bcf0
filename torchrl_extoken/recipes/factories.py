"""Factories for the ExToken pipeline: demos, tokens, actor, env, warm-up, token choice.

TorchRL's ``sota-implementations`` build every run from small ``make_*`` functions; these
are ExToken's. The flagship example, the benchmarks and the trainers call them, so the
pipeline from demos to the evaluation table is written once::

    demos = make_demos("spatial", 50, seed=0)                 # scripted multimodal experts
    book = make_book(demos, K=6, seed=0)                      # per-task K-means tokens
    run = make_warmup(demos, book, chunk_size=8, steps=2000)  # SFT, token + baseline
    sweep, best = argmax_mode_tokens(run.policies["extoken"], "spatial", book.K)
    env = make_env("spatial", 64, group_repeats=8, chunk_size=8, tokens="uniform",
                   num_tokens=book)                           # GRPO rollouts
"""

from __future__ import annotations

import functools
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, ParallelEnv, TransformedEnv
from torchrl.envs.transforms import Transform

from ..arguments import check_arguments, count, optional
from ..envs import DemoDataset, LiberoLikeEnv, env_sizes, env_spec, generate_demos
from ..evaluation import TokenSweep, evaluate_tokens
from ..modules import ExTokenActor
from ..tokens import (
    TokenBook,
    default_warmup_per_cluster,
    fallback_relabels,
    fit_tokens,
    warmup_subset,
)
from ..tokens.encoders import TrajectoryEncoder
from ..training import chunk_dataset, warmup
from ..training.device import resolve_device
from ..transforms import ExplorationTokenTransform, make_chunked_env
from ..validation import check_one_of, num_tokens_of

__all__ = [
    "make_demos",
    "make_book",
    "make_actor",
    "make_env",
    "make_warmup",
    "WarmupRun",
    "argmax_mode_tokens",
    "demo_num_tasks",
    "demo_sizes",
    "WORKER_GROUP_OFFSET",
]

#: ``group_id`` offset between the workers of a parallel :func:`make_env`: worker ``w``
#: adds ``w * WORKER_GROUP_OFFSET``, above the seed bits (40..54) of LiberoLikeEnv's ids
WORKER_GROUP_OFFSET = 1 << 55


def make_demos(
    suite: str,
    demos_per_task: int = 50,
    *,
    seed: int = 0,
    path: str | os.PathLike | None = None,
    progress: bool = True,
    **kwargs,
) -> DemoDataset:
    """Expert demos on the suite's train init states (:func:`~torchrl_extoken.envs.generate_demos`).

    Args:
        suite (str): the suite.
        demos_per_task (int): demos per task. Defaults to ``50`` (LIBERO's count).

    Keyword Args:
        seed (int): seeds the mode draws and the expert noise. Defaults to ``0``.
        path (path, optional): where the memory-mapped dataset is written; in memory
            when ``None``.
        progress (bool or str): a bar at a terminal, log lines elsewhere (``"lines"``: always,
            ``False``: none). Defaults to ``True``.
        **kwargs: forwarded to ``generate_demos`` (``tasks``, ``noise``, ``render``).

    Example:
        >>> make_demos("spatial", 2, tasks=[0], progress=False).td.batch_size
        torch.Size([2])
    """
    return generate_demos(suite, demos_per_task, seed=seed, path=path, progress=progress,
                          **kwargs)


def make_book(
    demos: DemoDataset,
    K: int = 6,
    *,
    seed: int = 0,
    encoder: TrajectoryEncoder | None = None,
    path: str | os.PathLike | None = None,
) -> TokenBook:
    """Exploration tokens: per-task K-means over the demos' trajectory embeddings.

    Args:
        demos (DemoDataset): the demos (see :func:`make_demos`).
        K (int): tokens per task. Defaults to ``6`` (the paper's).

    Keyword Args:
        seed (int): the K-means seed. Defaults to ``0``.
        encoder (TrajectoryEncoder, optional): default: the task-frame
            :class:`~torchrl_extoken.tokens.StatePathEncoder` (embeddings capture behaviour,
            not layout).
        path (path, optional): also save the book there.

    Example:
        >>> demos = make_demos("spatial", 4, tasks=[0], progress=False)
        >>> make_book(demos, K=2).num_tokens(0)
        2
    """
    book = fit_tokens(demos, encoder, K=K, seed=seed)
    if path is not None:
        book.save(path)
    return book


def make_actor(
    num_tokens=0,
    *,
    use_token: bool = True,
    chunk_size: int = 8,
    seed: int = 0,
    instruction: str = "hash",
    num_tasks: int | None = None,
    env=None,
    **net_kwargs,
) -> ExTokenActor:
    """The token-conditioned policy, or (``use_token=False``) the unconditioned baseline.

    Its state and action sizes come from ``env``'s specs when given (the embedded
    suite's 31 and 4 otherwise, or ``state_dim=`` / ``action_dim=``).

    Args:
        num_tokens (int or TokenBook): ``K``, or the book to read it from.

    Keyword Args:
        use_token (bool): read an exploration token. Defaults to ``True``.
        chunk_size (int): ``H``, env steps per decision. Defaults to ``8``.
        seed (int): seeds the initial weights. Defaults to ``0``.
        instruction (str): ``"hash"``, ``"task_id"`` or ``"none"``. Defaults to ``"hash"``.
        num_tasks (int, optional): the task table size for ``instruction="task_id"``
            (default with ``env``: its number of tasks).
        env (str, GRPOEnvSpec or EnvBase, optional): the env the policy acts in; its
            ``("observation", "state")`` and action specs give the sizes
            (:func:`~torchrl_extoken.envs.env_sizes`).
        **net_kwargs: ``decoding``, ``temperature`` and ``log_prob_level`` go to the
            actor (:class:`~torchrl_extoken.modules.ExTokenActor`), the rest to
            :class:`~torchrl_extoken.modules.ExTokenPolicyNet`.

    Example:
        >>> make_actor(3, chunk_size=4).num_tokens, make_actor(3, use_token=False).num_tokens
        (3, 0)
        >>> make_actor(3, instruction="task_id", env="spatial").net.task_embedding.num_embeddings
        10
    """
    if env is not None:
        state_dim, action_dim = env_sizes(env)
        net_kwargs = {"state_dim": state_dim, "action_dim": action_dim, **net_kwargs}
        if num_tasks is None and instruction == "task_id" and not isinstance(env, EnvBase):
            num_tasks = env_spec(env).num_tasks
    actor_kwargs = {k: net_kwargs.pop(k) for k in ("decoding", "temperature", "log_prob_level")
                    if k in net_kwargs}
    return ExTokenActor(num_tokens=num_tokens_of(num_tokens), use_token=use_token,
                        chunk_size=chunk_size, instruction=instruction, num_tasks=num_tasks,
                        seed=seed, **actor_kwargs, **net_kwargs)


def _worker_env(suite: str, num_envs: int, chunk_size: int | None, **kwargs) -> EnvBase:
    # module-level, so that ParallelEnv can pickle it for its worker processes
    env = LiberoLikeEnv(suite, num_envs, **kwargs)
    return env if chunk_size is None else make_chunked_env(env, chunk_size)


#: the rules of :func:`make_env`'s counts
MAKE_ENV_ARGUMENTS = {
    "num_envs": count(1), "group_repeats": optional(count(1)), "chunk_size": optional(count(1)),
    "num_workers": count(0), "seed": optional(count(None)),
}


def make_env(
    suite: str = "spatial",
    num_envs: int = 1,
    *,
    group_repeats: int | None = None,
    chunk_size: int | None = None,
    tokens: str | Transform | None = None,
    num_tokens=None,
    token_mask=None,
    num_workers: int = 0,
    split: str = "train",
    instruction_key: str | None = "language_instruction",
    seed: int | None = None,
    parallel_kwargs: dict | None = None,
    **env_kwargs,
) -> EnvBase:
    """The rollout env: batched LiberoLikeEnv, chunked actions, exploration tokens.

    Layers, inside out: :class:`~torchrl_extoken.envs.LiberoLikeEnv` (``num_envs``
    simulations in one process), :func:`~torchrl_extoken.transforms.make_chunked_env`
    (one decision = ``chunk_size`` env steps), optionally a
    :class:`~torchrl.envs.ParallelEnv` of ``num_workers`` such envs, and the token
    transform on the outer env, in the main process (it needs no weight sync).

    Args:
        suite (str): the suite. Defaults to ``"spatial"``.
        num_envs (int): simulations in total (split evenly over the workers).

    Keyword Args:
        group_repeats (int, optional): ``G``, rollouts per GRPO group (same init state,
            same ``group_id``).
        chunk_size (int, optional): ``H``; ``None`` leaves one action per step.
        tokens: ``None`` (no token), ``"uniform"`` (an
            :class:`~torchrl_extoken.transforms.ExplorationTokenTransform` drawing uniformly
            from ``num_tokens``, one per group when ``group_repeats`` is set, else one per
            rollout, seeded with ``seed``), or a transform to append as is.
        num_tokens (int or TokenBook, optional): ``K``, required with ``tokens="uniform"``.
        token_mask (torch.Tensor, optional): with ``tokens="uniform"``, bool
            ``[num_tasks, K]``, the tokens each task has (``book.token_mask()`` of a book
            fitted with ``K="auto"``): each rollout draws among its task's tokens only.
        num_workers (int): ``0`` (default) for one process; ``W >= 1`` steps ``W`` worker
            processes of ``num_envs / W`` simulations each (``group_id`` offset by
            :data:`WORKER_GROUP_OFFSET` per worker).
        split (str): init-state split. Defaults to ``"train"``.
        instruction_key (str, optional): where the instruction goes; ``None`` leaves the
            strings out (cheaper, for policies that read the task id).
        seed (int, optional): seeds the env (``env.set_seed``) and the token draws.
        parallel_kwargs (dict, optional): forwarded to ``ParallelEnv``; by default
            ``use_buffers=False``, whose parent blocks on pipes instead of spin-polling
            shared memory.
        **env_kwargs: forwarded to ``LiberoLikeEnv`` (``tasks``, ``init_state_mode``,
            ``max_steps``, ``from_pixels``, ...).

    Example:
        >>> env = make_env("spatial", 4, group_repeats=2, chunk_size=8, tokens="uniform",
        ...                num_tokens=6, seed=0)
        >>> td = env.reset()
        >>> env.action_spec.shape, bool(td["exploration_token"][0] == td["exploration_token"][1])
        (torch.Size([4, 8, 4]), True)
    """
    check_arguments(MAKE_ENV_ARGUMENTS, num_envs=num_envs, group_repeats=group_repeats,
                    chunk_size=chunk_size, num_workers=num_workers, seed=seed)
    kwargs = dict(group_repeats=group_repeats, split=split, instruction_key=instruction_key,
                  **env_kwargs)
    if num_workers == 0:
        env = _worker_env(suite, num_envs, chunk_size, **kwargs)
    else:
        if num_envs % num_workers:
            raise ValueError(f"num_envs={num_envs} must be a multiple of num_workers={num_workers}.")
        make = functools.partial(_worker_env, suite, num_envs // num_workers, chunk_size, **kwargs)
        offsets = [{"group_id_offset": w * WORKER_GROUP_OFFSET} for w in range(num_workers)]
        env = ParallelEnv(num_workers, make, create_env_kwargs=offsets,
                          **{"use_buffers": False, **(parallel_kwargs or {})})
    if token_mask is not None and tokens != "uniform":
        raise ValueError(f"token_mask is used with tokens='uniform' only, got tokens={tokens!r} "
                         "(give a transform its own token_mask).")
    if tokens is not None:
        if isinstance(tokens, str):
            if tokens != "uniform":
                raise ValueError(f"Unknown tokens {tokens!r}; expected None, 'uniform' or a "
                                 "Transform.")
            if num_tokens is None:
                raise ValueError("tokens='uniform' needs num_tokens (an int K or a TokenBook).")
            tokens = ExplorationTokenTransform(
                num_tokens, assignment="per_group" if group_repeats else "per_rollout",
                seed=0 if seed is None else seed, token_mask=token_mask)
        elif not isinstance(tokens, Transform):
            raise TypeError(f"tokens must be None, 'uniform' or a Transform, got "
                            f"{type(tokens).__name__}.")
        if isinstance(env, TransformedEnv):
            env.append_transform(tokens)
        else:
            env = TransformedEnv(env, tokens)
    if seed is not None:
        env.set_seed(int(seed))
    return env


@dataclass
class WarmupRun:
    """What :func:`make_warmup` built: the warmed-up policies and how.

    Attributes:
        policies (dict): ``"extoken"`` (token-conditioned) and, unless left out,
            ``"baseline"`` (``use_token=False``, the same demos), as ExTokenActor.
        histories (dict): each policy's :attr:`~torchrl_extoken.training.WarmupResult.history`.
        subset (TensorDict): the warm-up subset (:func:`~torchrl_extoken.tokens.warmup_subset`).
        data (TensorDict): the chunk samples both policies were trained on (with tokens).
        per_cluster (int): demos per token.
        seconds (dict): wall time of each policy's SFT, keyed ``"sft_<name>"``.
        results (dict): each policy's :class:`~torchrl_extoken.training.WarmupResult`
            (steps done, validation history, best step).

    Example:
        >>> run = make_warmup(demos, book, steps=100)  # doctest: +SKIP
        >>> run.policies["extoken"], run.histories["baseline"][-1]["loss_bc"]  # doctest: +SKIP
    """

    policies: dict[str, ExTokenActor]
    histories: dict[str, list[dict]]
    subset: TensorDictBase
    data: TensorDictBase
    per_cluster: int
    seconds: dict[str, float] = field(default_factory=dict)
    results: dict = field(default_factory=dict)


def make_warmup(
    demos: DemoDataset,
    book: TokenBook,
    *,
    chunk_size: int = 8,
    per_cluster: int | None = None,
    steps: int = 2000,
    batch_size: int = 128,
    lr: float = 3e-4,
    lr_schedule: str = "constant",
    seed: int = 0,
    instruction: str = "hash",
    baseline: bool = True,
    token_policy: bool = True,
    demos_used: str = "subset",
    decoding: str = "argmax",
    checkpoint_dir: str | os.PathLike | None = None,
    progress: bool = True,
    early_stopping: int | None = None,
    val_every: int = 100,
    max_val_samples: int = 2048,
    net_kwargs: dict | None = None,
    blocked_tokens: str = "none",
    device: str = "cpu",
) -> WarmupRun:
    """Token-conditioned warm-up SFT on a few demos per token, and the baseline on the same.

    The warm-up subset holds ``per_cluster`` demos per token, closest to their centroid;
    both policies train on the very same chunk samples with the same steps, seed and
    optimiser (the baseline ignores the token entry).

    Args:
        demos (DemoDataset): the demos the book was fitted on.
        book (TokenBook): the tokens.

    Keyword Args:
        chunk_size (int): ``H``. Defaults to ``8``.
        per_cluster (int, optional): demos per token; default: the suite's (2, or 6 for
            ``long``).
        steps (int): SFT steps per policy. Defaults to ``2000``.
        batch_size (int): minibatch size. Defaults to ``128``.
        lr (float): learning rate. Defaults to ``3e-4``.
        lr_schedule (str): ``"constant"`` (default) or ``"cosine"`` (decay to zero over
            ``steps``; :func:`~torchrl_extoken.training.warmup.lr_at`).
        seed (int): seeds the policies' initial weights and the minibatch order.
        instruction (str): the policies' instruction input (``"hash"``, ``"task_id"``,
            ``"none"``). Defaults to ``"hash"``.
        baseline (bool): also train the ``use_token=False`` baseline. Defaults to ``True``.
        token_policy (bool): train the token-conditioned policy. Defaults to ``True``
            (``False`` with ``baseline=True`` trains the baseline alone).
        demos_used (str): ``"subset"`` (default; the paper's ``per_cluster`` demos per
            token) or ``"all"`` (every successful demo, each with its cluster's token: a
            base SFT as strong as the demos allow, the starting point GRPO needs).
        decoding (str): the policies' deterministic action, ``"argmax"`` or ``"mean"``
            (see :class:`~torchrl_extoken.modules.BinnedChunkDistribution`).
        checkpoint_dir (path, optional): checkpoints ``warmup_<name>.pt`` there (and
            resume from them).
        progress (bool or str): bars at a terminal, log lines elsewhere (``"lines"``: always,
            ``False``: none). Defaults to ``True``.
        early_stopping (int, optional): patience, in validations, of early stopping on
            the held-out BC loss (:func:`~torchrl_extoken.training.warmup`; ``steps`` is
            then the most it trains, and the best weights are kept). Held out: with
            ``"subset"``, the book's other successful demos (not in the subset); with
            ``"all"``, every tenth demo of each task (``demo index % 10 == 9``), which is
            then left out of training. ``None`` (default) trains all ``steps``.
        val_every (int): steps between validations. Defaults to ``100``.
        device (str): where the SFT runs (``"cpu"``, ``"cuda"``, ``"cuda:N"``, ``"auto"``);
            the policies come back on the CPU, where the envs are. Defaults to ``"cpu"``.
        max_val_samples (int): held-out samples drawn (seeded) for validation. Defaults
            to ``2048``.
        net_kwargs (dict, optional): extra :class:`~torchrl_extoken.modules.ExTokenPolicyNet`
            arguments for both policies (e.g. ``{"token_input": "queries"}``).
        blocked_tokens (str): ``"none"`` (default) or ``"fallback"``: also train every
            token whose mode no demo shows from an init state on that state's demos
            (:func:`~torchrl_extoken.tokens.fallback_relabels`; needs demos generated
            with ``modes="all"``), so a token to a blocked mode does what the demos from
            there do instead of something never seen. The baseline trains on the same
            samples (the copies reweight those states for it).

    Returns:
        a :class:`WarmupRun`.

    Example:
        >>> demos = make_demos("spatial", 4, tasks=[0], progress=False)
        >>> run = make_warmup(demos, make_book(demos, K=2), per_cluster=1, steps=2,
        ...                   progress=False)
        >>> sorted(run.policies), run.subset.batch_size, len(run.histories["extoken"])
        (['baseline', 'extoken'], torch.Size([2]), 2)
    """
    check_one_of("demos_used", demos_used, ("subset", "all"))
    check_one_of("blocked_tokens", blocked_tokens, ("none", "fallback"))
    resolve_device(device)  # a device that is not there is named before any work
    per_cluster = default_warmup_per_cluster(book.suite) if per_cluster is None else per_cluster
    subset = warmup_subset(book, per_cluster)
    # "all": every demo with its cluster's token, the way the peers' RL starts from an
    # SFT on the full demo set; "subset": the paper's few demos per token only
    train_idx = subset["demo_index"] if demos_used == "subset" else book.demo_index
    val = None
    if early_stopping is not None:
        if demos_used == "subset":
            val_idx = book.demo_index[book.fitted & ~torch.isin(book.demo_index, train_idx)]
        else:
            held = book.demo_index % 10 == 9
            val_idx, train_idx = book.demo_index[held & book.fitted], book.demo_index[~held]
        if val_idx.numel() == 0:
            raise ValueError("early_stopping needs held-out demos, but every demo is trained on.")
        val = chunk_dataset(demos, chunk_size, tokens=book, demo_indices=val_idx)
        gen = torch.Generator().manual_seed(int(seed))
        val = val[torch.randperm(val.batch_size[0], generator=gen)[:int(max_val_samples)]]
    used = train_idx if (demos_used == "subset" or val is not None) else None
    data = chunk_dataset(demos, chunk_size, tokens=book, demo_indices=used)
    if blocked_tokens == "fallback":
        extra = fallback_relabels(book, demos)
        if used is not None:
            extra = extra[torch.isin(extra["demo_index"], torch.as_tensor(used))]
        parts = [data]
        for k in extra["exploration_token"].unique().tolist():
            rows = extra["demo_index"][extra["exploration_token"] == k]
            parts.append(chunk_dataset(demos, chunk_size, demo_indices=rows,
                                       tokens=torch.full((len(demos),), k, dtype=torch.int64)))
        data = torch.cat(parts)
    num_tasks = demo_num_tasks(demos) if instruction == "task_id" else None
    run = WarmupRun({}, {}, subset, data, int(per_cluster))
    if not (token_policy or baseline):
        raise ValueError("make_warmup with token_policy=False and baseline=False trains nothing.")
    wanted = [("extoken", True)] * token_policy + [("baseline", False)] * baseline
    for name, use_token in wanted:
        t0 = time.perf_counter()
        actor = make_actor(book, use_token=use_token, chunk_size=chunk_size, seed=seed,
                           instruction=instruction, num_tasks=num_tasks, decoding=decoding,
                           **{**demo_sizes(demos), **(net_kwargs or {})})
        ckpt = None if checkpoint_dir is None else Path(checkpoint_dir) / f"warmup_{name}.pt"
        result = warmup(actor, data, steps=steps, batch_size=batch_size, lr=lr,
                        lr_schedule=lr_schedule, seed=seed,
                        checkpoint=ckpt, progress=progress, val_data=val,
                        val_every=val_every, patience=early_stopping, device=device)
        actor.to("cpu")
        run.policies[name], run.histories[name] = actor, result.history
        run.results[name] = result
        run.seconds[f"sft_{name}"] = round(time.perf_counter() - t0, 1)
    return run


def demo_num_tasks(demos: DemoDataset) -> int:
    """The task-id range of a demo dataset: ``len(meta["task_names"])`` (every task of its
    env, also when the demos cover a few).

    Example:
        >>> demo_num_tasks(make_demos("spatial", 1, tasks=[0], progress=False))
        10
    """
    names = demos.meta.get("task_names")
    if not names:
        raise ValueError("The demo dataset's meta has no task_names (one name per task id of "
                         "its env): see docs/CONTRACTS.md, 'Demo dataset'.")
    return len(names)


def demo_sizes(demos: DemoDataset) -> dict:
    """``{"state_dim": S, "action_dim": A}`` of a demo dataset's steps, for the policies.

    Example:
        >>> demo_sizes(make_demos("spatial", 1, tasks=[0], progress=False))
        {'state_dim': 31, 'action_dim': 4}
    """
    steps = demos.td["steps"]
    return {"state_dim": int(steps["observation", "state"].shape[-1]),
            "action_dim": int(steps["action"].shape[-1])}


def argmax_mode_tokens(
    actor: ExTokenActor,
    suite: str,
    K=None,
    *,
    n_init_states: int = 10,
    seed: int = 0,
    progress: bool = True,
    **kwargs,
) -> tuple[TokenSweep, torch.Tensor]:
    """The argmax-mode token of each task, chosen on *train* init states.

    Every fixed token is evaluated on the first ``n_init_states`` train init states of
    each task; the token with the best success rate wins (ties: the lowest id). Nothing
    is chosen on the eval states it is then scored on.

    Args:
        actor (ExTokenActor): a token-conditioned policy.
        suite (str): the suite.
        K (int or TokenBook, optional): tokens to sweep; default: the actor's.

    Keyword Args:
        n_init_states (int): train init states per task. Defaults to ``10``.
        seed (int): the evaluation seed. Defaults to ``0``.
        progress (bool or str): bars at a terminal, log lines elsewhere (``"lines"``: always,
            ``False``: none). Defaults to ``True``.
        **kwargs: forwarded to :func:`~torchrl_extoken.evaluation.evaluate_tokens`
            (``tasks``, ``num_envs``, ``max_steps``); not ``split``.

    Returns:
        ``(sweep, best)``: the train :class:`~torchrl_extoken.evaluation.TokenSweep` and
        int64 ``[n_tasks]``.

    Example:
        >>> sweep, best = argmax_mode_tokens(make_actor(2, instruction="none"), "spatial",
        ...                                  tasks=[0], n_init_states=1, max_steps=8,
        ...                                  progress=False)
        >>> sweep.results[0].split, best.tolist()
        ('train', [0])
    """
    sweep = evaluate_tokens(actor, suite, K, split="train", n_init_states=n_init_states,
                            seed=seed, progress=progress, **kwargs)
    return sweep, sweep.best_token_per_task()
