"""Benchmark grids run cell by cell: one JSON file per finished cell, resumable, never half-written.

A benchmark is a :class:`Grid` of cells (e.g. method x budget x seed). :func:`run_cells`
runs the cells in order and writes each one's record to ``<out>/cells/<name>.json``
through :func:`~torchrl_extoken.utils.atomic_write_json` *as soon as it finishes*. So:

* a rerun skips every cell whose file exists (same parameters and settings; a file from
  other settings is refused, never silently mixed in);
* a run cut anywhere (an exception in a cell, Ctrl-C, a killed job) loses at most the
  cell in progress, and never leaves a partial cell file: the record is written only
  after the cell returned, to a temporary file renamed into place;
* ``benchmarks/make_results.py`` builds ``benchmarks/RESULTS.md`` from these files alone.

**Scales.** Every grid benchmark takes ``--scale small|medium|paper|fewshot``
(:data:`SCALES`, :func:`add_cell_arguments`): ``small`` checks the pipeline in minutes
on a CPU, ``medium`` gives first numbers, ``paper`` is the reported grid; ``fewshot`` is
a grid from the few-shot RL start (``benchmarks/sample_efficiency.py`` only). A benchmark
maps each scale to its :class:`Grid`; the default output folder is
``results/<benchmark>/<scale>`` (:func:`default_out`), so scales never share cells.

**The cell record** (schema ``"torchrl_extoken.cell"``, version :data:`CELL_VERSION`;
also in docs/CONTRACTS.md)::

    {
      "schema": "torchrl_extoken.cell", "version": 1,
      "benchmark": "sample_efficiency",       # Grid.benchmark
      "name": "method=extoken__budget=64__seed=0",
      "scale": "small",
      "params": {"method": "extoken", "budget": 64, "seed": 0},   # this cell's axes
      "settings": {"steps": 20, ...},          # Grid.settings, shared by every cell
      "seed": 0,                               # params["seed"], else settings["seed"], else 0
      "result": {...},                         # what the cell function returned (JSON-ready)
      "wall_time_s": 12.345,                   # the cell function's wall time
      "provenance": {
        "command": "python benchmarks/x.py --scale small",
        "versions": {...},                     # reporting.versions()
        "source_fingerprint": "0123456789ab",  # reporting.source_fingerprint()
        "machine": {"hostname", "platform", "machine", "cpu_count", "torch_threads", "gpu"},
        "finished_at": "2025-01-01T00:00:00Z"  # UTC, second resolution
      }
    }

What ``result`` holds is each benchmark's own contract (docs/CONTRACTS.md, "Benchmark
cells").
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import re
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..progress import progress_bar
from ..utils import atomic_write_json
from ..validation import check_one_of
from .reporting import command_line, source_fingerprint, to_jsonable, versions

__all__ = ["SCALES", "CELL_SCHEMA", "CELL_VERSION", "Grid", "Cell", "run_cells", "parse_shard",
           "load_cells", "machine_info", "add_cell_arguments", "default_out", "cell_out",
           "grid_main"]

#: the grid scales, in the order the report ranks them (a benchmark need not offer all)
SCALES = ("small", "medium", "paper", "fewshot")
#: the ``"schema"`` field of a cell record
CELL_SCHEMA = "torchrl_extoken.cell"
#: the ``"version"`` field; bumped when the record's layout changes
CELL_VERSION = 1

_SCALARS = (str, int, float, bool)


def _slug(value) -> str:
    # file-name safe: letters, digits, '.', '-', '_'; anything else becomes '-'
    return re.sub(r"[^A-Za-z0-9._-]", "-", str(value))


def _cell_name(params: Mapping) -> str:
    return "__".join(f"{_slug(k)}={_slug(v)}" for k, v in params.items())


@dataclass(frozen=True)
class Cell:
    """One point of a :class:`Grid`, as the cell function receives it.

    Attributes:
        benchmark (str): the grid's benchmark name.
        params (dict): this cell's value on every axis, in axis order.
        settings (dict): the grid's settings, shared by every cell.
        scale (str): the scale it runs at.
        scratch (Path): a folder of its own for checkpoints, so a long cell can resume
            itself after a cut (``<out>/scratch/<name>``; created on demand by the cell).

    Example:
        >>> c = Cell("b", {"method": "a", "seed": 1}, {}, "small", Path("/tmp"))
        >>> c.name, c.seed
        ('method=a__seed=1', 1)
    """

    benchmark: str
    params: dict
    settings: dict
    scale: str
    scratch: Path

    @property
    def name(self) -> str:
        """``axis=value`` pairs joined by ``__``, in axis order: the cell file's stem."""
        return _cell_name(self.params)

    @property
    def seed(self) -> int:
        """``params["seed"]``, else ``settings["seed"]``, else ``0``."""
        return int(self.params.get("seed", self.settings.get("seed", 0)))


