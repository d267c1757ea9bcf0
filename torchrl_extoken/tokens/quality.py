"""How well tokens recover the experts' modes: purity, NMI, and a 2D PCA plot.

Scores compare each task's clusters with the ground-truth mode labels the scripted
experts record (``dataset.td["mode"]``), over the demos the clusters were fitted on.

* **Purity**: the fraction of demos whose cluster's majority mode is their own mode.
  It rewards splitting (``K = n`` gives 1), so read it next to NMI.
* **NMI**: sklearn's ``normalized_mutual_info_score`` (arithmetic normalisation). With
  3 true modes and ``K = 6`` clusters, a perfect refinement (each cluster pure, each
  mode split in two) scores about 0.75, not 1, since the split itself costs entropy.

:func:`nmi_against_modes` is the loop the token benchmarks share: several ways of
fitting tokens (``fit_tokens`` arguments) on the same demos, each book scored here.
"""

from __future__ import annotations

import copy
import os
import time
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np
import torch
from sklearn.decomposition import PCA
from sklearn.metrics import normalized_mutual_info_score

from ..utils import atomic_write
from .book import TokenBook
from .encoders import trajectory_entry
from .fitting import fit_tokens
from .state_path import StatePathEncoder

__all__ = [
    "purity_score",
    "cluster_quality",
    "cluster_modes",
    "nmi_against_modes",
    "format_quality_table",
    "plot_embeddings",
]


def purity_score(true_labels, cluster_labels) -> float:
    """Purity of a clustering against true labels, in ``[0, 1]``.

    Example:
        >>> purity_score([0, 0, 1, 1], [5, 5, 5, 7])
        0.75
    """
    true_labels = np.asarray(true_labels).reshape(-1)
    cluster_labels = np.asarray(cluster_labels).reshape(-1)
    if true_labels.shape != cluster_labels.shape:
        raise ValueError(
            f"Got {true_labels.size} true labels for {cluster_labels.size} cluster labels."
        )
    if true_labels.size == 0:
        raise ValueError("Purity of an empty clustering is undefined.")
    total = 0
    for c in np.unique(cluster_labels):
        _, counts = np.unique(true_labels[cluster_labels == c], return_counts=True)
        total += counts.max()
    return float(total / true_labels.size)


def _true_modes(book: TokenBook, modes, mode_key) -> torch.Tensor:
    """The true mode of every book row, from a dataset or a ``[D]`` tensor."""
    if hasattr(modes, "td"):
        modes = modes.td
    if hasattr(modes, "get") and not isinstance(modes, torch.Tensor):
        modes = trajectory_entry(modes, mode_key, "ground-truth mode", owner="cluster_quality")
    modes = torch.as_tensor(modes).reshape(-1).long()
    if int(book.demo_index.max()) >= modes.numel():
        raise ValueError(
            f"Got {modes.numel()} mode labels but the book indexes demo {int(book.demo_index.max())}; "
            "pass the dataset (or its mode labels) the book was fitted on."
        )
    return modes[book.demo_index]


def _task_rows(book: TokenBook, modes, mode_key, fitted_only: bool):
    """Yields ``(task, rows [M] bool, true modes [M])`` for every task of the book."""
    true = _true_modes(book, modes, mode_key)
    for t in book.tasks:
        rows = book.task_ids == t
        if fitted_only:
            rows &= book.fitted
        yield t, rows, true


def cluster_quality(book: TokenBook, modes, *, mode_key="mode", fitted_only: bool = True) -> dict:
    """Purity and NMI of a book's clusters against the true modes, per task and averaged.

    Args:
        book: the fitted :class:`~.book.TokenBook`.
        modes: the demo dataset the book was fitted on (its ``mode_key`` entry is
            read), or the true mode of every dataset row, ``[D]``.

    Keyword Args:
        mode_key: the ground-truth entry of the dataset.
        fitted_only: score only the demos K-means was fitted on.

    Returns:
        ``{"per_task": {task_id: {"task", "n", "k", "n_modes", "nmi", "purity"}},
        "mean": {"nmi", "purity"}}``; ``"task"`` is the task's name if the book knows it.
        Means are unweighted over tasks.

    Example:
        >>> from torchrl_extoken.envs import generate_demos
        >>> from torchrl_extoken.tokens import fit_tokens
        >>> ds = generate_demos("spatial", demos_per_task=8, tasks=[0], progress=False)
        >>> q = cluster_quality(fit_tokens(ds, K=3), ds)
        >>> sorted(q["mean"])
        ['nmi', 'purity']
    """
    per_task = {}
    for t, rows, true in _task_rows(book, modes, mode_key, fitted_only):
        y, c = true[rows].numpy(), book.labels[rows].numpy()
        name = book.task_names[t] if book.task_names and t < len(book.task_names) else str(t)
        per_task[int(t)] = {
            "task": name,
            "n": int(rows.sum()),
            "k": book.num_tokens(t),
            "n_modes": int(np.unique(y).size),
            "nmi": float(normalized_mutual_info_score(y, c)),
            "purity": purity_score(y, c),
        }
    mean = {
        m: float(np.mean([v[m] for v in per_task.values()])) for m in ("nmi", "purity")
    }
    return {"per_task": per_task, "mean": mean}


