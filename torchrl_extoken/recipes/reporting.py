"""What every benchmark and trainer writes next to its numbers: versions, code, command.

A result file ties its numbers to the software that made them (:func:`versions`), to the
code version (:func:`source_fingerprint`) and to the command that reran it
(:func:`command_line`); :func:`write_results` writes the JSON, the Markdown table and the
figure atomically, so an interrupted run never leaves a half-written file.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import shlex
import sys
from pathlib import Path

import numpy as np
import torch

from ..utils import atomic_write, atomic_write_json

__all__ = ["versions", "source_fingerprint", "command_line", "to_jsonable", "write_results"]


def versions() -> dict:
    """Versions of Python and of the libraries the numbers depend on.

    Example:
        >>> sorted(versions())[:3]
        ['dm_control', 'mujoco', 'numpy']
    """
    from importlib.metadata import version

    import mujoco
    import sklearn
    import tensordict
    import torchrl

    return {"python": platform.python_version(), "torch": torch.__version__,
            "torchrl": torchrl.__version__, "tensordict": tensordict.__version__,
            "mujoco": mujoco.__version__, "dm_control": version("dm-control"),
            "sklearn": sklearn.__version__, "numpy": np.__version__}


def source_fingerprint(subpackage: str | None = None) -> str:
    """SHA-1 (12 hex digits) of the package's Python source, or of one subpackage.

    Ties reported numbers to a code version: the relative path and bytes of every
    ``.py`` file, in sorted order.

    Args:
        subpackage (str, optional): e.g. ``"envs"`` for the suite alone; default: the
            whole ``torchrl_extoken`` package.

    Example:
        >>> len(source_fingerprint("envs"))
        12
    """
    import torchrl_extoken

    root = Path(torchrl_extoken.__file__).parent
    if subpackage is not None:
        root = root / subpackage
        if not root.is_dir():
            raise ValueError(f"torchrl_extoken has no subpackage {subpackage!r}.")
    h = hashlib.sha1()
    for f in sorted(root.rglob("*.py")):
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:12]


def command_line(argv: list[str] | None = None) -> str:
    """The command that reruns this process, shell-quoted: ``python script.py --args``.

    Args:
        argv (list of str, optional): default: ``sys.argv``.

    Example:
        >>> command_line(["bench.py", "--out", "a b"])
        "python bench.py --out 'a b'"
    """
    return "python " + " ".join(shlex.quote(a) for a in (sys.argv if argv is None else argv))


def to_jsonable(obj):
    """``json.dumps(default=...)`` hook: tensors and arrays as lists, numpy scalars as numbers.

    Anything else becomes its ``str``.

    Args:
        obj: what ``json`` could not serialise.

    Example:
        >>> json.dumps({"x": torch.tensor([1, 2]), "y": np.float32(0.5)}, default=to_jsonable)
        '{"x": [1, 2], "y": 0.5}'
    """
    if isinstance(obj, torch.Tensor | np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return str(obj)


def write_results(
    out: str | os.PathLike,
    name: str,
    payload: dict,
    *,
    table: str | None = None,
    figure=None,
    dpi: int = 120,
) -> dict[str, Path]:
    """Writes ``out/name.json`` (and ``name.md``, ``name.png``) atomically.

    Args:
        out (path): the result folder (created if missing).
        name (str): the file stem.
        payload (dict): the JSON payload; tensors, arrays and numpy scalars are converted
            (:func:`to_jsonable`).

    Keyword Args:
        table (str, optional): Markdown, written to ``name.md``.
        figure (matplotlib.figure.Figure, optional): saved to ``name.png``.
        dpi (int): the figure's resolution. Defaults to ``120``.

    Returns:
        ``{"json": path, "md": path, "png": path}`` for the files written.

    Example:
        >>> import tempfile
        >>> paths = write_results(tempfile.mkdtemp(), "bench", {"x": np.int64(3)}, table="| x |")
        >>> sorted(paths), json.loads(paths["json"].read_text())
        (['json', 'md'], {'x': 3})
    """
    out = Path(out)
    paths = {"json": atomic_write_json(out / f"{name}.json",
                                       json.loads(json.dumps(payload, default=to_jsonable)))}
    if table is not None:
        paths["md"] = atomic_write(out / f"{name}.md", lambda tmp: Path(tmp).write_text(table))
    if figure is not None:
        paths["png"] = atomic_write(out / f"{name}.png",
                                    lambda tmp: figure.savefig(tmp, format="png", dpi=dpi))
    return paths