@dataclass(frozen=True)
class Grid:
    """A benchmark's cells: the Cartesian product of its axes, plus settings shared by all.

    Args:
        benchmark (str): the benchmark's name (the ``"benchmark"`` field of its records,
            which ``make_results.py`` groups by).
        axes (dict): ``{axis: values}``; cells run in product order, the last axis
            fastest. Values are JSON scalars (str, int, float, bool).
        settings (dict): JSON-ready settings every cell shares (steps, init states...).
        where (callable, optional): ``where(params) -> bool`` keeps only some cells of
            the product (e.g. one method at one budget only).
        priority (callable, optional): ``priority(params) -> sortable``: cells run in
            ascending priority, product order among equals, so that the cells a
            comparison needs first finish first (shards take every n-th cell of this
            order, which keeps them balanced).

    Example:
        >>> g = Grid("demo", {"method": ["a", "b"], "seed": [0, 1]}, {"steps": 3})
        >>> [c.name for c in g.cells("small", Path("out"))][:2]
        ['method=a__seed=0', 'method=a__seed=1']
        >>> g = Grid("demo", {"method": ["a", "b"], "seed": [0, 1]},
        ...          where=lambda p: p["method"] == "a" or p["seed"] == 0,
        ...          priority=lambda p: p["seed"])
        >>> [c.name for c in g.cells("small", Path("out"))]
        ['method=a__seed=0', 'method=b__seed=0', 'method=a__seed=1']
    """

    benchmark: str
    axes: dict
    settings: dict = field(default_factory=dict)
    where: Callable[[dict], bool] | None = field(default=None, compare=False)
    priority: Callable[[dict], object] | None = field(default=None, compare=False)

    def __post_init__(self):
        if not isinstance(self.benchmark, str) or not re.fullmatch(r"[A-Za-z0-9_-]+", self.benchmark):
            raise ValueError(f"Grid.benchmark must be a non-empty name of letters, digits, '_' "
                             f"or '-', got {self.benchmark!r}.")
        if not isinstance(self.axes, Mapping) or not self.axes:
            raise ValueError("Grid.axes must be a non-empty {axis: values} mapping.")
        for axis, values in self.axes.items():
            if isinstance(values, (str, bytes)) or not isinstance(values, Sequence) or not values:
                raise ValueError(f"Grid axis {axis!r} needs a non-empty list of values, got {values!r}.")
            bad = [v for v in values if not isinstance(v, _SCALARS)]
            if bad:
                raise TypeError(f"Grid axis {axis!r} values must be str, int, float or bool; "
                                f"got {bad[:3]!r}.")
        if not isinstance(self.settings, Mapping):
            raise TypeError(f"Grid.settings must be a mapping, got {type(self.settings).__name__}.")

    def cells(self, scale: str, out: str | os.PathLike) -> list[Cell]:
        """The cells, in run order, for a run at ``scale`` writing under ``out``."""
        out = Path(out)
        settings = json.loads(json.dumps(dict(self.settings), default=to_jsonable))
        cells = []
        for values in itertools.product(*self.axes.values()):
            params = dict(zip(self.axes, values))
            if self.where is not None and not self.where(params):
                continue
            scratch = out / "scratch" / _cell_name(params)
            cells.append(Cell(self.benchmark, params, settings, scale, scratch))
        if not cells:
            raise ValueError(f"Grid {self.benchmark!r}: where= keeps none of its cells.")
        if self.priority is not None:
            cells.sort(key=lambda c: self.priority(c.params))  # stable: product order among ties
        names = [c.name for c in cells]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"Grid values collide once made file-name safe: {dup[:3]}.")
        return cells


