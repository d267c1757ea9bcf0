"""Behaviour analytics: do tokens change *how* the arm moves, beyond sampling noise?

:func:`token_distinctness` compares end-effector paths (task frame, resampled in time)
between episodes with different tokens and between two sampled episodes with the same
token, on the same init states; :func:`path_distance` is the distance it uses.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from ..validation import num_tokens_of, policy_interface
from .rollout import evaluate_tokens

__all__ = ["Distinctness", "path_distance", "token_distinctness"]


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
