"""Thin training helpers shared by examples/ and benchmarks/."""

from .warmup import WarmupResult, chunk_dataset, load_checkpoint, save_checkpoint, warmup

__all__ = ["WarmupResult", "chunk_dataset", "load_checkpoint", "save_checkpoint", "warmup"]