def cluster_modes(book: TokenBook, modes, *, mode_key="mode", fitted_only: bool = True
                  ) -> dict[int, torch.Tensor]:
    """The majority expert mode of every token: what each token "means", per task.

    Args:
        book: the fitted :class:`~.book.TokenBook`.
        modes: the fitted demos' dataset or their true modes, as for :func:`cluster_quality`.

    Keyword Args:
        mode_key, fitted_only: as for :func:`cluster_quality` (``fitted_only`` counts
            only the demos K-means was fitted on).

    Returns:
        ``{task id: int64 [num_tokens(task)]}``: the most frequent true mode among each
        token's demos (ties: the lowest mode id; ``-1`` for a token without demos).

    Example:
        >>> from torchrl_extoken.envs import generate_demos
        >>> from torchrl_extoken.tokens import fit_tokens
        >>> ds = generate_demos("spatial", demos_per_task=9, tasks=[0], progress=False)
        >>> sorted(cluster_modes(fit_tokens(ds, K=3), ds)[0].tolist())
        [0, 1, 2]
    """
    out = {}
    for t, rows, true in _task_rows(book, modes, mode_key, fitted_only):
        majority = torch.full((book.num_tokens(t),), -1, dtype=torch.int64)
        for k in range(book.num_tokens(t)):
            members = true[rows & (book.labels == k)]
            if members.numel():
                counts = torch.bincount(members)
                majority[k] = int(counts.argmax())  # the first maximum: the lowest mode id
        out[int(t)] = majority
    return out


def nmi_against_modes(
    demos,
    methods: Mapping[str, Mapping],
    *,
    seed: int = 0,
    modes=None,
    mode_key="mode",
    on_fit: Callable[[str, dict], None] | None = None,
) -> dict[str, dict]:
    """Fits one book per method on the same demos and scores each against the true modes.

    For every method (a name and the keyword arguments of
    :func:`~.fitting.fit_tokens`), in order: a book is fitted with a fresh copy of the
    method's encoder (so one unfitted encoder can serve several methods), timed, and
    scored by :func:`cluster_quality`. The fitting never sees the modes.

    Args:
        demos: what :func:`~.fitting.fit_tokens` fits on (a demo dataset or its
            TensorDict).
        methods (mapping): method name to ``fit_tokens`` keyword arguments. An
            ``"encoder"`` entry (an unfitted encoder) is deep-copied for the fit (default
            :class:`~.state_path.StatePathEncoder`); a ``"seed"`` entry overrides ``seed``.

    Keyword Args:
        seed (int): ``fit_tokens``' seed.
        modes: the true modes (the dataset the books are fitted on, or ``[D]`` labels);
            default ``demos``.
        mode_key: the ground-truth entry of the dataset.
        on_fit (callable, optional): called as ``on_fit(name, result)`` after each
            method (progress bars, logs).

    Returns:
        ``{name: {"nmi", "purity", "seconds", "report", "book"}}`` in ``methods``' order:
        the mean NMI and purity over tasks, the fit's wall time, the full
        :func:`cluster_quality` report and the fitted book.

    Example:
        >>> from torchrl_extoken.envs import generate_demos
        >>> ds = generate_demos("spatial", demos_per_task=9, tasks=[0], progress=False)
        >>> out = nmi_against_modes(ds, {"K=2": {"K": 2}, "K=3": {"K": 3}})
        >>> list(out), out["K=3"]["book"].num_tokens(0), 0 <= out["K=2"]["nmi"] <= 1
        (['K=2', 'K=3'], 3, True)
    """
    modes = demos if modes is None else modes
    out = {}
    for name, kwargs in methods.items():
        kw = dict(kwargs)
        encoder = kw.pop("encoder", None)
        encoder = StatePathEncoder() if encoder is None else copy.deepcopy(encoder)
        kw.setdefault("seed", seed)
        start = time.perf_counter()
        book = fit_tokens(demos, encoder, **kw)
        seconds = time.perf_counter() - start
        report = cluster_quality(book, modes, mode_key=mode_key)
        out[name] = {"nmi": report["mean"]["nmi"], "purity": report["mean"]["purity"],
                     "seconds": seconds, "report": report, "book": book}
        if on_fit is not None:
            on_fit(name, out[name])
    return out


