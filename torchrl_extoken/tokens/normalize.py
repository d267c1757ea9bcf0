"""Per-task normalisation of trajectory descriptors, with optional PCA.

Tokens are fitted per task, so each task's embeddings are normalised with their own
statistics: a task whose demos span 40 cm and one whose demos span 10 cm then cluster
alike. Features are split in *groups* of one physical unit (metres, gripper opening,
network activations). Every feature is centred on the task mean, and each group is
divided by one scale, its root-mean-square spread over the group's features. One scale
per group (not per feature) keeps the geometry of a path: a coordinate that barely
moves stays small instead of having its noise blown up to unit variance.

A task may also get its own feature weights after fitting
(:meth:`TaskNormalizer.set_task_weights`): ``fit_tokens(..., features="auto")`` uses
them to weight or drop whole feature blocks per task. They are part of the fitted state.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from sklearn.decomposition import PCA

__all__ = ["TaskNormalizer", "ALL_TASKS"]

#: task key of the shared statistics when normalisation is not per task
ALL_TASKS = -1
_EPS = 1e-8


class TaskNormalizer:
    """Centres and scales descriptors per task (or globally), then optionally applies PCA.

    Args:
        groups: group (unit) index of every feature, ``[F]`` non-negative ints; the
            features of one group share one scale.
        weights: optional multiplier of every feature after scaling, ``[F]`` (default
            1); a weight ``w`` makes a feature count ``w**2`` times as much in squared
            distances.
        per_task: fit one set of statistics per task id; otherwise one shared set.
        pca_dim: if set, project onto this many principal components (fitted with
            sklearn's ``PCA`` on the normalised descriptors, per task if ``per_task``).
            A task with fewer demos than ``pca_dim`` gets zero-padded components, so
            the embedding size is always ``pca_dim``.

    Example:
        >>> norm = TaskNormalizer(groups=[0, 0, 1])
        >>> x = torch.tensor([[0.0, 1.0, 5.0], [2.0, 3.0, 7.0]])
        >>> norm.fit(x, torch.tensor([0, 0])).transform(x, torch.tensor([0, 0]))
        tensor([[-1., -1., -1.],
                [ 1.,  1.,  1.]])
    """

    def __init__(
        self,
        groups: Sequence[int] | torch.Tensor,
        weights: Sequence[float] | torch.Tensor | None = None,
        *,
        per_task: bool = True,
        pca_dim: int | None = None,
    ):
        self.groups = torch.as_tensor(groups, dtype=torch.int64)
        if self.groups.ndim != 1 or self.groups.numel() == 0:
            raise ValueError(
                f"groups must be a non-empty 1-D sequence, got shape {tuple(self.groups.shape)}."
            )
        if int(self.groups.min()) < 0:
            raise ValueError(f"group indices must be >= 0, got {int(self.groups.min())}.")
        if weights is None:
            weights = torch.ones(self.groups.numel())
        self.weights = torch.as_tensor(weights, dtype=torch.float64)
        if self.weights.shape != self.groups.shape:
            raise ValueError(
                f"weights must have one entry per feature ({self.groups.numel()}), "
                f"got shape {tuple(self.weights.shape)}."
            )
        if not bool((self.weights > 0).all()):
            raise ValueError("weights must all be > 0.")
        if pca_dim is not None and int(pca_dim) < 1:
            raise ValueError(f"pca_dim must be None or >= 1, got {pca_dim}.")
        self.per_task = bool(per_task)
        self.pca_dim = None if pca_dim is None else int(pca_dim)
        self._stats: dict[int, dict[str, torch.Tensor]] = {}

    @property
    def in_dim(self) -> int:
        """Number of raw descriptor features ``F``."""
        return int(self.groups.numel())

    @property
    def out_dim(self) -> int:
        """Embedding size after normalisation (and PCA)."""
        return self.in_dim if self.pca_dim is None else self.pca_dim

    @property
    def fitted(self) -> bool:
        """Whether :meth:`fit` (or :meth:`load_state`) has run."""
        return bool(self._stats)

    @property
    def tasks(self) -> list[int]:
        """Task ids with fitted statistics (``[ALL_TASKS]`` when not per task)."""
        return sorted(self._stats)

    def _check(self, x: torch.Tensor, task_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.as_tensor(x, dtype=torch.float64)
        task_ids = torch.as_tensor(task_ids, dtype=torch.int64).reshape(-1)
        if x.ndim != 2 or x.shape[1] != self.in_dim:
            raise ValueError(
                f"Expected descriptors of shape [N, {self.in_dim}], got {tuple(x.shape)}."
            )
        if task_ids.numel() != x.shape[0]:
            raise ValueError(f"Got {task_ids.numel()} task ids for {x.shape[0]} descriptors.")
        return x, task_ids

    def fit(self, x: torch.Tensor, task_ids: torch.Tensor) -> TaskNormalizer:
        """Fits the statistics on descriptors ``x [N, F]`` of tasks ``task_ids [N]``.

        Returns:
            ``self``.
        """
        x, task_ids = self._check(x, task_ids)
        if x.shape[0] == 0:
            raise ValueError("Cannot fit the normaliser on zero descriptors.")
        keys = task_ids.unique().tolist() if self.per_task else [ALL_TASKS]
        stats = {}
        for key in keys:
            sub = x if key == ALL_TASKS else x[task_ids == key]
            mean = sub.mean(0)
            centred = sub - mean
            scale = torch.ones(self.in_dim, dtype=torch.float64)
            for g in self.groups.unique().tolist():
                cols = self.groups == g
                rms = centred[:, cols].pow(2).mean().sqrt()
                # a group that never varies within the task carries no behaviour: it
                # stays at zero after centring, whatever its scale
                scale[cols] = rms if rms > _EPS else 1.0
            entry = {"mean": mean, "scale": scale / self.weights}
            if self.pca_dim is not None:
                z = (centred / entry["scale"]).numpy()
                comps = torch.zeros(self.pca_dim, self.in_dim, dtype=torch.float64)
                # one demo, or demos that do not differ, have no principal direction:
                # they all project to zero (sklearn would divide by zero variance)
                if z.shape[0] >= 2 and np.ptp(z, axis=0).max() > 0:
                    n_comp = min(self.pca_dim, z.shape[0], z.shape[1])
                    pca = PCA(n_components=n_comp, svd_solver="full").fit(z)
                    comps[:n_comp] = torch.as_tensor(pca.components_)
                    entry["pca_mean"] = torch.as_tensor(pca.mean_)
                else:
                    entry["pca_mean"] = torch.as_tensor(z.mean(0))
                entry["pca_components"] = comps
            stats[int(key)] = entry
        self._stats = stats
        return self

    def set_task_weights(self, task: int, weights: torch.Tensor | None) -> TaskNormalizer:
        """Multiplies task ``task``'s normalised features by ``weights`` (after the scaling).

        A weight of 0 drops a feature from that task's embedding (it becomes 0); ``None``
        removes the task's weights. Only without PCA (the components mix features).

        Args:
            task (int): a fitted task id (``ALL_TASKS`` when not per task).
            weights (torch.Tensor or None): ``[F]``, finite and ``>= 0``, not all zero.

        Returns:
            ``self``.

        Raises:
            ValueError: for an unknown task, a PCA normaliser, or bad weights.

        Example:
            >>> norm = TaskNormalizer(groups=[0, 1]).fit(torch.tensor([[0., 0.], [2., 4.]]),
            ...                                         torch.tensor([0, 0]))
            >>> norm.set_task_weights(0, torch.tensor([1.0, 0.0])).transform(
            ...     torch.tensor([[2., 4.]]), torch.tensor([0])).tolist()
            [[1.0, 0.0]]
        """
        if not self.fitted:
            raise RuntimeError("The normaliser is not fitted: call fit() first (or load_state()).")
        task = int(task)
        if task not in self._stats:
            raise ValueError(f"Unknown task id {task}: the normaliser was fitted on tasks {self.tasks}.")
        if weights is None:
            self._stats[task].pop("task_weight", None)
            return self
        if self.pca_dim is not None:
            raise ValueError(f"Per-task feature weights need a normaliser without PCA (got "
                             f"pca_dim={self.pca_dim}): principal components mix the features.")
        w = torch.as_tensor(weights, dtype=torch.float64)
        if w.shape != (self.in_dim,):
            raise ValueError(f"Expected per-task weights of shape [{self.in_dim}], got {tuple(w.shape)}.")
        if not bool(torch.isfinite(w).all()) or bool((w < 0).any()) or not bool((w > 0).any()):
            raise ValueError("Per-task weights must be finite and >= 0, with at least one > 0.")
        self._stats[task]["task_weight"] = w.clone()
        return self

    def task_weights(self, task: int) -> torch.Tensor | None:
        """The per-task weights ``[F]`` of task ``task`` (:meth:`set_task_weights`), or None.

        Args:
            task (int): a task id.

        Example:
            >>> norm = TaskNormalizer(groups=[0]).fit(torch.tensor([[0.], [1.]]), torch.tensor([0, 0]))
            >>> norm.task_weights(0) is None
            True
        """
        entry = self._stats.get(int(task))
        return None if entry is None or "task_weight" not in entry else entry["task_weight"].clone()

    def transform(self, x: torch.Tensor, task_ids: torch.Tensor) -> torch.Tensor:
        """Normalises descriptors ``x [N, F]`` with their tasks' statistics.

        Returns:
            float32 ``[N, out_dim]``.

        Raises:
            RuntimeError: if the normaliser was never fitted.
            ValueError: for a task id without fitted statistics.
        """
        if not self.fitted:
            raise RuntimeError("The normaliser is not fitted: call fit() first (or load_state()).")
        x, task_ids = self._check(x, task_ids)
        out = torch.zeros(x.shape[0], self.out_dim, dtype=torch.float64)
        keys = task_ids.unique().tolist() if self.per_task else [ALL_TASKS]
        unknown = [k for k in keys if k not in self._stats]
        if unknown:
            raise ValueError(
                f"Unknown task id(s) {unknown}: the encoder was fitted on tasks {self.tasks}."
            )
        for key in keys:
            rows = torch.ones_like(task_ids, dtype=torch.bool) if key == ALL_TASKS else task_ids == key
            st = self._stats[key]
            z = (x[rows] - st["mean"]) / st["scale"]
            if self.pca_dim is not None:
                z = (z - st["pca_mean"]) @ st["pca_components"].T
            if "task_weight" in st:
                z = z * st["task_weight"]
            out[rows] = z
        return out.float()

    def state(self) -> dict:
        """The fitted statistics as plain tensors (``torch.load(weights_only=True)``-safe)."""
        return {
            "tasks": list(self._stats),
            "stats": [dict(v) for v in self._stats.values()],
        }

    def load_state(self, state: dict) -> TaskNormalizer:
        """Restores statistics from :meth:`state`.

        Raises:
            ValueError: if the statistics do not match this normaliser's dimensions.
        """
        stats = {}
        for key, entry in zip(state["tasks"], state["stats"]):
            if entry["mean"].shape != (self.in_dim,):
                raise ValueError(
                    f"Normaliser state has {entry['mean'].shape[0]} features; expected {self.in_dim}."
                )
            if ("pca_components" in entry) != (self.pca_dim is not None) or (
                self.pca_dim is not None and entry["pca_components"].shape[0] != self.pca_dim
            ):
                raise ValueError(f"Normaliser state does not match pca_dim={self.pca_dim}.")
            if "task_weight" in entry and tuple(entry["task_weight"].shape) != (self.in_dim,):
                raise ValueError(f"Normaliser state has per-task weights of shape "
                                 f"{tuple(entry['task_weight'].shape)}; expected ({self.in_dim},).")
            stats[int(key)] = {k: torch.as_tensor(v, dtype=torch.float64) for k, v in entry.items()}
        self._stats = stats
        return self
