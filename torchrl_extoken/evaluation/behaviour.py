"""Behaviour analytics: do tokens change *how* the arm moves, and in the token's way?

* :func:`token_distinctness` compares end-effector paths (task frame, resampled in time)
  between episodes with different tokens and between two sampled episodes with the same
  token, on the same init states; :func:`path_distance` is the distance it uses;
* :func:`token_following` asks whether an episode *executed the mode its token stands
  for*, classifying the executed mode with the token book itself.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ..envs.suite.suites import get_suite, init_states
from ..tokens import TokenBook, book_encoder, cluster_modes
from ..validation import check_one_of, num_tokens_of, policy_interface
from .results import NO_TOKEN, EvalResult, TokenSweep
from .rollout import evaluate_tokens

__all__ = ["Distinctness", "Following", "path_distance", "token_distinctness",
           "token_following", "feasible_tokens", "feasible_modes", "executed_modes"]


def path_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """RMS distance between paths resampled to the same points: ``sqrt(mean_t |a_t - b_t|^2)``.

    Args:
        a, b: ``[..., P, 3]`` paths (e.g. :meth:`~torchrl_extoken.evaluation.EvalResult.task_frame_paths`); the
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
        tasks, split, n_init_states, num_envs, max_steps, progress: as in :func:`~torchrl_extoken.evaluation.evaluate`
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
    K = policy_interface(actor).num_tokens if K is None else num_tokens_of(K)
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


@dataclass
class Following:
    """Do episodes execute the mode of their token? (:func:`token_following`)

    Attributes:
        following (float): the fraction of counted episodes whose executed mode equals
            their token's mode (``nan`` when none is counted).
        n_counted (int): episodes counted: on init states with two or more feasible
            modes (and, with ``episodes="success"``, successful ones).
        n_followed (int): counted episodes that followed their token.
        n_skipped_single_mode (int): episodes left out because their init state has a
            single feasible mode (there is nothing to follow there).
        n_skipped_infeasible (int): with ``tokens="feasible"``, episodes left out on
            multi-mode init states because their token's mode is not feasible there (no
            policy can follow it); ``0`` with ``tokens="all"``.
        per_task (dict): ``{task name: {"following", "n_counted", "n_followed"}}``.
        per_mode (dict): ``{task name: {token mode name: {executed mode name: count}}}``,
            the confusion of token mode vs executed mode over counted episodes.
        config (dict): how it was measured.

    Example:
        >>> f = Following(0.75, 4, 3, 0, {}, {}, {})
        >>> f.to_dict()["following"]
        0.75
    """

    following: float
    n_counted: int
    n_followed: int
    n_skipped_single_mode: int
    per_task: dict
    per_mode: dict
    config: dict
    n_skipped_infeasible: int = 0

    def to_dict(self) -> dict:
        """JSON-ready."""
        return {"following": self.following, "n_counted": self.n_counted,
                "n_followed": self.n_followed, "n_skipped_single_mode": self.n_skipped_single_mode,
                "n_skipped_infeasible": self.n_skipped_infeasible,
                "per_task": self.per_task, "per_mode": self.per_mode, **self.config}


def feasible_modes(suite: str, task_ids, split: str = "eval",
                   n_init_states: int = 50) -> list[torch.Tensor]:
    """The modes each init state allows, per task (the task's own geometry, no policy).

    Args:
        suite (str): the suite.
        task_ids (list of int): suite-local task ids.
        split (str): ``"eval"`` (default) or ``"train"``.
        n_init_states (int): the first init states of each task. Defaults to ``50``.

    Returns:
        one bool ``[n_init_states, n_modes]`` tensor per task, in ``task_ids`` order; column
        ``m`` is the task's mode ``m`` (:attr:`~torchrl_extoken.envs.suite.tasks.TaskFamily.modes`).

    Example:
        >>> ok = feasible_modes("spatial", [0], n_init_states=3)
        >>> ok[0].shape, bool(ok[0].any(-1).all())
        (torch.Size([3, 3]), True)
    """
    s = get_suite(suite)
    out = []
    for t in task_ids:
        layouts, variants = init_states(suite, t, split, n_init_states)
        out.append(torch.as_tensor(np.stack([s.tasks[t].feasible_modes(layouts[i], variants[i])
                                             for i in range(n_init_states)]), dtype=torch.bool))
    return out


