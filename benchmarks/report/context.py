"""What every section of ``benchmarks/RESULTS.md`` shares: the options, the plots'
folder, fixed number formats, tables, and the grouping of cell records.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from torchrl_extoken.analysis import curve_bands, mean_ci
from torchrl_extoken.utils import atomic_write

#: what a table cell shows for a missing value
NA = "n/a"
#: seeds a verdict waits for before it is stated
PRIMARY_SEEDS = 3


# ---------------------------------------------------------------- formatting


def fmt(x, digits: int = 3) -> str:
    """A fixed-format number; ``n/a`` for None or NaN.

    Args:
        x: the number (or None).
        digits: digits after the point.

    Example:
        >>> fmt(0.12345), fmt(None), fmt(2.0, 0)
        ('0.123', 'n/a', '2')
    """
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return NA
    if isinstance(x, float) and math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return f"{x:.{digits}f}"


def ci(values, digits: int = 3, low: float | None = None, high: float | None = None) -> str:
    """``mean [lo, hi] (n=N)`` for a list of per-seed values.

    The t-interval is clipped to the metric's range ``[low, high]``: a rate lies in [0, 1],
    and with 2-3 seeds the raw interval can leave it.

    Args:
        values: one value per seed; None entries are left out.
        digits: digits after the point.
        low, high: the metric's range (None: unbounded).

    Example:
        >>> ci([0.5]), ci([])
        ('0.500 [0.500, 0.500] (n=1)', 'n/a')
    """
    values = [v for v in values if v is not None]
    if not values:
        return NA
    m = mean_ci(values)
    lo = m.lo if low is None else max(low, m.lo)
    hi = m.hi if high is None else min(high, m.hi)
    return f"{fmt(m.mean, digits)} [{fmt(lo, digits)}, {fmt(hi, digits)}] (n={m.n})"


def rate(values, digits: int = 3) -> str:
    """:func:`ci` of a success rate, clipped to [0, 1]."""
    return ci(values, digits, 0.0, 1.0)


def order_key(value):
    """The sort key that puts numbers before strings and numbers in numeric order.

    Example:
        >>> sorted(["10", "2", "a", 8], key=order_key)
        ['2', 8, '10', 'a']
    """
    # numbers before strings, numbers numerically: budgets 8 < 64 < 512; JSON object
    # keys are strings, so token ids "2" < "10" are read as the integers they are
    if isinstance(value, str) and value.lstrip("-").isdigit():
        value = int(value)
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return (0, value, "")
    return (1, 0, str(value))


def md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    """The lines of a Markdown table.

    Example:
        >>> md_table(["a", "b"], [["1", "2"]])
        ['| a | b |', '|---|---|', '| 1 | 2 |']
    """
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header),
            *("| " + " | ".join(r) + " |" for r in rows)]


def group_cells(cells: list[dict], *axes: str) -> dict[tuple, list[dict]]:
    """Records by their values on the ``params`` ``axes``: keys in display order
    (:func:`order_key`), each key's records by seed.

    Raises:
        ValueError: a record has no such axis.
    """
    out = defaultdict(list)
    for c in cells:
        missing = [a for a in axes if a not in c["params"]]
        if missing:
            raise ValueError(f"Cell {c['name']!r} of {c['benchmark']!r} has no axis {missing}.")
        out[tuple(c["params"][a] for a in axes)].append(c)
    return {k: sorted(out[k], key=lambda c: (c["seed"], c["name"]))
            for k in sorted(out, key=lambda k: tuple(order_key(v) for v in k))}


def result_of(cell: dict, key: str, required: bool = True):
    """``cell["result"][key]``; a missing key raises when ``required``, else gives None."""
    if key not in cell["result"]:
        if required:
            raise ValueError(f"Cell {cell['name']!r} of {cell['benchmark']!r} has no result "
                             f"{key!r} (docs/CONTRACTS.md, 'Benchmark cells').")
        return None
    return cell["result"][key]


def result_file(ctx: Context, relative: str) -> tuple[dict | None, str]:
    """A non-cell benchmark's result file under the records' folder, and how the page names it.

    Args:
        ctx (Context): its ``results`` is the folder (None: no file is read).
        relative (str): the file's path inside that folder, e.g. ``"device/device.json"``.

    Returns:
        ``(payload, label)``: the parsed JSON (None when the file is absent) and the path
        as the page shows it.

    Raises:
        ValueError: the file is not JSON, or not a JSON object.

    Example:
        >>> result_file(Context(Path("/tmp/plots"), "plots", None, 1, "grpo"), "device/device.json")
        (None, 'results/device/device.json')
    """
    root = ctx.results if ctx.results is not None else Path("results")
    path = root / relative
    label = path.as_posix()
    if ctx.results is None or not path.is_file():
        return None, label
    try:
        payload = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{label}: not a JSON result file ({e}).") from e
    if not isinstance(payload, dict):
        raise ValueError(f"{label}: holds a {type(payload).__name__}, expected a JSON object.")
    return payload, label


def save_png(fig: Figure, path: Path) -> None:
    """Writes ``fig`` to ``path`` as a PNG whose bytes depend on the data alone."""
    # no "Software" stamp: PNG bytes then depend on the data and the renderer only
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=100,
                                               metadata={"Software": None}))


# ---------------------------------------------------------------- context


class Context:
    """What every section reads: the options and where plots go.

    Args:
        plots: the folder the plots are written to.
        plots_rel: that folder as the page links it.
        threshold: the success level for interactions-to-threshold (None: the reference's).
        window: the trailing mean, in evaluations, before the threshold test.
        reference: the method the sample-efficiency ratios compare against.
        results: the records' folder, for the files a section reads beside the cells.

    Example:
        >>> ctx = Context(Path("/tmp/plots"), "plots", None, 1, "grpo")
        >>> ctx.written, ctx.headline
        ([], [])
    """

    def __init__(self, plots: Path, plots_rel: str, threshold: float, window: int, reference: str,
                 results: Path | None = None):
        self.plots, self.plots_rel = plots, plots_rel
        self.results = results
        self.threshold, self.window, self.reference = threshold, window, reference
        self.written: list[Path] = []
        self.headline: list[str] = []  # the README's results block
        self.blocks: dict[str, list[str]] = {}  # other README blocks, by marker name

    def plot(self, fig: Figure, name: str) -> str:
        """Saves ``fig`` as ``name`` in the plots folder; returns its Markdown image line."""
        path = self.plots / name
        save_png(fig, path)
        self.written.append(path)
        return f"![{name}]({self.plots_rel}/{name})"


def curve_of(cell: dict, y_key: str) -> tuple[list, list]:
    """A record's curve: its interactions and its ``y_key`` values."""
    curve = result_of(cell, "curve")
    for k in ("interactions", y_key):
        if k not in curve:
            raise ValueError(f"Cell {cell['name']!r}: result['curve'] has no {k!r}.")
    return curve["interactions"], curve[y_key]


def band_axes(ax, groups: dict, y_key: str, label_of) -> None:
    """Draws each group's seed-mean ``y_key`` curve against interactions, with its band.

    Args:
        ax: the matplotlib axes.
        groups: records by key, as :func:`group_cells` gives them.
        y_key: the curve to draw.
        label_of: the legend label of a key.
    """
    for key, cells in groups.items():
        xs, ys = zip(*(curve_of(c, y_key) for c in cells))
        band = curve_bands(xs, ys)
        line, = ax.plot(band.x, band.mean, label=label_of(key))
        ax.fill_between(band.x, band.lo, band.hi, color=line.get_color(), alpha=0.2)
    ax.set_xlabel("interactions")
    ax.legend(fontsize="small")


# ---------------------------------------------------------------- paired verdicts


def final_episodes(cell: dict) -> np.ndarray:
    """A record's final paired eval: success per eval state, flat."""
    return np.asarray(cell["result"]["final"]["episodes"]["success"], dtype=float).ravel()


def paired_finals(groups: dict, a_key, b_key) -> tuple[np.ndarray, np.ndarray] | None:
    """Per-episode final success of two cells per common seed, ``[seeds, states]`` each."""
    def by_seed(key):
        return {c["seed"]: c for c in groups.get(key, []) if "final" in c["result"]}

    a, b = by_seed(a_key), by_seed(b_key)
    common = sorted(set(a) & set(b))
    if not common:
        return None
    return (np.stack([final_episodes(a[s]) for s in common]),
            np.stack([final_episodes(b[s]) for s in common]))


def verdict_word(m) -> str:
    """How a paired difference's interval reads: above 0, below 0, or across it."""
    return "beats" if m.lo > 0 else "trails" if m.hi < 0 else "is not resolved from"