def machine_info() -> dict:
    """Where a cell ran: host, OS, CPU count, torch threads, GPU name (``None`` without CUDA).

    Example:
        >>> sorted(machine_info())
        ['cpu_count', 'gpu', 'hostname', 'machine', 'platform', 'torch_threads']
    """
    return {
        "hostname": platform.node(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }


def _cell_path(out: Path, name: str) -> Path:
    return out / "cells" / f"{name}.json"


def _read_record(path: Path) -> dict:
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError) as err:  # ValueError: bad JSON, or bytes that are not UTF-8
        raise ValueError(f"{str(path)!r} is not a readable cell record: {err}") from err
    if not isinstance(record, dict) or record.get("schema") != CELL_SCHEMA:
        raise ValueError(f"{str(path)!r} is not a cell record (no schema {CELL_SCHEMA!r}).")
    if record.get("version") != CELL_VERSION:
        raise ValueError(f"{str(path)!r} is a version {record.get('version')!r} cell record; "
                         f"this code reads version {CELL_VERSION}.")
    return record


def _finished(cell: Cell, path: Path) -> dict | None:
    """The cell's record if it already ran with the same parameters and settings."""
    if not path.is_file():
        return None
    record = _read_record(path)
    same = (record.get("benchmark") == cell.benchmark and record.get("params") == cell.params
            and record.get("settings") == cell.settings)
    if not same:
        raise ValueError(
            f"{str(path)!r} holds cell {record.get('name')!r} of {record.get('benchmark')!r} run "
            f"with other parameters or settings ({record.get('settings')} vs {cell.settings}); "
            "use another --out, or delete the file to rerun it."
        )
    return record


def run_cells(
    grid: Grid,
    fn: Callable[[Cell], Mapping],
    out: str | os.PathLike,
    *,
    scale: str = "small",
    argv: list[str] | None = None,
    progress: bool = True,
    shard: tuple[int, int] | None = None,
) -> list[dict]:
    """Runs every unfinished cell of ``grid`` with ``fn`` and writes each record as it finishes.

    Cells whose ``<out>/cells/<name>.json`` exists are skipped (a file from other
    parameters or settings raises). An exception in ``fn`` propagates at once: the cells
    finished before it keep their files, the failing cell gets none, and a rerun
    continues from it. Temporary files a killed process left in ``<out>/cells`` are
    removed first.

    ``shard=(i, n)`` runs only the cells whose grid index is ``i`` modulo ``n``, so ``n``
    processes (one per core) can fill one ``out`` at once: each writes and cleans only its
    own cells' files. Without ``shard``, two runs must not share an ``out``.

    Args:
        grid (Grid): the cells.
        fn (callable): ``fn(cell) -> dict``, the cell's JSON-ready result (tensors, arrays
            and numpy scalars are converted, :func:`~torchrl_extoken.recipes.to_jsonable`).
        out (path): the benchmark's output folder.

    Keyword Args:
        scale (str): one of :data:`SCALES`, recorded. Defaults to ``"small"``.
        argv (list of str, optional): the command recorded; default ``sys.argv``.
        progress (bool or str): the cells as a bar at a terminal, log lines elsewhere
            (``"lines"``: always, ``False``: none). Defaults to ``True``.
        shard (tuple of int, optional): ``(index, count)`` with ``0 <= index < count``.
            Defaults to ``None`` (every cell).

    Returns:
        the records of every cell of the grid (run now or before), in grid order; with
        ``shard``, the other shards' cells that are not finished yet are left out.

    Example:
        >>> import tempfile
        >>> out = tempfile.mkdtemp()
        >>> g = Grid("demo", {"seed": [0, 1]})
        >>> recs = run_cells(g, lambda c: {"x": c.seed * 2}, out, progress=False)
        >>> [r["result"]["x"] for r in recs], sorted(os.listdir(os.path.join(out, "cells")))
        ([0, 2], ['seed=0.json', 'seed=1.json'])
    """
    check_one_of("scale", scale, SCALES)
    if not isinstance(grid, Grid):
        raise TypeError(f"grid must be a Grid, got {type(grid).__name__}.")
    out = Path(out)
    cells = grid.cells(scale, out)
    if shard is not None:
        index, count = _check_shard(shard)
        mine = [c for i, c in enumerate(cells) if i % count == index]
    else:
        mine = cells
    (out / "cells").mkdir(parents=True, exist_ok=True)
    for cell in mine:  # atomic_write's temporary files, from a killed run
        for stale in (out / "cells").glob(f".{cell.name}.json.*.tmp"):
            stale.unlink()
    records = {c.name: _finished(c, _cell_path(out, c.name)) for c in cells}
    pending = [c for c in mine if records[c.name] is None]
    provenance = None  # computed once, and only when a cell runs
    bar = progress_bar(total=len(mine), initial=len(mine) - len(pending), desc=grid.benchmark,
                       unit="cell", progress=progress)
    try:
        for cell in pending:
            bar.set_postfix_str(cell.name)
            if provenance is None:
                provenance = {"command": command_line(argv), "versions": versions(),
                              "source_fingerprint": source_fingerprint(),
                              "machine": machine_info()}
            t0 = time.perf_counter()
            result = fn(cell)
            wall = time.perf_counter() - t0
            if not isinstance(result, Mapping):
                raise TypeError(f"The cell function must return a dict, got "
                                f"{type(result).__name__} for cell {cell.name!r}.")
            record = {
                "schema": CELL_SCHEMA, "version": CELL_VERSION, "benchmark": cell.benchmark,
                "name": cell.name, "scale": scale, "params": cell.params,
                "settings": cell.settings, "seed": cell.seed,
                "result": json.loads(json.dumps(dict(result), default=to_jsonable)),
                "wall_time_s": round(wall, 3),
                "provenance": {**provenance, "finished_at": time.strftime(
                    "%Y-%m-%dT%H:%M:%SZ", time.gmtime())},
            }
            atomic_write_json(_cell_path(out, cell.name), record)
            records[cell.name] = record
            bar.update()
    finally:
        bar.close()
    return [records[c.name] for c in cells if records[c.name] is not None]