def _tokens_feasible(feasible: torch.Tensor, token_modes: torch.Tensor) -> torch.Tensor:
    """bool ``[n_init, K]``: token ``k``'s mode is feasible from init state ``i``.

    ``feasible`` is one task's ``[n_init, n_modes]`` (:func:`feasible_modes`), ``token_modes``
    its tokens' modes (:func:`~torchrl_extoken.tokens.cluster_modes`); an empty token
    (mode ``-1``) stands for no mode, so none is feasible.
    """
    return feasible[:, token_modes.clamp(min=0)] & (token_modes >= 0)


def _executed_modes(result: EvalResult, book: TokenBook, encoder, meaning: dict) -> torch.Tensor:
    """int64 ``[n_tasks, n_init]``: each episode's nearest centroid's majority mode."""
    traj = result.trajectories()
    executed_token = book.assign(encoder(traj), traj["task_id"]).reshape(result.n_tasks, -1)
    return torch.stack([meaning[t][executed_token[row]] for row, t in enumerate(result.task_ids)])


def executed_modes(result: EvalResult, book: TokenBook, demos, *, encoder=None,
                   mode_key="mode") -> torch.Tensor:
    """The mode each episode executed, as :func:`token_following` classifies it.

    The episode's trajectory is embedded with the book's encoder, assigned to the nearest
    centroid of its task, and that cluster's majority expert mode is read
    (:func:`~torchrl_extoken.tokens.cluster_modes`). Works for episodes without a token
    (a baseline's) too. A failed episode gets the mode its partial path is nearest to.

    Args:
        result (EvalResult): rollouts recorded with ``record_paths=True``.
        book (TokenBook): the tokens whose clusters classify the paths.
        demos: the demo dataset the book was fitted on, or its ``[D]`` mode labels.

    Keyword Args:
        encoder (TrajectoryEncoder, optional): the book's encoder; default: rebuilt from
            ``book.encoder_config``.
        mode_key: the demos' ground-truth mode entry.

    Returns:
        int64 ``[n_tasks, n_init]``, indices into each task's
        :attr:`~torchrl_extoken.envs.suite.tasks.TaskFamily.modes` (``-1``: an empty cluster).

    Example:
        >>> from torchrl_extoken.envs import generate_demos
        >>> from torchrl_extoken.evaluation import evaluate
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> from torchrl_extoken.tokens import fit_tokens
        >>> ds = generate_demos("spatial", demos_per_task=6, tasks=[0], progress=False)
        >>> actor = ExTokenActor(num_tokens=2, instruction="none", chunk_size=8, seed=0)
        >>> r = evaluate(actor, "spatial", tokens=0, tasks=[0], n_init_states=2,
        ...              max_steps=16, record_paths=True, progress=False)
        >>> executed_modes(r, fit_tokens(ds, K=2, seed=0), ds).shape
        torch.Size([1, 2])
    """
    if result.state_paths is None:
        raise ValueError("executed_modes() reads the executed trajectories: evaluate with "
                         "record_paths=True.")
    missing = sorted(set(result.task_ids) - set(book.tasks))
    if missing:
        raise ValueError(f"The results cover task ids {missing} that the book does not "
                         f"(book tasks: {book.tasks}).")
    return _executed_modes(result, book, book_encoder(book, encoder),
                           cluster_modes(book, demos, mode_key=mode_key))


