"""Command line: fit exploration tokens on a demo set, save the TokenBook, report quality.

Examples::

    # demos generated on the fly (in memory), task-frame encoder, K=6
    python -m torchrl_extoken.tokens --suite spatial --demos-per-task 50 --out tokens/spatial.pt

    # demos on disk (python -m torchrl_extoken.envs.suite.demos ...), world frame, K=3
    python -m torchrl_extoken.tokens --demos data/demos/object --frame world -K 3 \\
        --out tokens/object_world_k3.pt --json tokens/object_world_k3.json

    # K and feature weighting chosen per task (torchrl_extoken.tokens.auto)
    python -m torchrl_extoken.tokens --suite object -K auto --features auto --out tokens/object_auto.pt

It prints the per-task quality table (NMI and purity against the experts' modes).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..utils import atomic_write
from .auto import AUTO
from .fitting import fit_tokens
from .quality import cluster_quality, format_quality_table, plot_embeddings
from .state_path import FRAMES, StatePathEncoder

__all__ = ["main", "run", "build_parser"]


def _k_arg(value: str):
    """``-K``: an integer, or ``"auto"``."""
    if value == AUTO:
        return value
    try:
        return int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"K must be an integer or {AUTO!r}, got {value!r}") from None


def build_parser() -> argparse.ArgumentParser:
    """The CLI's argument parser.

    Example:
        >>> build_parser().parse_args(["--suite", "long"]).K
        6
        >>> build_parser().parse_args(["-K", "auto", "--features", "auto"]).K
        'auto'
    """
    p = argparse.ArgumentParser(
        prog="python -m torchrl_extoken.tokens",
        description="Fit exploration tokens (per-task K-means over trajectory embeddings).",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--demos", help="a demo dataset folder written by torchrl_extoken.envs.suite.demos")
    src.add_argument("--suite", default=None,
                     help="generate demos for this suite in memory (default: spatial)")
    p.add_argument("--demos-per-task", type=int, default=50, help="with --suite")
    p.add_argument("--demo-seed", type=int, default=0, help="with --suite: demo generation seed")
    p.add_argument("-K", "--K", type=_k_arg, default=6,
                   help="tokens per task, or 'auto' (chosen per task by silhouette)")
    p.add_argument("--K-max", dest="K_max", type=int, default=None,
                   help="with -K auto: the largest K tried (default 6)")
    p.add_argument("--features", choices=[AUTO], default=None,
                   help="'auto': weight the encoder's feature blocks per task by silhouette")
    p.add_argument("--seed", type=int, default=0, help="K-means seed")
    p.add_argument("--frame", choices=FRAMES, default="task", help="path frame of the encoder")
    p.add_argument("--num-points", type=int, default=32, help="resampled points per path")
    p.add_argument("--pca-dim", type=int, default=None, help="optional PCA components")
    p.add_argument("--global", dest="per_task", action="store_false",
                   help="one K-means over all tasks instead of one per task")
    p.add_argument("--all-demos", dest="success_only", action="store_false",
                   help="fit on failed demos too")
    p.add_argument("--out", default=None, help="where to save the TokenBook (.pt)")
    p.add_argument("--json", default=None, help="where to write the quality report (JSON)")
    p.add_argument("--plot", default=None, help="where to write the 2D PCA plot (PNG)")
    return p


def run(argv: list[str] | None = None) -> dict:
    """Runs the CLI and returns the quality report (which it also prints as a table).

    Example:
        >>> import tempfile
        >>> rep = run(["--suite", "spatial", "--demos-per-task", "4", "-K", "2",
        ...            "--out", tempfile.mkdtemp() + "/b.pt"])  # doctest: +ELLIPSIS
        ### ...
        >>> sorted(rep)
        ['mean', 'per_task']
    """
    args = build_parser().parse_args(argv)
    from ..envs import generate_demos, load_demos

    if args.demos:
        ds = load_demos(args.demos)
    else:
        ds = generate_demos(args.suite or "spatial", args.demos_per_task, seed=args.demo_seed,
                            progress=sys.stderr.isatty())
    encoder = StatePathEncoder(num_points=args.num_points, frame=args.frame, pca_dim=args.pca_dim)
    book = fit_tokens(ds, encoder, K=args.K, per_task=args.per_task, seed=args.seed,
                      success_only=args.success_only, features=args.features, K_max=args.K_max)
    report = cluster_quality(book, ds)
    title = f"{ds.meta.get('suite', '?')}: frame={args.frame}, K={args.K}, seed={args.seed}"
    print(format_quality_table(report, title=title))
    if args.out:
        print(f"saved {book} to {book.save(args.out)}")
    if args.json:
        payload = {"suite": ds.meta.get("suite"), "K": args.K, "seed": args.seed,
                   "encoder": book.encoder_config, **report}
        text = json.dumps(payload, indent=1)
        path = atomic_write(args.json, lambda tmp: Path(tmp).write_text(text))
        print(f"wrote {path}")
    if args.plot:
        print(f"wrote {plot_embeddings(book, ds, args.plot, title=title)}")
    return report


def main(argv: list[str] | None = None) -> None:
    """The ``extoken-tokens`` / ``python -m torchrl_extoken.tokens`` entry point.

    Example:
        >>> main(["--help"])  # doctest: +SKIP
    """
    run(argv)


if __name__ == "__main__":
    main()