def _check_shard(shard) -> tuple[int, int]:
    ok = (isinstance(shard, (tuple, list)) and len(shard) == 2
          and all(isinstance(v, int) and not isinstance(v, bool) for v in shard)
          and shard[1] >= 1 and 0 <= shard[0] < shard[1])
    if not ok:
        raise ValueError(f"shard must be (index, count) with 0 <= index < count, got {shard!r}.")
    return int(shard[0]), int(shard[1])


def _shard_argument(text: str) -> tuple[int, int]:
    try:
        return parse_shard(text)
    except ValueError as err:  # argparse prints an ArgumentTypeError's own message
        raise argparse.ArgumentTypeError(str(err)) from None


def parse_shard(text: str | None) -> tuple[int, int] | None:
    """Parses ``--shard I/N`` (``None`` stays ``None``).

    Example:
        >>> parse_shard("1/2")
        (1, 2)
    """
    if text is None:
        return None
    try:
        index, count = (int(v) for v in text.split("/"))
    except ValueError:
        raise ValueError(f"--shard must read I/N (e.g. 0/2), got {text!r}.") from None
    return _check_shard((index, count))


def load_cells(root: str | os.PathLike) -> list[dict]:
    """Every cell record under ``root`` (any ``**/cells/*.json``), in sorted path order.

    Args:
        root (path): e.g. ``results/``; a missing folder gives ``[]``.

    Raises:
        ValueError: for a file under a ``cells/`` folder that is not a version
            :data:`CELL_VERSION` record.

    Example:
        >>> import tempfile
        >>> load_cells(tempfile.mkdtemp())
        []
    """
    root = Path(root)
    if not root.is_dir():
        return []
    return [_read_record(p) for p in sorted(root.glob("**/cells/*.json"))]


def default_out(benchmark: str, scale: str) -> Path:
    """``results/<benchmark>/<scale>``: one folder per scale, so scales never share cells.

    Example:
        >>> str(default_out("coverage", "small"))
        'results/coverage/small'
    """
    return Path("results") / benchmark / scale