def feasible_tokens(book: TokenBook, demos, suite: str, task_ids, *, split: str = "eval",
                    n_init_states: int = 50, mode_key="mode") -> torch.Tensor:
    """Which tokens stand for a mode that is feasible from each init state.

    A token's mode is the majority expert mode of its cluster
    (:func:`~torchrl_extoken.tokens.cluster_modes`); feasibility is the task's own
    (:meth:`~torchrl_extoken.envs.suite.tasks.TaskFamily.feasible_modes`). A token to a blocked
    mode asks the policy for something no demo showed from such a state: this is how
    often a uniform token does that, and whether a selector avoids it.

    Args:
        book (TokenBook): the tokens.
        demos: the demo dataset the book was fitted on, or its ``[D]`` mode labels.
        suite (str): the suite.
        task_ids (list of int): the tasks, in the order of an
            :class:`~torchrl_extoken.evaluation.EvalResult`'s rows.

    Keyword Args:
        split (str): ``"eval"`` (default) or ``"train"``.
        n_init_states (int): the first init states of each task. Defaults to ``50``.
        mode_key: the demos' ground-truth mode entry.

    Returns:
        bool ``[len(task_ids), n_init_states, K]``, ``K`` the most tokens of any task
        (a task's missing or empty tokens are ``False``).

    Example:
        >>> from torchrl_extoken.envs import generate_demos
        >>> from torchrl_extoken.tokens import fit_tokens
        >>> ds = generate_demos("spatial", demos_per_task=9, tasks=[0], progress=False)
        >>> ok = feasible_tokens(fit_tokens(ds, K=3, seed=0), ds, "spatial", [0], n_init_states=4)
        >>> ok.shape, bool(ok.any(-1).all())
        (torch.Size([1, 4, 3]), True)
    """
    meaning = cluster_modes(book, demos, mode_key=mode_key)
    missing = sorted(set(int(t) for t in task_ids) - set(meaning))
    if missing:
        raise ValueError(f"Task ids {missing} are not in the book (book tasks: {book.tasks}).")
    feasible = feasible_modes(suite, task_ids, split, n_init_states)
    K = max(len(meaning[int(t)]) for t in task_ids)
    out = torch.zeros(len(task_ids), n_init_states, K, dtype=torch.bool)
    for row, t in enumerate(task_ids):
        modes = meaning[int(t)]
        out[row, :, : len(modes)] = _tokens_feasible(feasible[row], modes)
    return out


