"""Policy-input encoders of the VLA-like policy: instruction text and camera image.

Not to be confused with the trajectory encoders of :mod:`torchrl_extoken.tokens.encoders`,
which embed whole demos for clustering.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

import torch
from torch import nn

__all__ = ["HashedInstructionEmbedding", "ImageEncoder", "instruction_strings"]


def instruction_strings(value, batch: int) -> list[str]:
    """Flattens a tensordict's instruction entry into ``batch`` strings.

    A single string (``NonTensorData``) is broadcast over the batch; a
    ``NonTensorStack`` or nested list is flattened in row-major order, like the
    batch of the tensors next to it.

    Args:
        value: what ``td.get(instruction_key)`` returned: ``str``, list,
            ``NonTensorData`` or ``NonTensorStack``.
        batch (int): the number of elements of the flattened batch.

    Example:
        >>> instruction_strings("pick", 3)
        ['pick', 'pick', 'pick']
        >>> instruction_strings([["a", "b"], ["c", "d"]], 4)
        ['a', 'b', 'c', 'd']
    """
    data = value.tolist() if hasattr(value, "tolist") else value
    if isinstance(data, str):
        return [data] * batch
    flat: list[str] = []
    stack = [data]
    while stack:
        item = stack.pop()
        if isinstance(item, str):
            flat.append(item)
        elif isinstance(item, Sequence):
            stack.extend(reversed(item))
        else:
            flat.append(str(item))
    if len(flat) == 1 and batch != 1:
        flat = flat * batch
    if len(flat) != batch:
        raise ValueError(
            f"Got {len(flat)} instruction strings for a batch of {batch} elements; expected "
            "one per element or a single one to broadcast."
        )
    return flat


def _bucket(text: str, buckets: int) -> int:
    # sha1, not hash(): Python's str hash is salted per process, so a policy saved in one
    # process would read instructions differently in the next.
    return int(hashlib.sha1(text.encode("utf-8")).hexdigest(), 16) % buckets


class HashedInstructionEmbedding(nn.Module):
    """A tokenizer-free instruction embedding: hashed unigrams and bigrams, averaged.

    TorchRL's :class:`~torchrl.modules.vla.TinyVLA` hashes the *whole* instruction into one
    row of an embedding table. With a few hundred rows, two of a suite's ten instructions
    share a row with a probability of about 15 %, and then the policy cannot tell those
    tasks apart by language. Hashing every word and word pair into the table and averaging
    makes a collision of two whole instructions practically impossible, and the bigrams
    keep word order ("red on blue" differs from "blue on red").

    Args:
        embedding_dim (int): output size.

    Keyword Args:
        buckets (int): rows of the hash table. Defaults to ``1024``.

    Examples:
        >>> emb = HashedInstructionEmbedding(16)
        >>> emb(["put the red cube on the plate", "open the drawer"]).shape
        torch.Size([2, 16])
    """

    def __init__(self, embedding_dim: int, *, buckets: int = 1024) -> None:
        super().__init__()
        if buckets < 1:
            raise ValueError(f"buckets must be >= 1, got {buckets}.")
        self.buckets = int(buckets)
        self.table = nn.EmbeddingBag(self.buckets, embedding_dim, mode="mean")
        nn.init.normal_(self.table.weight, std=0.02)
        self._cache: dict[str, list[int]] = {}

    def ids(self, text: str) -> list[int]:
        """Hash-bucket ids of the unigrams and bigrams of ``text`` (cached)."""
        out = self._cache.get(text)
        if out is None:
            words = text.lower().split() or [""]
            grams = words + [f"{a} {b}" for a, b in zip(words[:-1], words[1:])]
            out = [_bucket(g, self.buckets) for g in grams]
            self._cache[text] = out
        return out

    def forward(self, texts: list[str]) -> torch.Tensor:
        """Embeds a list of strings into ``[len(texts), embedding_dim]``."""
        # a batch holds few distinct instructions: embed each once, then gather
        index: dict[str, int] = {}
        inverse = [index.setdefault(t, len(index)) for t in texts]
        uniq = list(index)
        flat, offsets = [], []
        for t in uniq:
            offsets.append(len(flat))
            flat.extend(self.ids(t))
        device = self.table.weight.device
        emb = self.table(
            torch.tensor(flat, dtype=torch.long, device=device),
            torch.tensor(offsets, dtype=torch.long, device=device),
        )
        return emb[torch.tensor(inverse, dtype=torch.long, device=device)]


class ImageEncoder(nn.Module):
    """A small CNN from a camera image to one feature vector.

    ``uint8`` images are scaled to ``[0, 1]``. Three stride-2 convolutions, then a linear
    layer on the flattened map (not global pooling: where things are in the image is the
    information a manipulation policy needs).

    Args:
        image_shape (tuple of int): ``(C, H, W)``.
        out_features (int): output size.

    Examples:
        >>> enc = ImageEncoder((3, 64, 64), 32)
        >>> enc(torch.zeros(5, 3, 64, 64, dtype=torch.uint8)).shape
        torch.Size([5, 32])
    """

    def __init__(self, image_shape: tuple[int, int, int], out_features: int) -> None:
        super().__init__()
        if len(image_shape) != 3:
            raise ValueError(f"image_shape must be (C, H, W), got {tuple(image_shape)}.")
        self.image_shape = tuple(int(s) for s in image_shape)
        c = self.image_shape[0]
        self.conv = nn.Sequential(
            nn.Conv2d(c, 16, 5, stride=2, padding=2),
            nn.ReLU(),
            nn.Conv2d(16, 32, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            n = self.conv(torch.zeros(1, *self.image_shape)).shape[-1]
        self.proj = nn.Linear(n, out_features)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """Encodes ``[B, C, H, W]`` images into ``[B, out_features]``."""
        if tuple(image.shape[-3:]) != self.image_shape:
            raise ValueError(
                f"Expected images of shape [..., {', '.join(map(str, self.image_shape))}], "
                f"got {tuple(image.shape)}."
            )
        image = image.float() / 255.0 if image.dtype == torch.uint8 else image.float()
        return self.proj(self.conv(image))
