"""Dump manifests and a pickle-free reader of memory-mapped TensorDicts.

A folder of tensors the library writes (a demo dataset's ``td/``, a RECAP dataset dump)
carries a ``manifest.json``: every file's size and SHA-256, and every tensor's shape and
dtype. :func:`check_manifest` refuses a folder that does not match it, naming the file, so
a truncated or overwritten memory map is refused when it is opened, not found later as a
NaN loss. :func:`read_tensordict` opens such a folder without unpickling anything.

**Why not** ``TensorDict.load_memmap``: it unpickles a non-tensor entry's
``other.pickle`` (with a warning, unless ``allow_pickle=False``) and imports the module
a ``meta.json`` names for a tensorclass. The folders here hold plain tensors only, so the
reader accepts exactly that: a plain ``TensorDict`` per folder and tensor leaves, each
opened with ``MemoryMappedTensor.from_filename`` after its size is checked.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path

import torch
from tensordict import MemoryMappedTensor, TensorDict

__all__ = ["MANIFEST", "BadDumpError", "write_manifest", "check_manifest", "read_tensordict"]

#: the manifest's file name, in the folder it describes
MANIFEST = "manifest.json"
_MANIFEST_VERSION = 1
_TD_META = "meta.json"
_TD_TYPE = "<class 'tensordict._td.TensorDict'>"
_SAFE_KEY = re.compile(r"^[A-Za-z0-9_\-]+$")
_PICKLE_SUFFIXES = (".pickle", ".pkl")


class BadDumpError(ValueError):
    """A file or folder the library reads does not hold what it should (the message names it).

    Example:
        >>> raise BadDumpError("'x/a.memmap' is 12 bytes, expected 48.")
        Traceback (most recent call last):
        ...
        torchrl_extoken.manifest.BadDumpError: 'x/a.memmap' is 12 bytes, expected 48.
    """


def _sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _files(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*")
                  if p.is_file() and p.name != MANIFEST)


def write_manifest(folder: str | os.PathLike, *, rows: int, what: str) -> Path:
    """Writes ``folder/manifest.json``: each file's bytes and SHA-256, each tensor's layout.

    Call it on a finished folder, before it is renamed into place.

    Args:
        folder: the folder (a memory-mapped TensorDict, possibly with other files).

    Keyword Args:
        rows (int): the row count the folder holds.
        what (str): what the folder is (e.g. ``"RECAP dataset"``), stored for the messages.

    Example:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> _ = TensorDict({"a": torch.zeros(3)}, [3]).memmap(d)
        >>> _ = write_manifest(d, rows=3, what="test")
        >>> check_manifest(d, what="test")["rows"]
        3
    """
    folder = Path(folder)
    tensors = {}
    for meta_file in sorted(folder.rglob(_TD_META)):
        meta = json.loads(meta_file.read_text())
        prefix = meta_file.parent.relative_to(folder)
        for key, entry in meta.items():
            if isinstance(entry, dict) and "dtype" in entry:
                tensors[str(prefix / f"{key}.memmap")] = {"shape": entry["shape"],
                                                          "dtype": entry["dtype"]}
    manifest = {
        "manifest_version": _MANIFEST_VERSION, "what": what, "rows": int(rows),
        "files": {name: {"bytes": (folder / name).stat().st_size,
                         "sha256": _sha256(folder / name)} for name in _files(folder)},
        "tensors": tensors,
    }
    path = folder / MANIFEST
    path.write_text(json.dumps(manifest, indent=1))
    return path


def check_manifest(folder: str | os.PathLike, *, what: str) -> dict:
    """Checks ``folder`` against its manifest; returns the manifest.

    Args:
        folder: a folder written with a :func:`write_manifest`.

    Keyword Args:
        what (str): what the folder should be, for the messages.

    Raises:
        BadDumpError: naming the file, if the manifest is missing or unreadable, or a file
            is missing, added, of another size or another checksum.

    Example:
        >>> check_manifest("out/dataset-0001", what="RECAP dataset")  # doctest: +SKIP
    """
    folder = Path(folder)
    path = folder / MANIFEST
    if not path.is_file():
        raise BadDumpError(f"The {what} at {str(folder)!r} has no {MANIFEST}: it was not "
                           "written by this library's current format; refusing to read it.")
    try:
        manifest = json.loads(path.read_text())
        files, rows = manifest["files"], int(manifest["rows"])
        version = manifest["manifest_version"]
    except (ValueError, KeyError, TypeError) as err:
        raise BadDumpError(f"{str(path)!r} is not a readable {what} manifest: "
                           f"{type(err).__name__}: {err}") from err
    if version != _MANIFEST_VERSION or not isinstance(files, dict) or rows < 0:
        raise BadDumpError(f"{str(path)!r} has manifest_version {version!r}; this library "
                           f"reads version {_MANIFEST_VERSION}.")
    present = set(_files(folder))
    extra = sorted(present - set(files))
    if extra:
        raise BadDumpError(f"The {what} at {str(folder)!r} holds files its manifest does not "
                           f"list: {extra}.")
    for name, entry in files.items():
        file = folder / name
        if not isinstance(entry, dict) or not isinstance(entry.get("bytes"), int) or not \
                isinstance(entry.get("sha256"), str):
            raise BadDumpError(f"{str(path)!r} lists {name!r} as {entry!r}; expected "
                               "{'bytes': int, 'sha256': str}.")
        if name not in present:
            raise BadDumpError(f"The {what} file {str(file)!r} is missing.")
        size = file.stat().st_size
        if size != entry["bytes"]:
            raise BadDumpError(f"The {what} file {str(file)!r} is {size} bytes; its manifest "
                               f"says {entry['bytes']} (truncated or replaced?).")
        if _sha256(file) != entry["sha256"]:
            raise BadDumpError(f"The {what} file {str(file)!r} does not match its manifest's "
                               "checksum (overwritten or corrupt?).")
    return manifest


def _dtype(name, file: Path, what: str) -> torch.dtype:
    dtype = getattr(torch, str(name).removeprefix("torch."), None)
    if not isinstance(dtype, torch.dtype):
        raise BadDumpError(f"The {what} entry {str(file)!r} has dtype {name!r}, not a torch dtype.")
    return dtype


def _leaf(folder: Path, key: str, entry: dict, what: str) -> torch.Tensor:
    file = folder / f"{key}.memmap"
    if entry.get("is_nested", False):
        raise BadDumpError(f"The {what} entry {str(file)!r} is a nested tensor; plain "
                           "tensors only.")
    dtype = _dtype(entry.get("dtype"), file, what)
    shape = entry.get("shape")
    if not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape):
        raise BadDumpError(f"The {what} entry {str(file)!r} has shape {shape!r}, "
                           "expected a list of sizes.")
    expected = torch.Size(shape).numel() * dtype.itemsize
    if not file.is_file():
        raise BadDumpError(f"The {what} file {str(file)!r} is missing.")
    if file.stat().st_size != expected:
        raise BadDumpError(f"The {what} file {str(file)!r} is {file.stat().st_size} bytes; "
                           f"a {dtype} tensor of shape {shape} is {expected} (truncated?).")
    if expected == 0:
        return torch.empty(shape, dtype=dtype)
    return MemoryMappedTensor.from_filename(filename=file, dtype=dtype, shape=torch.Size(shape))


def read_tensordict(folder: str | os.PathLike, *, what: str) -> TensorDict:
    """Opens a memory-mapped TensorDict of plain tensors, without unpickling anything.

    Args:
        folder: a folder written by ``TensorDict.memmap`` (its ``meta.json`` files).

    Keyword Args:
        what (str): what the folder should be, for the messages.

    Returns:
        a TensorDict whose leaves are memory maps of the folder's files.

    Raises:
        BadDumpError: naming the file, for pickled entries, non-tensor or tensorclass
            entries, unreadable metadata, or a file whose size does not fit its shape.

    Example:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> _ = TensorDict({"a": torch.arange(3)}, [3]).memmap(d)
        >>> read_tensordict(d, what="test")["a"].tolist()
        [0, 1, 2]
    """
    folder = Path(folder)
    pickled = sorted(str(p) for p in folder.rglob("*") if p.suffix in _PICKLE_SUFFIXES)
    if pickled:
        raise BadDumpError(f"The {what} at {str(folder)!r} holds pickled data ({pickled}); "
                           "this library never unpickles a file, refusing it.")
    meta_file = folder / _TD_META
    if not meta_file.is_file():
        raise BadDumpError(f"The {what} at {str(folder)!r} has no {_TD_META}.")
    try:
        meta = json.loads(meta_file.read_text())
        batch = torch.Size(meta["shape"])
    except (ValueError, KeyError, TypeError) as err:
        raise BadDumpError(f"{str(meta_file)!r} is not a readable TensorDict {_TD_META}: "
                           f"{type(err).__name__}: {err}") from err
    if meta.get("_type") != _TD_TYPE:
        raise BadDumpError(f"{str(meta_file)!r} describes a {meta.get('_type')!r}; the {what} "
                           "holds plain TensorDicts only.")
    leaves = {}
    for key, entry in meta.items():
        if not isinstance(entry, dict):
            continue
        if not _SAFE_KEY.match(key):
            raise BadDumpError(f"{str(meta_file)!r} has an entry named {key!r}; expected "
                               "letters, digits, '_' and '-'.")
        if "type" in entry:
            if entry["type"] != "TensorDict":
                raise BadDumpError(f"{str(meta_file)!r} entry {key!r} is a {entry['type']!r}; "
                                   f"the {what} holds tensors and TensorDicts only.")
            leaves[key] = read_tensordict(folder / key, what=what)
        else:
            leaves[key] = _leaf(folder, key, entry, what)
    try:
        return TensorDict(leaves, batch_size=batch)
    except RuntimeError as err:
        raise BadDumpError(f"The {what} at {str(folder)!r} has entries that do not fit its "
                           f"batch size {list(batch)}: {err}") from err