def token_following(
    results: EvalResult | TokenSweep,
    book: TokenBook,
    demos,
    *,
    encoder=None,
    episodes: str = "all",
    tokens: str = "feasible",
    mode_key="mode",
) -> Following:
    """The fraction of episodes whose executed mode is their token's mode.

    * **The token's mode**: the majority expert mode of the token's own cluster
      (:func:`~torchrl_extoken.tokens.cluster_modes`, from the demos' mode labels).
    * **The executed mode**: the episode's trajectory is embedded with the book's
      encoder (in the space the tokens were fitted in), assigned to the nearest centroid
      of its task (:meth:`~torchrl_extoken.tokens.TokenBook.assign`), and that cluster's
      majority mode is read.

    Only episodes on init states where two or more modes are feasible
    (:meth:`~torchrl_extoken.envs.suite.tasks.TaskFamily.feasible_modes`) count: with one
    feasible mode there is no choice to follow. With ``tokens="feasible"`` (default), an
    episode counts only if its token's mode is itself feasible from its init state: in
    this suite a multi-mode state leaves some mode blocked (a route task's wall leaves
    left-or-over or right-or-over, never both sides), and no policy, the expert included,
    can follow a token to a blocked mode; counting those (``tokens="all"``, the definition
    used until 2026-12-15) caps following near 2/3 on the route tasks. Two tokens of the
    same mode (``K`` above the number of modes) count as the same behaviour.

    Args:
        results (EvalResult or TokenSweep): rollouts with tokens, recorded with
            ``record_paths=True`` (a sweep counts every token's episodes).
        book (TokenBook): the tokens the policy was conditioned on.
        demos: the demo dataset the book was fitted on, or its ``[D]`` mode labels.

    Keyword Args:
        encoder (TrajectoryEncoder, optional): the encoder the book was fitted with;
            default: rebuilt from ``book.encoder_config`` (StatePathEncoder books).
        episodes (str): ``"all"`` (default) or ``"success"``: count successful episodes
            only (their executed mode is unambiguous).
        tokens (str): ``"feasible"`` (default): count episodes whose token's mode is
            feasible from their init state; ``"all"``: every token on a multi-mode state.
        mode_key: the demos' ground-truth mode entry.

    Returns:
        a :class:`Following`.

    Raises:
        ValueError: for results without recorded paths or without tokens, tasks the
            book does not cover, or an unknown ``episodes`` or ``tokens``.

    Example:
        >>> from torchrl_extoken.envs import generate_demos
        >>> from torchrl_extoken.tokens import fit_tokens
        >>> ds = generate_demos("spatial", demos_per_task=6, tasks=[0], progress=False)
        >>> book = fit_tokens(ds, K=2, seed=0)
        >>> from torchrl_extoken.evaluation import evaluate_tokens
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> actor = ExTokenActor(num_tokens=2, instruction="none", chunk_size=8, seed=0)
        >>> sweep = evaluate_tokens(actor, "spatial", 2, tasks=[0], n_init_states=2,
        ...                         max_steps=16, record_paths=True, progress=False)
        >>> f = token_following(sweep, book, ds)
        >>> 0.0 <= f.following <= 1.0 or math.isnan(f.following)
        True
    """
    check_one_of("episodes", episodes, ("all", "success"))
    check_one_of("tokens", tokens, ("feasible", "all"))
    parts = results.results if isinstance(results, TokenSweep) else [results]
    if not parts or not all(isinstance(r, EvalResult) for r in parts):
        raise TypeError(f"results must be an EvalResult or a TokenSweep, got "
                        f"{type(results).__name__}.")
    for r in parts:
        if r.state_paths is None:
            raise ValueError("token_following() reads the executed trajectories: evaluate with "
                             "record_paths=True.")
        if (r.tokens == NO_TOKEN).any():
            raise ValueError(f"The results hold episodes without a token (token_source="
                             f"{r.token_source!r}): following is defined for token-conditioned "
                             "episodes.")
    first = parts[0]
    missing = sorted(set(first.task_ids) - set(book.tasks))
    if missing:
        raise ValueError(f"The results cover task ids {missing} that the book does not "
                         f"(book tasks: {book.tasks}).")
    encoder = book_encoder(book, encoder)
    meaning = cluster_modes(book, demos, mode_key=mode_key)
    families = get_suite(first.suite).tasks
    feasible = feasible_modes(first.suite, first.task_ids, first.split, first.n_init_states)

    counted = torch.zeros(first.n_tasks, dtype=torch.long)
    followed = torch.zeros(first.n_tasks, dtype=torch.long)
    confusion: dict = {}
    n_single = n_infeasible = 0
    for r in parts:
        executed_all = _executed_modes(r, book, encoder, meaning)
        for row, t in enumerate(r.task_ids):
            token_mode = meaning[t][r.tokens[row]]
            executed = executed_all[row]
            keep = feasible[row].sum(-1) >= 2
            n_single += int((~keep).sum())
            if tokens == "feasible":
                possible = _tokens_feasible(feasible[row], meaning[t]).gather(
                    1, r.tokens[row][:, None])[:, 0]
                n_infeasible += int((keep & ~possible).sum())
                keep &= possible
            if episodes == "success":
                keep &= r.success[row]
            counted[row] += int(keep.sum())
            followed[row] += int((keep & (token_mode == executed)).sum())
            modes = families[t].modes
            table = confusion.setdefault(r.task_names[row], {})
            for a, b in zip(token_mode[keep].tolist(), executed[keep].tolist()):
                cell = table.setdefault(modes[a], {})
                cell[modes[b]] = cell.get(modes[b], 0) + 1

    def frac(a, b):
        return float(a) / float(b) if b else math.nan

    per_task = {name: {"following": frac(followed[i], counted[i]),
                       "n_counted": int(counted[i]), "n_followed": int(followed[i])}
                for i, name in enumerate(first.task_names)}
    return Following(
        following=frac(followed.sum(), counted.sum()), n_counted=int(counted.sum()),
        n_followed=int(followed.sum()), n_skipped_single_mode=n_single, per_task=per_task,
        per_mode=confusion, n_skipped_infeasible=n_infeasible,
        config={"suite": first.suite, "split": first.split, "episodes": episodes,
                "tokens": tokens,
                "n_init_states": first.n_init_states, "tasks": first.task_names,
                "executed_mode": "majority mode of the nearest centroid (book encoder)",
                "token_mode": "majority mode of the token's cluster",
                "encoder": dict(book.encoder_config)},
    )
