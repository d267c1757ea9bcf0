"""The demo dataset: :class:`DemoDataset` and :func:`load_demos`.

A dataset is a memory-mapped TensorDict on disk plus a ``meta.json`` (layout in
docs/CONTRACTS.md, "Demo dataset"), loaded lazily. The embedded suite's experts
(:func:`~torchrl_extoken.envs.generate_demos`), the user's own data
(:mod:`~torchrl_extoken.envs.user_demos`) and the adapters' demo collectors all write it.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import torch
from tensordict import TensorDict

from ..manifest import MANIFEST, BadDumpError, check_manifest, read_tensordict, write_manifest

__all__ = ["DemoDataset", "load_demos", "FORMAT_VERSION"]

#: the ``meta.json`` format this library writes and reads
FORMAT_VERSION = 1


class DemoDataset:
    """Demonstrations of one benchmark: a demo TensorDict and its metadata.

    Args:
        td: the demo TensorDict, batch ``[D]`` (see docs/CONTRACTS.md).
        meta: dataset metadata (suite, task names, instructions, mode names, ...).
        path: where it lives on disk, if it was saved.

    Example:
        >>> from torchrl_extoken.envs import generate_demos
        >>> ds = generate_demos("spatial", demos_per_task=2, tasks=[0, 1], progress=False)
        >>> len(ds), ds.instruction(0)
        (4, 'pick up the red cube and place it on the plate')
    """

    def __init__(self, td: TensorDict, meta: dict, path: str | os.PathLike | None = None):
        self.td = td
        self.meta = meta
        self.path = None if path is None else Path(path)

    def __len__(self) -> int:
        return int(self.td.batch_size[0])

    @property
    def suite(self) -> str:
        """The name of the benchmark (suite) the demos come from."""
        return self.meta["suite"]

    def instruction(self, i: int) -> str:
        """The language instruction of demo ``i``."""
        return self.meta["instructions"][int(self.td["task_id"][i])]

    #: the ``"mode"`` of a demo whose behaviour mode nobody labelled (e.g. Meta-World's)
    UNKNOWN_MODE = -1

    def mode_name(self, i: int) -> str:
        """The expert mode name of demo ``i``; ``"unknown"`` for ``mode == -1``.

        Example:
            >>> from torchrl_extoken.envs import generate_demos
            >>> generate_demos("spatial", 1, tasks=[0], progress=False).mode_name(0) in (
            ...     "left", "right", "over")
            True
        """
        mode = int(self.td["mode"][i])
        if mode == self.UNKNOWN_MODE:
            return "unknown"
        return self.meta["mode_names"][int(self.td["task_id"][i])][mode]

    def task_indices(self, task_id: int) -> torch.Tensor:
        """Indices of the demos of one task."""
        return torch.nonzero(self.td["task_id"] == int(task_id)).squeeze(-1)

    def save(self, path: str | os.PathLike) -> DemoDataset:
        """Writes the dataset to ``path`` atomically (temp folder, then rename).

        ``td/`` gets a manifest (see :mod:`torchrl_extoken.manifest`). A dataset already
        at ``path`` is moved aside before the rename and removed after it, so a cut leaves
        it whole (under its ``.old`` name) rather than deleted.

        Returns the dataset re-opened from disk (memory-mapped).
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
        try:
            self.td.memmap(tmp / "td", copy_existing=True)
            write_manifest(tmp / "td", rows=len(self), what="demo dataset")
            with open(tmp / "meta.json", "w") as f:
                json.dump(self.meta, f, indent=1)
            old = None
            if path.exists():
                old = path.parent / f".{path.name}.old-{tmp.name[-8:]}"
                os.replace(path, old)
            os.replace(tmp, path)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return load_demos(path)


def load_demos(path: str | os.PathLike) -> DemoDataset:
    """Opens a dataset written by :meth:`DemoDataset.save` (memory-mapped, lazy).

    Args:
        path: the dataset folder.

    Raises:
        FileNotFoundError: if ``path`` holds no dataset.
        ValueError: if the dataset was written by an incompatible format version.
        BadDumpError: naming the file, if ``td/`` does not match its manifest (truncated,
            overwritten), holds pickled or non-tensor entries, or a tensor file whose
            size does not fit its shape. Nothing is unpickled.

    Example:
        >>> import tempfile
        >>> from torchrl_extoken.envs import generate_demos
        >>> ds = generate_demos("goal", demos_per_task=1, tasks=[0], progress=False,
        ...                     path=tempfile.mkdtemp() + "/goal")
        >>> load_demos(ds.path).meta["suite"]
        'goal'
    """
    path = Path(path)
    meta_file = path / "meta.json"
    if not meta_file.is_file() or not (path / "td").is_dir():
        raise FileNotFoundError(f"No demo dataset at {str(path)!r} (expected meta.json and td/).")
    with open(meta_file) as f:
        meta = json.load(f)
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"Demo dataset at {str(path)!r} has format_version {meta.get('format_version')!r}; "
            f"this library reads version {FORMAT_VERSION}. Regenerate it."
        )
    rows = None
    if (path / "td" / MANIFEST).is_file():
        rows = check_manifest(path / "td", what="demo dataset")["rows"]
    # a dataset written before manifests has none: it is still read without unpickling,
    # each file's size checked against its shape
    td = read_tensordict(path / "td", what="demo dataset")
    if rows is not None and td.batch_size[:1] != (rows,):
        raise BadDumpError(f"The demo dataset at {str(path)!r} holds {list(td.batch_size)} "
                           f"demos; its manifest says {rows}.")
    return DemoDataset(td, meta, path)