def format_quality_table(report: dict, title: str | None = None) -> str:
    """A Markdown table of :func:`cluster_quality`'s report.

    Example:
        >>> rep = {"per_task": {0: {"task": "a", "n": 4, "k": 2, "n_modes": 2, "nmi": 1.0,
        ...        "purity": 1.0}}, "mean": {"nmi": 1.0, "purity": 1.0}}
        >>> print(format_quality_table(rep).splitlines()[2])
        | 0 | a | 4 | 2 | 2 | 1.000 | 1.000 |
    """
    lines = [f"### {title}", ""] if title else []
    lines += ["| id | task | demos | K | modes | NMI | purity |", "|---|---|---|---|---|---|---|"]
    for t, v in report["per_task"].items():
        lines.append(
            f"| {t} | {v['task']} | {v['n']} | {v['k']} | {v['n_modes']} | "
            f"{v['nmi']:.3f} | {v['purity']:.3f} |"
        )
    m = report["mean"]
    lines.append(f"| | **mean** | | | | **{m['nmi']:.3f}** | **{m['purity']:.3f}** |")
    return "\n".join(lines)


def plot_embeddings(
    book: TokenBook,
    modes,
    path: str | os.PathLike,
    *,
    mode_key="mode",
    mode_names: list[list[str]] | None = None,
    title: str | None = None,
) -> Path:
    """Writes a PNG: per task, the 2D PCA of its embeddings, coloured by cluster and by mode.

    One row per task, two panels: left coloured by token, right by true mode. Drawn on
    matplotlib's Agg canvas directly, so it neither needs a display nor changes the
    global backend.

    Args:
        book: the fitted :class:`~.book.TokenBook`.
        modes: the dataset the book was fitted on, or the ``[D]`` true modes.
        path: the PNG to write (parent folders are created), atomically.

    Keyword Args:
        mode_key: the ground-truth entry of the dataset.
        mode_names: mode names per task id for the legend (default: from
            ``modes.meta["mode_names"]`` when a dataset is given).
        title: figure title.

    Returns:
        the path written.

    Example:
        >>> import tempfile
        >>> from torchrl_extoken.envs import generate_demos
        >>> from torchrl_extoken.tokens import fit_tokens
        >>> ds = generate_demos("spatial", demos_per_task=6, tasks=[0], progress=False)
        >>> plot_embeddings(fit_tokens(ds, K=2), ds, tempfile.mkdtemp() + "/p.png").suffix
        '.png'
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if mode_names is None and hasattr(modes, "meta"):
        mode_names = (modes.meta or {}).get("mode_names")
    true = _true_modes(book, modes, mode_key)
    tasks = book.tasks
    fig = Figure(figsize=(8, 3.2 * len(tasks)), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(tasks), 2, squeeze=False)
    cmap = "tab10"
    for row, t in enumerate(tasks):
        sel = book.task_ids == t
        x = book.embeddings[sel].double().numpy()
        if x.shape[0] >= 2 and np.ptp(x, axis=0).max() > 0:
            xy = PCA(n_components=min(2, x.shape[0], x.shape[1])).fit_transform(x)
        else:
            xy = np.zeros((x.shape[0], 2))
        if xy.shape[1] == 1:
            xy = np.concatenate([xy, np.zeros_like(xy)], axis=1)
        name = book.task_names[t] if book.task_names and t < len(book.task_names) else f"task {t}"
        for col, (labels, what) in enumerate(
            ((book.labels[sel].numpy(), "token"), (true[sel].numpy(), "true mode"))
        ):
            ax = axes[row, col]
            for lab in np.unique(labels):
                pts = xy[labels == lab]
                if what == "true mode" and mode_names and t < len(mode_names):
                    legend = mode_names[t][int(lab)]
                else:
                    legend = f"{what} {int(lab)}"
                ax.scatter(pts[:, 0], pts[:, 1], s=14, color=_color(cmap, int(lab)), label=legend)
            ax.set_title(f"{name}: by {what}", fontsize=9)
            ax.legend(fontsize=6, loc="best")
            ax.tick_params(labelsize=6)
    if title:
        fig.suptitle(title, fontsize=11)
    path = Path(path)
    # the temporary file's name has no image suffix: name the format the path asks for
    image_format = path.suffix.lstrip(".").lower() or "png"
    atomic_write(path, lambda tmp: fig.savefig(tmp, format=image_format, dpi=90))
    return path


def _color(cmap_name: str, i: int):
    from matplotlib import colormaps

    return colormaps[cmap_name](i % 10)
