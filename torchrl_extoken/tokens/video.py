"""Pixel-trajectory encoder: a per-frame vision model plus temporal pooling.

Any torch image module works (``[B, 3, H, W]`` float in, features out), and so does a
transformers vision model saved with ``save_pretrained`` and loaded from a *local*
folder (:meth:`VideoEncoder.from_pretrained`; the hub is never contacted).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from .encoders import NormalizedEncoder, NotFittedError, trajectory_entry
from .normalize import TaskNormalizer
from .paths import last_valid_index

__all__ = ["VideoEncoder", "POOLINGS", "module_fingerprint"]

POOLINGS = ("mean", "max", "segments", "concat")
#: ITU-R BT.601 luma weights
_LUMA = (0.299, 0.587, 0.114)


def module_fingerprint(module: nn.Module) -> str:
    """A short SHA-1 of a module's parameters and buffers (names, shapes and values).

    Two encoders built on modules with different weights get different configs, so a
    TokenBook fitted with one refuses to load for the other.

    Example:
        >>> torch.manual_seed(0); a = nn.Linear(2, 2); b = nn.Linear(2, 2)  # doctest: +ELLIPSIS
        <...>
        >>> module_fingerprint(a) == module_fingerprint(b)
        False
    """
    h = hashlib.sha1()
    for name, tensor in sorted(module.state_dict().items()):
        t = tensor.detach().cpu().contiguous()
        h.update(name.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(str(t.dtype).encode())
        # through a byte view: numpy has no bfloat16
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()[:16]


def _pool_features(out) -> torch.Tensor:
    """Turns a model output into ``[B, C]`` features."""
    if not isinstance(out, torch.Tensor):
        pooled = getattr(out, "pooler_output", None)
        if pooled is None:
            pooled = getattr(out, "last_hidden_state", None)
        if pooled is None:
            raise TypeError(
                f"Cannot read features from a model output of type {type(out).__name__}; "
                "expected a tensor or an output with pooler_output / last_hidden_state."
            )
        out = pooled
    if out.ndim == 4:  # [B, C, H, W] feature maps
        return out.mean(dim=(2, 3))
    if out.ndim == 3:  # [B, tokens, C]
        return out.mean(dim=1)
    if out.ndim == 2:
        return out
    raise ValueError(f"Model features must be 2-, 3- or 4-D, got shape {tuple(out.shape)}.")


class VideoEncoder(NormalizedEncoder):
    """Embeds pixel trajectories: a vision model per frame, then temporal pooling.

    Per trajectory, ``num_frames`` frames are taken at evenly spaced times over the
    valid steps (first and last included). Frames are converted to float in
    ``[0, 1]``, optionally to grayscale (luma, replicated to 3 channels so RGB
    backbones accept it; the paper does this for real-robot video), resized to
    ``image_size`` if given, normalised with ``image_mean`` / ``image_std``, and run
    through ``model`` in batches. The per-frame features ``[N, num_frames, C]`` are
    then pooled over time:

    * ``"mean"`` / ``"max"``: over all frames, ``[N, C]``; order-blind.
    * ``"segments"`` (default): the frames are split in ``num_segments`` consecutive
      chunks, each is averaged, and the chunk means are concatenated,
      ``[N, num_segments * C]``. It keeps coarse order, which tells "A then B" from
      "B then A", at a fraction of ``"concat"``'s size.
    * ``"concat"``: every frame's features, ``[N, num_frames * C]``.

    A video model (a transformers config with ``num_frames``, VideoMAE-style) is run
    on clips instead of frames: ``num_frames`` clips of the model's ``num_frames``
    consecutive samples each, one feature vector per clip, pooled the same way.

    Layout leaks into pixels as much as into world-frame paths.
    ``relative_to_first=True`` subtracts the first frame's features from every frame's,
    which removes what does not move; report NMI with and without it.

    Normalisation is per task (one scale over all features) with optional PCA, as in
    :class:`~torchrl_extoken.tokens.StatePathEncoder`.

    Args:
        model: a torch module mapping ``[B, 3, H, W]`` floats (or, with ``clip_len >
            1``, ``[B, clip_len, 3, H, W]``) to features: a ``[B, C]`` tensor,
            ``[B, C, H, W]`` maps (averaged), ``[B, tokens, C]`` (averaged), or a
            transformers output (``pooler_output``, else mean ``last_hidden_state``).
        num_frames: frames (or clips) sampled per trajectory.
        pooling: one of :data:`POOLINGS`.
        num_segments: chunks for ``pooling="segments"`` (``<= num_frames``).
        grayscale: convert frames to grayscale first.
        image_size: resize frames to this side length (bilinear); ``None`` keeps them.
        image_mean, image_std: per-channel normalisation after scaling to ``[0, 1]``.
        relative_to_first: subtract the first frame's features.
        per_task: normalise per task.
        pca_dim: optional number of principal components.

    Keyword Args:
        clip_len: consecutive frames per model call (1 for image models).
        batch_size: frames per forward pass.
        model_id: identity of the model in the config (default: class name and
            :func:`module_fingerprint`).
        pixel_kwarg: pass frames as this keyword (``"pixel_values"`` for transformers
            models) instead of positionally.
        image_key, mask_key, task_key: entries (defaults from docs/CONTRACTS.md).

    Example:
        >>> from tensordict import TensorDict
        >>> cnn = nn.Sequential(nn.Conv2d(3, 4, 3, stride=2), nn.ReLU(), nn.AdaptiveAvgPool2d(1),
        ...                     nn.Flatten())
        >>> td = TensorDict({
        ...     "task_id": torch.zeros(3, dtype=torch.long),
        ...     "steps": TensorDict({
        ...         "observation": {"image": torch.randint(0, 255, (3, 5, 3, 16, 16), dtype=torch.uint8)},
        ...         "mask": torch.ones(3, 5, dtype=torch.bool)}, batch_size=[3, 5])}, batch_size=[3])
        >>> enc = VideoEncoder(cnn, num_frames=4, num_segments=2).fit(td)
        >>> enc(td).shape
        torch.Size([3, 8])
    """

    _CONFIG_VERSION = 1

    def __init__(
        self,
        model: nn.Module | Callable,
        num_frames: int = 8,
        pooling: str = "segments",
        num_segments: int = 4,
        grayscale: bool = False,
        image_size: int | None = None,
        image_mean: Sequence[float] = (0.5, 0.5, 0.5),
        image_std: Sequence[float] = (0.5, 0.5, 0.5),
        relative_to_first: bool = False,
        per_task: bool = True,
        pca_dim: int | None = None,
        *,
        clip_len: int = 1,
        batch_size: int = 64,
        model_id: dict | str | None = None,
        pixel_kwarg: str | None = None,
        image_key: NestedKey = ("steps", "observation", "image"),
        mask_key: NestedKey = ("steps", "mask"),
        task_key: NestedKey = "task_id",
    ):
        if pooling not in POOLINGS:
            raise ValueError(f"Unknown pooling {pooling!r}; expected one of {POOLINGS}.")
        if int(num_frames) < 1:
            raise ValueError(f"num_frames must be >= 1, got {num_frames}.")
        if pooling == "segments" and not 1 <= int(num_segments) <= int(num_frames):
            raise ValueError(
                f"num_segments must be in [1, num_frames={num_frames}], got {num_segments}."
            )
        if relative_to_first and num_frames < 2:
            raise ValueError("relative_to_first needs num_frames >= 2.")
        if len(image_mean) != 3 or len(image_std) != 3 or min(image_std) <= 0:
            raise ValueError(
                f"image_mean and image_std need 3 channels with std > 0, got {image_mean}, {image_std}."
            )
        if int(clip_len) < 1 or int(batch_size) < 1:
            raise ValueError(f"clip_len and batch_size must be >= 1, got {clip_len}, {batch_size}.")
        self.model = model
        self.num_frames = int(num_frames)
        self.pooling = pooling
        self.num_segments = int(num_segments)
        self.grayscale = bool(grayscale)
        self.image_size = None if image_size is None else int(image_size)
        self.image_mean = tuple(float(m) for m in image_mean)
        self.image_std = tuple(float(s) for s in image_std)
        self.relative_to_first = bool(relative_to_first)
        self.per_task = bool(per_task)
        self.pca_dim = None if pca_dim is None else int(pca_dim)
        self.clip_len = int(clip_len)
        self.batch_size = int(batch_size)
        self.pixel_kwarg = pixel_kwarg
        self.image_key, self.mask_key, self.task_key = image_key, mask_key, task_key
        if model_id is None:
            model_id = {"class": f"{type(model).__module__}.{type(model).__qualname__}"}
            if isinstance(model, nn.Module):
                model_id["weights"] = module_fingerprint(model)
        self.model_id = model_id
        self._normalizer: TaskNormalizer | None = None

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, **kwargs) -> VideoEncoder:
        """Builds the encoder on a transformers vision model saved in a local folder.

        The folder is what ``model.save_pretrained(path)`` writes; nothing is fetched
        from the hub (``local_files_only=True``). A dual-tower model (CLIP, SigLIP)
        contributes its vision tower. ``image_size`` defaults to the model's; the pixel
        mean and std come from the folder's ``preprocessor_config.json`` if it has one,
        else SigLIP's 0.5 / 0.5. A config with ``num_frames`` (VideoMAE-style) makes the
        model run on clips of that many frames.

        Args:
            path: the local model folder.
            **kwargs: any :class:`VideoEncoder` argument, overriding the defaults above.

        Raises:
            FileNotFoundError: if ``path`` is not a local folder with a ``config.json``.

        Example:
            >>> from transformers import SiglipVisionConfig, SiglipVisionModel
            >>> import tempfile
            >>> cfg = SiglipVisionConfig(hidden_size=16, intermediate_size=32, num_hidden_layers=1,
            ...                          num_attention_heads=2, image_size=32, patch_size=8)
            >>> folder = tempfile.mkdtemp()
            >>> SiglipVisionModel(cfg).save_pretrained(folder)
            >>> VideoEncoder.from_pretrained(folder).image_size
            32
        """
        path = Path(path)
        if not (path / "config.json").is_file():
            raise FileNotFoundError(
                f"{str(path)!r} is not a local transformers model folder (no config.json); "
                "save the model with save_pretrained(path) first. The hub is not used."
            )
        from transformers import AutoModel

        model = AutoModel.from_pretrained(str(path), local_files_only=True)
        if hasattr(model, "vision_model") and hasattr(model, "text_model"):
            model = model.vision_model
        cfg = model.config
        cfg = getattr(cfg, "vision_config", None) or cfg
        num_frames = getattr(cfg, "num_frames", None)
        defaults = {
            "image_size": getattr(cfg, "image_size", None),
            "pixel_kwarg": "pixel_values",
            "clip_len": int(num_frames) if num_frames else 1,
            "model_id": {
                "class": f"transformers.{type(model).__name__}",
                "weights": module_fingerprint(model),
            },
        }
        if isinstance(defaults["image_size"], (list, tuple)):
            defaults["image_size"] = int(defaults["image_size"][0])
        pre = path / "preprocessor_config.json"
        if pre.is_file():
            with open(pre) as f:
                pre_cfg = json.load(f)
            for ours, theirs in (("image_mean", "image_mean"), ("image_std", "image_std")):
                if theirs in pre_cfg:
                    defaults[ours] = tuple(pre_cfg[theirs])
        defaults.update(kwargs)
        return cls(model, **defaults)

    # -- the protocol ------------------------------------------------------------------
    @property
    def config(self) -> dict:
        """Settings that define the embedding space (JSON-serialisable)."""
        return {
            "name": type(self).__name__,
            "version": self._CONFIG_VERSION,
            "model": self.model_id,
            "num_frames": self.num_frames,
            "clip_len": self.clip_len,
            "pooling": self.pooling,
            "num_segments": self.num_segments if self.pooling == "segments" else None,
            "grayscale": self.grayscale,
            "image_size": self.image_size,
            "image_mean": list(self.image_mean),
            "image_std": list(self.image_std),
            "relative_to_first": self.relative_to_first,
            "per_task": self.per_task,
            "pca_dim": self.pca_dim,
        }

    def _frames(self, td: TensorDictBase) -> torch.Tensor:
        """Sampled frames ``[N, num_frames * clip_len, 3, H, W]`` uint8."""
        images = trajectory_entry(td, self.image_key, "image")
        if images.ndim != 5 or images.shape[2] not in (1, 3):
            raise ValueError(
                f"Expected images of shape [N, T, 3, H, W] at {self.image_key!r}, got {tuple(images.shape)}."
            )
        last = last_valid_index(trajectory_entry(td, self.mask_key, "mask"))
        n_samples = self.num_frames * self.clip_len
        t = torch.linspace(0.0, 1.0, n_samples, dtype=torch.float64)[None] * last[:, None]
        idx = t.round().long()
        rows = torch.arange(images.shape[0])[:, None].expand_as(idx)
        return torch.as_tensor(images[rows, idx])

    def _prepare(self, frames: torch.Tensor) -> torch.Tensor:
        x = frames.float() / 255.0
        if x.shape[-3] == 1:
            x = x.expand(*x.shape[:-3], 3, *x.shape[-2:])
        if self.grayscale:
            luma = torch.tensor(_LUMA).view(3, 1, 1)
            x = (x * luma).sum(-3, keepdim=True).expand_as(x)
        if self.image_size is not None and x.shape[-1] != self.image_size:
            flat = x.reshape(-1, *x.shape[-3:])
            flat = nn.functional.interpolate(
                flat, size=(self.image_size, self.image_size), mode="bilinear", align_corners=False
            )
            x = flat.reshape(*x.shape[:-2], self.image_size, self.image_size)
        mean = torch.tensor(self.image_mean).view(3, 1, 1)
        std = torch.tensor(self.image_std).view(3, 1, 1)
        return (x - mean) / std

    def _device(self) -> torch.device:
        if isinstance(self.model, nn.Module):
            for p in self.model.parameters():
                return p.device
        return torch.device("cpu")

    @torch.no_grad()
    def frame_features(self, td: TensorDictBase) -> torch.Tensor:
        """Per-frame (or per-clip) features ``[N, num_frames, C]``, before pooling."""
        frames = self._frames(td)
        n = frames.shape[0]
        # one unit = one model call: a frame, or a clip of clip_len frames
        units = frames.reshape(n * self.num_frames, self.clip_len, *frames.shape[2:])
        if self.clip_len == 1:
            units = units[:, 0]
        was_training = getattr(self.model, "training", False)
        if isinstance(self.model, nn.Module):
            self.model.eval()
        device = self._device()
        feats = []
        try:
            for start in range(0, units.shape[0], self.batch_size):
                x = self._prepare(units[start : start + self.batch_size]).to(device)
                out = self.model(**{self.pixel_kwarg: x}) if self.pixel_kwarg else self.model(x)
                feats.append(_pool_features(out).float().cpu())
        finally:
            if was_training:
                self.model.train()
        feats = torch.cat(feats) if feats else torch.zeros(0, 0)
        return feats.reshape(n, self.num_frames, -1)

    def descriptors(self, td: TensorDictBase) -> torch.Tensor:
        """Temporally pooled features ``[N, F]`` (float64), before normalisation."""
        f = self.frame_features(td).double()
        if self.relative_to_first:
            f = f - f[:, :1]
        if self.pooling == "mean":
            x = f.mean(1)
        elif self.pooling == "max":
            x = f.amax(1)
        elif self.pooling == "concat":
            x = f.flatten(1)
        else:
            chunks = torch.tensor_split(f, self.num_segments, dim=1)
            x = torch.cat([c.mean(1) for c in chunks], dim=1)
        if not torch.isfinite(x).all():
            bad = torch.nonzero(~torch.isfinite(x).all(1)).flatten()
            raise ValueError(f"The model gave NaN or infinite features for trajectories {bad[:10].tolist()}.")
        return x

    def _task_ids(self, td: TensorDictBase) -> torch.Tensor:
        return trajectory_entry(td, self.task_key, "task id").reshape(-1).long()

    def fit_transform(self, td: TensorDictBase) -> torch.Tensor:
        """Fits the per-task normalisation and returns the embeddings (one model pass)."""
        x = self.descriptors(td)
        tasks = self._task_ids(td)
        self._normalizer = TaskNormalizer(
            torch.zeros(x.shape[1], dtype=torch.int64), per_task=self.per_task, pca_dim=self.pca_dim
        ).fit(x, tasks)
        return self._normalizer.transform(x, tasks)

    def fit(self, td: TensorDictBase) -> VideoEncoder:
        """Fits the per-task normalisation (and PCA). Returns ``self``."""
        self.fit_transform(td)
        return self

    def __call__(self, td: TensorDictBase) -> torch.Tensor:
        """Embeds pixel trajectories: float32 ``[N, embedding_dim]``."""
        if self._normalizer is None:
            raise NotFittedError("The encoder is not fitted: call fit(demos.td) first.")
        x = self.descriptors(td)
        if x.shape[1] != self._normalizer.in_dim:
            raise ValueError(
                f"The model gave {x.shape[1]} pooled features; the encoder was fitted with "
                f"{self._normalizer.in_dim}."
            )
        return self._normalizer.transform(x, self._task_ids(td))

    def fit_state(self) -> dict:
        """The fitted statistics as plain tensors, saved inside a TokenBook."""
        if self._normalizer is None:
            raise NotFittedError("The encoder is not fitted: nothing to export.")
        return {"in_dim": self._normalizer.in_dim, "normalizer": self._normalizer.state()}

    def load_fit_state(self, state: dict) -> VideoEncoder:
        """Restores statistics exported by :meth:`fit_state`. Returns ``self``."""
        groups = torch.zeros(int(state["in_dim"]), dtype=torch.int64)
        self._normalizer = TaskNormalizer(
            groups, per_task=self.per_task, pca_dim=self.pca_dim
        ).load_state(state["normalizer"])
        return self

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(model={self.model_id}, num_frames={self.num_frames}, "
            f"pooling={self.pooling!r}, grayscale={self.grayscale})"
        )
