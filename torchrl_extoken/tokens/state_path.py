"""The state-path encoder: a demo's end-effector path, gripper and objects, resampled.

Embeddings must capture *behaviour*, not *layout*: K-means on world-frame paths clusters
"where the block was" rather than "how the arm moved". :class:`StatePathEncoder`, the
default trajectory encoder, therefore expresses paths in the task frame.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from .encoders import NormalizedEncoder, NotFittedError, trajectory_entry
from .normalize import TaskNormalizer
from .paths import (
    arc_length_times,
    last_valid_index,
    resample_at,
    rotate_to_task_frame,
    time_grid,
    to_task_frame,
)

__all__ = ["StatePathEncoder", "FRAMES", "RESAMPLINGS", "STATE_FEATURES"]

FRAMES = ("task", "world")
#: resampling axes of :class:`StatePathEncoder`
RESAMPLINGS = ("time", "arc_length")
#: descriptor blocks of :class:`StatePathEncoder`
STATE_FEATURES = ("ee", "gripper", "objects")


class StatePathEncoder(NormalizedEncoder):
    """The fast default encoder: a spatio-temporal descriptor of the state trajectory.

    Per trajectory, the valid steps (``mask``) are resampled to ``num_points`` points,
    giving three blocks:

    * ``"ee"``: the end-effector path;
    * ``"gripper"``: the finger-opening signal (grasps, releases and their timing);
    * ``"objects"``: every object's path. For "which object" tasks the moved object
      *is* the mode, so object paths carry it even where the arm paths look alike.

    With ``frame="task"`` (default), paths are expressed in the task frame stored with
    each demo (``frame_origin``, ``frame_yaw``: origin at the manipulated object's start,
    x toward the goal). The end-effector path is relative to that origin; object paths
    are *displacements from their own start*, rotated into the task-frame axes, so an
    untouched object contributes zeros wherever it stands. ``frame="world"`` keeps raw
    world coordinates for both: the layout-confounded baseline, offered so NMI can be
    reported both ways.

    **Resampling axis.** ``resample="arc_length"`` (default) takes the points evenly
    spaced along the end-effector path (its cumulative length, see
    :func:`~.paths.arc_length_times`) and samples every block at those same times, so
    the descriptor depends on the route, not on how fast it was driven; pauses vanish.
    A path that does not move falls back to time resampling. ``resample="time"`` takes
    them evenly spaced in time: the timing of grasps, releases and pauses is part of the
    descriptor, and two demos of one route driven at different speeds differ.

    Normalisation (see :class:`~.normalize.TaskNormalizer`) is per task: positions
    (end-effector and objects, all in metres) share one scale, the gripper signal has
    its own, so every resampled point weighs alike within a unit. ``weights`` then
    scales whole blocks.

    Args:
        num_points: points per resampled path.
        frame: ``"task"`` or ``"world"``.
        features: which blocks to include, a subset of ``("ee", "gripper", "objects")``.
        weights: per-block multiplier (default 1 each); ``w`` makes a block count
            ``w**2`` times as much in squared distances.
        per_task: normalise (and PCA) per task; otherwise with shared statistics.
        pca_dim: optional number of principal components (sklearn ``PCA``).
        resample: ``"time"`` or ``"arc_length"`` (see above).

    Keyword Args:
        mask_key, ee_key, gripper_key, object_key: per-step entries
            (defaults from docs/CONTRACTS.md, under ``"steps"``).
        task_key: the task id entry (``[N]`` or ``[N, 1]``).
        origin_key, yaw_key: the task frame entries.

    Example:
        >>> from torchrl_extoken.envs import generate_demos
        >>> ds = generate_demos("spatial", demos_per_task=2, tasks=[0], progress=False)
        >>> enc = StatePathEncoder(num_points=16).fit(ds.td)
        >>> enc(ds.td).shape, enc.embedding_dim
        (torch.Size([2, 256]), 256)
        >>> StatePathEncoder().config["resample"], "resample" in StatePathEncoder(resample="time").config
        ('arc_length', False)
    """

    _CONFIG_VERSION = 1

    def __init__(
        self,
        num_points: int = 32,
        frame: str = "task",
        features: Sequence[str] = STATE_FEATURES,
        weights: Mapping[str, float] | None = None,
        per_task: bool = True,
        pca_dim: int | None = None,
        resample: str = "arc_length",
        *,
        mask_key: NestedKey = ("steps", "mask"),
        ee_key: NestedKey = ("steps", "ee_pos"),
        gripper_key: NestedKey = ("steps", "gripper"),
        object_key: NestedKey = ("steps", "object_pos"),
        task_key: NestedKey = "task_id",
        origin_key: NestedKey = "frame_origin",
        yaw_key: NestedKey = "frame_yaw",
    ):
        if frame not in FRAMES:
            raise ValueError(f"Unknown frame {frame!r}; expected one of {FRAMES}.")
        if resample not in RESAMPLINGS:
            raise ValueError(f"Unknown resample {resample!r}; expected one of {RESAMPLINGS}.")
        if int(num_points) < 2:
            raise ValueError(f"num_points must be >= 2, got {num_points}.")
        features = tuple(features)
        bad = [f for f in features if f not in STATE_FEATURES]
        if bad or not features or len(set(features)) != len(features):
            raise ValueError(
                f"features must be distinct names from {STATE_FEATURES}, got {features}."
            )
        weights = dict(weights or {})
        bad = [k for k in weights if k not in features]
        if bad:
            raise ValueError(f"weights for {bad} name no included feature; features are {features}.")
        if any(float(w) <= 0 for w in weights.values()):
            raise ValueError(f"weights must be > 0, got {weights}.")
        self.num_points = int(num_points)
        self.frame = frame
        # the canonical order keeps the config (and the descriptor) independent of how
        # the caller happened to list the features
        self.features = tuple(f for f in STATE_FEATURES if f in features)
        self.weights = {f: float(weights.get(f, 1.0)) for f in self.features}
        self.per_task = bool(per_task)
        self.pca_dim = None if pca_dim is None else int(pca_dim)
        self.resample = resample
        self.mask_key, self.ee_key, self.gripper_key = mask_key, ee_key, gripper_key
        self.object_key, self.task_key = object_key, task_key
        self.origin_key, self.yaw_key = origin_key, yaw_key
        self._normalizer: TaskNormalizer | None = None
        self._n_objects: int | None = None

    # -- the protocol ----------------------------------------------------------------
    @property
    def config(self) -> dict:
        """Settings that define the embedding space (JSON-serialisable).

        ``"resample"`` is left out for ``"time"``, so a config without the entry is
        ``StatePathEncoder(resample="time")``'s (:meth:`from_config` reads a missing entry
        as ``"time"``).
        """
        config = {
            "name": type(self).__name__,
            "version": self._CONFIG_VERSION,
            "num_points": self.num_points,
            "frame": self.frame,
            "features": list(self.features),
            "weights": dict(self.weights),
            "per_task": self.per_task,
            "pca_dim": self.pca_dim,
        }
        if self.resample != "time":
            config["resample"] = self.resample
        return config

    @classmethod
    def from_config(cls, config: Mapping, **keys) -> StatePathEncoder:
        """An unfitted encoder with the settings of ``config`` (e.g. ``book.encoder_config``).

        Restore its fitted statistics with ``book.check_encoder(encoder, restore=True)``.

        Args:
            config: a :attr:`config` dict.
            **keys: the keyword-only key arguments (``mask_key``, ...), which the config
                does not record.

        Raises:
            ValueError: for a config of another encoder or version.

        Example:
            >>> enc = StatePathEncoder(num_points=8, resample="arc_length")
            >>> StatePathEncoder.from_config(enc.config).config == enc.config
            True
        """
        config = dict(config)
        if config.get("name") != cls.__name__ or config.get("version") != cls._CONFIG_VERSION:
            raise ValueError(
                f"Config {config.get('name')!r} version {config.get('version')!r} is not a "
                f"{cls.__name__} config (version {cls._CONFIG_VERSION})."
            )
        return cls(
            num_points=config["num_points"], frame=config["frame"],
            features=config["features"], weights=config["weights"],
            per_task=config["per_task"], pca_dim=config["pca_dim"],
            resample=config.get("resample", "time"), **keys,
        )

    def _feature_layout(self, n_objects: int | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Unit group and weight of every descriptor feature, in descriptor order."""
        sizes = {"ee": 3, "gripper": 1, "objects": 3 * (n_objects or 0)}
        # metres share one scale; the gripper opening is another unit
        unit = {"ee": 0, "gripper": 1, "objects": 0}
        group_of, weight_of = [], []
        for f in self.features:
            n = self.num_points * sizes[f]
            group_of.append(torch.full((n,), unit[f], dtype=torch.int64))
            weight_of.append(torch.full((n,), self.weights[f], dtype=torch.float64))
        return torch.cat(group_of), torch.cat(weight_of)

    def descriptors(self, td: TensorDictBase) -> torch.Tensor:
        """Raw (un-normalised) descriptors ``[N, F]`` (float64), blocks in ``features`` order.

        Example:
            >>> from torchrl_extoken.envs import generate_demos
            >>> ds = generate_demos("spatial", demos_per_task=1, tasks=[0], progress=False)
            >>> StatePathEncoder(num_points=8).descriptors(ds.td).shape
            torch.Size([1, 128])
        """
        last = last_valid_index(trajectory_entry(td, self.mask_key, "mask"))
        times = self._times(td, last)
        blocks = []
        if "ee" in self.features:
            ee = resample_at(trajectory_entry(td, self.ee_key, "end-effector"), times)
            if self.frame == "task":
                ee = to_task_frame(ee, trajectory_entry(td, self.origin_key, "frame origin"),
                                   trajectory_entry(td, self.yaw_key, "frame yaw"))
            blocks.append(ee.flatten(1))
        if "gripper" in self.features:
            grip = resample_at(trajectory_entry(td, self.gripper_key, "gripper"), times)
            blocks.append(grip.flatten(1))
        if "objects" in self.features:
            obj = self._objects(td)
            obj = resample_at(obj, times)
            if self.frame == "task":
                # displacement from each object's own start: where an object stands is
                # layout, how it moved is behaviour
                obj = rotate_to_task_frame(obj - obj[:, :1], trajectory_entry(td, self.yaw_key, "frame yaw"))
            blocks.append(obj.flatten(1))
        x = torch.cat(blocks, dim=1)
        if not torch.isfinite(x).all():
            bad = torch.nonzero(~torch.isfinite(x).all(1)).flatten()
            raise ValueError(
                f"Trajectories {bad[:10].tolist()} hold NaN or infinite values in their "
                "valid steps; expected finite states."
            )
        return x

    def _times(self, td: TensorDictBase, last: torch.Tensor) -> torch.Tensor:
        """Fractional step indices ``[N, num_points]`` every block is sampled at."""
        if self.resample == "time":
            return time_grid(last, self.num_points)
        # the end-effector path sets the arc length (rotations and translations of the
        # task frame preserve it, so world and task frames give the same times)
        ee = torch.as_tensor(trajectory_entry(td, self.ee_key, "end-effector"))
        return arc_length_times(ee, last, self.num_points)

    def _objects(self, td: TensorDictBase) -> torch.Tensor:
        obj = trajectory_entry(td, self.object_key, "object position")
        if obj.ndim != 4 or obj.shape[-1] != 3:
            raise ValueError(
                f"Expected object paths of shape [N, T, n_objects, 3], got {tuple(obj.shape)}."
            )
        return obj

    def _n_objects_of(self, td: TensorDictBase) -> int | None:
        return int(self._objects(td).shape[-2]) if "objects" in self.features else None

    def _task_ids(self, td: TensorDictBase) -> torch.Tensor:
        return trajectory_entry(td, self.task_key, "task id").reshape(-1).long()

    def fit_transform(self, td: TensorDictBase) -> torch.Tensor:
        """Fits the per-task normalisation (and PCA) on ``td`` and returns its embeddings."""
        n_objects = self._n_objects_of(td)
        x = self.descriptors(td)
        tasks = self._task_ids(td)
        groups, weights = self._feature_layout(n_objects)
        self._normalizer = TaskNormalizer(
            groups, weights, per_task=self.per_task, pca_dim=self.pca_dim
        ).fit(x, tasks)
        self._n_objects = n_objects
        return self._normalizer.transform(x, tasks)

    def fit(self, td: TensorDictBase) -> StatePathEncoder:
        """Fits the per-task normalisation (and PCA) on the trajectories ``td``.

        Returns:
            ``self``.
        """
        self.fit_transform(td)
        return self

    def __call__(self, td: TensorDictBase) -> torch.Tensor:
        """Embeds trajectories: float32 ``[N, embedding_dim]``.

        Raises:
            RuntimeError: if the encoder is not fitted.
            ValueError: for a task id the encoder was not fitted on, or trajectories
                with another number of objects.
        """
        if self._normalizer is None:
            raise NotFittedError("The encoder is not fitted: call fit(demos.td) first.")
        n_objects = self._n_objects_of(td)
        if n_objects != self._n_objects:
            raise ValueError(
                f"Trajectories have {n_objects} objects; the encoder was fitted with "
                f"{self._n_objects}."
            )
        return self._normalizer.transform(self.descriptors(td), self._task_ids(td))

    def fit_state(self) -> dict:
        """The fitted statistics as plain tensors, saved inside a TokenBook."""
        if self._normalizer is None:
            raise NotFittedError("The encoder is not fitted: nothing to export.")
        return {"n_objects": self._n_objects, "normalizer": self._normalizer.state()}

    # -- per-task feature weights (fit_tokens(features="auto")) ------------------------
    def feature_groups(self) -> dict[str, torch.Tensor]:
        """The embedding columns of each feature block: ``{name: int64 indices}``.

        In :attr:`features` order; known once fitted (the objects block depends on the
        number of objects), and only without PCA (components mix the blocks).

        Raises:
            NotFittedError: if the encoder is not fitted.
            ValueError: with ``pca_dim`` set.

        Example:
            >>> from torchrl_extoken.envs import generate_demos
            >>> ds = generate_demos("spatial", demos_per_task=2, tasks=[0], progress=False)
            >>> groups = StatePathEncoder(num_points=8).fit(ds.td).feature_groups()
            >>> {name: cols.numel() for name, cols in groups.items()}
            {'ee': 24, 'gripper': 8, 'objects': 96}
        """
        if self._normalizer is None:
            raise NotFittedError("feature_groups() is known once the encoder is fitted: call fit() first.")
        if self.pca_dim is not None:
            raise ValueError(f"An encoder with pca_dim={self.pca_dim} mixes its feature blocks in "
                             "every component: it has no per-block columns (use pca_dim=None).")
        sizes = {"ee": 3, "gripper": 1, "objects": 3 * (self._n_objects or 0)}
        out, start = {}, 0
        for f in self.features:
            n = self.num_points * sizes[f]
            out[f] = torch.arange(start, start + n)
            start += n
        return out

    def set_task_feature_weights(self, task: int, weights: Mapping[str, float] | None
                                 ) -> StatePathEncoder:
        """Scales whole feature blocks of one task's embeddings (on top of :attr:`weights`).

        ``fit_tokens(..., features="auto")`` calls it with the weighting it chose per
        task; a weight of 0 drops the block from that task's embedding. The weights are
        fitted state: :meth:`fit_state` exports them (so a TokenBook keeps them) and
        :meth:`fit` clears them. The config, which names the embedding space's settings,
        does not change.

        Args:
            task (int): a task id the encoder was fitted on.
            weights (mapping or None): block name to a weight ``>= 0`` (missing blocks keep
                1; at least one included block must stay ``> 0``), or ``None`` to remove the
                task's weights.

        Returns:
            ``self``.

        Raises:
            ValueError: for an unknown block or task, negative weights, all-zero weights,
                or an encoder with ``pca_dim``.

        Example:
            >>> from torchrl_extoken.envs import generate_demos
            >>> ds = generate_demos("spatial", demos_per_task=2, tasks=[0], progress=False)
            >>> enc = StatePathEncoder(num_points=8).fit(ds.td)
            >>> emb = enc.set_task_feature_weights(0, {"gripper": 0.0, "objects": 0.0})(ds.td)
            >>> bool((emb[:, 24:] == 0).all()), enc.task_feature_weights(0)
            (True, {'ee': 1.0, 'gripper': 0.0, 'objects': 0.0})
        """
        groups = self.feature_groups()
        if weights is None:
            self._normalizer.set_task_weights(task, None)
            return self
        weights = dict(weights)
        bad = [k for k in weights if k not in groups]
        if bad:
            raise ValueError(f"Feature weights for {bad} name no included feature; features are "
                             f"{self.features}.")
        if any(not float(w) >= 0 for w in weights.values()):
            raise ValueError(f"Feature weights must be >= 0, got {weights}.")
        col = torch.ones(self._normalizer.in_dim, dtype=torch.float64)
        for name, cols in groups.items():
            col[cols] = float(weights.get(name, 1.0))
        if not bool((col > 0).any()):
            raise ValueError(f"Feature weights {weights} drop every block; keep at least one > 0.")
        self._normalizer.set_task_weights(task, col)
        return self

    def task_feature_weights(self, task: int) -> dict[str, float] | None:
        """The block weights set by :meth:`set_task_feature_weights` for ``task``, or None.

        Args:
            task (int): a task id.

        Example:
            >>> StatePathEncoder().task_feature_weights(0) is None  # not fitted: none set
            True
        """
        if self._normalizer is None:
            return None
        col = self._normalizer.task_weights(task)
        if col is None:
            return None
        return {name: float(col[cols[0]]) if cols.numel() else 1.0
                for name, cols in self.feature_groups().items()}

    def load_fit_state(self, state: dict) -> StatePathEncoder:
        """Restores statistics exported by :meth:`fit_state`. Returns ``self``."""
        n_objects = None if state["n_objects"] is None else int(state["n_objects"])
        groups, weights = self._feature_layout(n_objects)
        self._normalizer = TaskNormalizer(
            groups, weights, per_task=self.per_task, pca_dim=self.pca_dim
        ).load_state(state["normalizer"])
        self._n_objects = n_objects
        return self

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(num_points={self.num_points}, frame={self.frame!r}, "
            f"features={self.features}, per_task={self.per_task}, pca_dim={self.pca_dim}, "
            f"resample={self.resample!r})"
        )
