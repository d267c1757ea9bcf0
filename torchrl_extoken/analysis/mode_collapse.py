"""How diverse a policy's sampled rollouts are per init state: the mode-collapse measurement.

The paper's claim is that GRPO's sampling makes a group's rollouts more and more alike.
:func:`rollout_diversity` measures it the way the ``diversity`` benchmark does: roll the
policy out *sampled* (its current rollout distribution) several times on the same init
states, with recorded paths; embed each rollout in the token book's space; then, per init
state, the mean pairwise cosine similarity of the embeddings and the entropy of the
executed expert modes (as :func:`~torchrl_extoken.evaluation.executed_modes` reads them),
averaged over
init states. The same numbers over the *successful* rollouts only say whether the policy
still succeeds in more than one way.
"""

from __future__ import annotations

import torch

from ..envs.suite.suites import get_suite
from ..evaluation import evaluate
from ..tokens import TokenBook, book_encoder, cluster_modes
from .diversity import mean_pairwise_similarity, mode_entropy

__all__ = ["rollout_diversity"]


def _successful(emb: torch.Tensor, modes: torch.Tensor, groups: torch.Tensor,
                success: torch.Tensor) -> dict:
    """Similarity and mode entropy over the successful rollouts of states with >= 2 of them."""
    ok = success.bool()
    counts = torch.bincount(groups[ok], minlength=int(groups.max()) + 1)
    keep = ok & (counts[groups] >= 2)
    if not keep.any():
        return {"similarity": None, "mode_entropy": None, "episodes": 0, "states": 0}
    return {"similarity": mean_pairwise_similarity(emb[keep], groups[keep]),
            "mode_entropy": mode_entropy(modes[keep], groups[keep]),
            "episodes": int(keep.sum()), "states": int(groups[keep].unique().numel())}


def rollout_diversity(actor, suite: str, book: TokenBook, demos, *, tokens=None,
                      split: str = "train", n_init_states: int = 4, repeats: int = 4,
                      tasks=None, seed: int = 1000, encoder=None, mode_key="mode") -> dict:
    """Within-state diversity of ``actor``'s sampled rollouts, all and successful ones.

    Rolls the policy out sampled (``deterministic=False``: its current distribution, so set
    it to the RL rollout distribution first) ``repeats`` times, with seeds ``seed``,
    ``seed + 1``, ..., on the first ``n_init_states`` init states of ``split`` per task.
    Each (task, init state) is a group of ``repeats`` rollouts.

    Args:
        actor: the policy.
        suite (str): the embedded suite.
        book (TokenBook): the tokens whose space embeds the rollouts and whose clusters
            name their modes.
        demos: the demo dataset the book was fitted on (for the clusters' modes).

    Keyword Args:
        tokens: as :func:`~torchrl_extoken.evaluation.evaluate` takes them (``None``,
            ``"uniform"``, a fixed token or a selector).
        split (str): ``"train"`` (default, the states RL trains on) or ``"eval"``.
        n_init_states (int): init states per task. Defaults to ``4``.
        repeats (int): rollouts per init state. Defaults to ``4``.
        tasks (list of int, optional): the task ids; default all.
        seed (int): the first rollout seed. Defaults to ``1000``.
        encoder (TrajectoryEncoder, optional): the book's encoder; default: rebuilt from
            ``book.encoder_config``.
        mode_key: the demos' ground-truth mode entry.

    Returns:
        a dict: ``similarity`` (mean pairwise cosine similarity, lower: more diverse) and
        ``mode_entropy`` (nats) over all rollouts; ``sampled_success``; ``episodes``;
        ``successful``: the same two over successful rollouts only (``None`` where no
        state has two), with their ``episodes`` and ``states``; ``success_per_mode``:
        ``{mode name: {"episodes", "success"}}`` by executed mode, over every task.

    Example:
        >>> from torchrl_extoken.envs import generate_demos
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> from torchrl_extoken.tokens import fit_tokens
        >>> ds = generate_demos("spatial", demos_per_task=6, tasks=[0], progress=False)
        >>> actor = ExTokenActor(instruction="none", chunk_size=8, use_token=False, seed=0)
        >>> d = rollout_diversity(actor, "spatial", fit_tokens(ds, K=2, seed=0), ds, tasks=[0],
        ...                       n_init_states=2, repeats=2)
        >>> d["episodes"], -1.0 <= d["similarity"] <= 1.0
        (4, True)
    """
    encoder = book_encoder(book, encoder)
    meaning = cluster_modes(book, demos, mode_key=mode_key)
    families = get_suite(suite).tasks
    embeddings, groups, modes, success, task_ids = [], [], [], [], []
    for r in range(int(repeats)):
        res = evaluate(actor, suite, tokens=tokens, split=split, n_init_states=n_init_states,
                       tasks=tasks, seed=seed + r, deterministic=False, record_paths=True,
                       progress=False)
        td = res.trajectories()
        emb = torch.as_tensor(encoder(td))
        task = td["task_id"].reshape(-1)
        executed = book.assign(emb, task)
        modes.append(torch.stack([meaning[int(t)][int(k)] for t, k in zip(task, executed)]))
        embeddings.append(emb)
        groups.append(task * n_init_states + td["init_id"].reshape(-1))  # one per state
        success.append(res.success.reshape(-1).float())
        task_ids.append(task)
    emb, grp, mode, ok = (torch.cat(embeddings), torch.cat(groups), torch.cat(modes),
                          torch.cat(success))
    per_mode: dict = {}
    for t, m, s in zip(torch.cat(task_ids).tolist(), mode.tolist(), ok.tolist()):
        name = families[t].modes[m] if m >= 0 else "none"
        entry = per_mode.setdefault(name, [0, 0.0])
        entry[0] += 1
        entry[1] += s
    return {"similarity": mean_pairwise_similarity(emb, grp),
            "mode_entropy": mode_entropy(mode, grp),
            "sampled_success": float(ok.mean()),
            "episodes": int(grp.numel()),
            "successful": _successful(emb, mode, grp, ok),
            "success_per_mode": {k: {"episodes": n, "success": s / n}
                                 for k, (n, s) in sorted(per_mode.items())}}
