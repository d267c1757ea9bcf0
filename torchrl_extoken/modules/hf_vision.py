"""A ``transformers`` vision tower (SigLIP-style) as an image encoder for small heads.

:class:`HFVisionEncoder` turns camera images into one feature vector with a pretrained
vision model, e.g. the token selector's view of the initial scene
(:class:`~torchrl_extoken.modules.TokenSelectorNet`). Like :mod:`.hf`, this module does
not import ``transformers`` at import time: :meth:`HFVisionEncoder.from_pretrained`
imports it when called (``pip install torchrl-extoken[hf]``), and the constructor takes
any already-built model.
"""

from __future__ import annotations

import contextlib
import os

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["HFVisionEncoder"]


class HFVisionEncoder(nn.Module):
    """Images ``[B, C, H, W]`` to features ``[B, hidden_size]`` through a HF vision model.

    ``uint8`` images are scaled to ``[0, 1]``, resized (bilinear) to the model's
    ``config.image_size`` and normalised with ``mean``/``std`` (SigLIP's ``0.5``/``0.5``
    by default, i.e. to ``[-1, 1]``), then passed as ``pixel_values``. The feature is the
    model's ``pooler_output`` when it has one, else the mean of ``last_hidden_state``
    over the patches.

    With ``freeze=True`` (default) the tower's parameters get ``requires_grad=False`` and
    it runs under ``torch.no_grad()``: a small head on top of fixed features is what a
    few hundred REINFORCE records can train.

    Args:
        model (nn.Module): a ``transformers`` vision model (``SiglipVisionModel``,
            ``CLIPVisionModel``, ...) with a ``config`` holding ``image_size`` and
            ``hidden_size``.

    Keyword Args:
        freeze (bool): freeze the tower. Defaults to ``True``.
        mean (float or sequence of float): per-channel normalisation mean. Defaults to
            ``0.5``.
        std (float or sequence of float): per-channel normalisation std. Defaults to ``0.5``.

    Examples:
        >>> from transformers import SiglipVisionConfig, SiglipVisionModel  # doctest: +SKIP
        >>> cfg = SiglipVisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=1,
        ...                          num_attention_heads=2, image_size=32, patch_size=8)  # doctest: +SKIP
        >>> enc = HFVisionEncoder(SiglipVisionModel(cfg))  # doctest: +SKIP
        >>> enc(torch.zeros(2, 3, 64, 64, dtype=torch.uint8)).shape  # doctest: +SKIP
        torch.Size([2, 32])
    """

    def __init__(self, model: nn.Module, *, freeze: bool = True, mean=0.5, std=0.5) -> None:
        super().__init__()
        config = getattr(model, "config", None)
        missing = [a for a in ("image_size", "hidden_size") if not hasattr(config, a)]
        if missing:
            raise TypeError(
                f"HFVisionEncoder needs a transformers vision model whose config has "
                f"image_size and hidden_size; {type(model).__name__} lacks {missing}."
            )
        self.model = model
        self.image_size = int(config.image_size)
        self.out_features = int(config.hidden_size)
        self.freeze = bool(freeze)
        if self.freeze:
            self.model.requires_grad_(False)
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32).reshape(-1, 1, 1),
                             persistent=False)
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32).reshape(-1, 1, 1),
                             persistent=False)

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, *, freeze: bool = True,
                        **kwargs) -> HFVisionEncoder:
        """Loads a vision tower from a **local** folder (``save_pretrained`` output).

        Nothing is downloaded: ``local_files_only=True``. A full SigLIP checkpoint (text
        and vision) is read through its vision part (``SiglipVisionModel`` accepts it).

        Args:
            path (path): the folder with ``config.json`` and the weights.

        Keyword Args:
            freeze (bool): see the class. Defaults to ``True``.
            **kwargs: ``mean``/``std``, see the class.

        Raises:
            ImportError: when ``transformers`` is not installed.
            FileNotFoundError: when ``path`` is not a folder.

        Example:
            >>> enc = HFVisionEncoder.from_pretrained("models/siglip-tiny")  # doctest: +SKIP
        """
        if not os.path.isdir(path):
            raise FileNotFoundError(f"No model folder at {str(path)!r} (expected a local "
                                    "save_pretrained() folder; nothing is downloaded).")
        try:
            import transformers
        except ImportError as err:  # pragma: no cover - depends on the install
            raise ImportError(
                "HFVisionEncoder.from_pretrained needs transformers: "
                "pip install 'torchrl-extoken[hf]'."
            ) from err
        config = transformers.AutoConfig.from_pretrained(path, local_files_only=True)
        if getattr(config, "model_type", "") in ("siglip", "siglip_vision_model"):
            model = transformers.SiglipVisionModel.from_pretrained(path, local_files_only=True)
        else:
            model = transformers.AutoModel.from_pretrained(path, local_files_only=True)
            model = getattr(model, "vision_model", model)
        return cls(model, freeze=freeze, **kwargs)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """Encodes ``[B, C, H, W]`` images (``uint8`` or float in ``[0, 1]``)."""
        if image.ndim != 4:
            raise ValueError(f"Expected images [B, C, H, W], got shape {tuple(image.shape)}.")
        x = image.float() / 255.0 if image.dtype == torch.uint8 else image.float()
        if tuple(x.shape[-2:]) != (self.image_size, self.image_size):
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear",
                              align_corners=False)
        x = (x - self.mean) / self.std
        dtype = next(self.model.parameters()).dtype
        with torch.no_grad() if self.freeze else contextlib.nullcontext():
            out = self.model(pixel_values=x.to(dtype))
        pooled = getattr(out, "pooler_output", None)
        if pooled is None:
            pooled = out.last_hidden_state.mean(1)
        return pooled.float()