def add_cell_arguments(parser: argparse.ArgumentParser, *, default_scale: str = "small") -> None:
    """Adds the grid benchmarks' shared options: ``--scale``, ``--out``, ``--no-progress``.

    ``--out`` defaults to ``None``: use :func:`default_out` for the benchmark and scale.

    Example:
        >>> p = argparse.ArgumentParser()
        >>> add_cell_arguments(p)
        >>> p.parse_args(["--scale", "paper"]).scale
        'paper'
    """
    check_one_of("default_scale", default_scale, SCALES)
    parser.add_argument("--scale", choices=SCALES, default=default_scale,
                        help="grid size: small (minutes on a CPU), medium, paper")
    parser.add_argument("--out", default=None,
                        help="output folder (default: results/<benchmark>/<scale>)")
    parser.add_argument("--no-progress", dest="progress", action="store_const", const="lines",
                        default=True, help="plain progress lines (one per stage, at most one "
                        "per ~10%% or 30 s) instead of bars, even at a terminal")
    parser.add_argument("--shard", type=_shard_argument, default=None, metavar="I/N",
                        help="run only the cells with grid index I modulo N (run N processes "
                             "with I = 0..N-1 to use N cores)")


def cell_out(benchmark: str, args: argparse.Namespace) -> Path:
    """The output folder the parsed options name: ``--out``, else :func:`default_out`.

    Args:
        benchmark (str): the benchmark's name, the first part of the default folder.
        args (argparse.Namespace): options parsed with :func:`add_cell_arguments`.

    Example:
        >>> p = argparse.ArgumentParser()
        >>> add_cell_arguments(p)
        >>> str(cell_out("coverage", p.parse_args(["--scale", "medium"])))
        'results/coverage/medium'
    """
    return Path(default_out(benchmark, args.scale) if args.out is None else args.out)


def grid_main(
    benchmark: str,
    make_grid: Callable[[argparse.Namespace], Grid],
    make_cell_fn: Callable[[Path, bool | str], Callable[[Cell], Mapping]],
    argv: list[str] | None = None,
    *,
    description: str | None = None,
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
    before_cells: Callable[[argparse.Namespace, argparse.ArgumentParser], object] | None = None,
    threads: int | None = 1,
):
    """The command line of a grid benchmark: parse the options, build the grid, run its cells.

    Parses :func:`add_cell_arguments`'s options (and the benchmark's own), then runs
    :func:`run_cells` over ``make_grid(args)`` into :func:`cell_out`, so every grid
    benchmark's ``main`` reads the same and records the same command.

    Args:
        benchmark (str): the benchmark's name (the default output folder's first part).
        make_grid (callable): ``make_grid(args) -> Grid`` from the parsed options.
        make_cell_fn (callable): ``make_cell_fn(out, progress) -> fn``, the cell function
            :func:`run_cells` calls.
        argv (list of str, optional): the command line; default ``sys.argv[1:]``.

    Keyword Args:
        description (str, optional): the ``--help`` text.
        add_arguments (callable, optional): ``add_arguments(parser)`` adds the benchmark's
            own options.
        before_cells (callable, optional): ``before_cells(args, parser)``, called after
            parsing: it may adjust ``args`` or call ``parser.error``; a value other than
            None is returned at once, instead of running the cells (e.g. a ``--prepare``
            mode).
        threads (int, optional): ``torch.set_num_threads`` before anything runs (one per
            process: a grid shards over cores instead). ``None`` leaves it. Defaults to 1.

    Returns:
        the records :func:`run_cells` returns, or what ``before_cells`` returned.

    Example:
        >>> import tempfile
        >>> out = tempfile.mkdtemp()
        >>> records = grid_main("demo", lambda args: Grid("demo", {"seed": [0, 1]}),
        ...                     lambda out, progress: (lambda cell: {"x": 2 * cell.seed}),
        ...                     ["--out", out, "--no-progress"], threads=None)
        >>> [r["result"]["x"] for r in records]
        [0, 2]
    """
    parser = argparse.ArgumentParser(description=description)
    add_cell_arguments(parser)
    if add_arguments is not None:
        add_arguments(parser)
    args = parser.parse_args(argv)
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        if before_cells is not None:
            early = before_cells(args, parser)
            if early is not None:
                return early
        grid = make_grid(args)
    except KeyError as err:
        if err.args != (args.scale,):
            raise
        # a benchmark's scales table need not hold every scale of SCALES
        parser.error(f"--scale {args.scale}: {benchmark} has no grid at that scale.")
    out = cell_out(benchmark, args)
    return run_cells(grid, make_cell_fn(out, args.progress), out, scale=args.scale,
                     argv=argv, progress=args.progress, shard=args.shard)
