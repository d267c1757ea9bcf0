"""The page: every section in order, the provenance lines, the README blocks, and the
command line of ``benchmarks/make_results.py``.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

from torchrl_extoken.recipes.cells import SCALES, load_cells
from torchrl_extoken.utils import atomic_write

from .context import Context, fmt
from .coverage import coverage
from .diversity import diversity
from .fewshot import RULE as FEWSHOT_RULE
from .fewshot import fewshot
from .k_ablation import k_ablation
from .recap import recap
from .rl_climb import rl_climb
from .sample_efficiency import sample_efficiency
from .selector_learning import selector_learning
from .stacks import stacks

#: the ``--help`` text
DESCRIPTION = ("Builds benchmarks/RESULTS.md and its plots from the benchmark cell "
               "records alone.")

#: the sections, in page order: benchmark name -> title
SECTIONS = {
    "rl_climb": "RL that climbs",
    "sample_efficiency": "Sample efficiency",
    "diversity": "Diversity of rollout groups",
    "coverage": "Coverage",
    "k_ablation": "Number of tokens K",
    "selector_learning": "Selector learning (selector_only)",
    "recap": "RECAP against GRPO at equal interactions",
}
#: sections that render every scale (the screen and the confirmation)
ALL_SCALES = {"rl_climb"}
#: a benchmark's scales that are sections of their own, before its main section (which
#: then reports the largest of its other scales): (benchmark, scale) -> title
SCALE_SECTIONS = {("sample_efficiency", "fewshot"):
                  "Sample efficiency where RL climbs: the few-shot start"}
#: the page written when ``--out`` is left out; it also updates the README's blocks
DEFAULT_OUT = Path(__file__).parents[1] / "RESULTS.md"

RENDERERS = {"rl_climb": rl_climb, "sample_efficiency": sample_efficiency, "diversity": diversity,
             "coverage": coverage, "k_ablation": k_ablation,
             "selector_learning": selector_learning, "recap": recap}

#: the sections read from non-cell benchmarks' result files, after the cell sections, in
#: page order: name -> title
FILE_SECTIONS = {"stacks": "Stacks"}
#: a file section's renderer: ``renderer(ctx) -> lines``, reading its JSON under ``ctx.results``
FILE_RENDERERS = {"stacks": stacks}
#: cell benchmarks whose records a file section shows (from the table file beside them)
FILE_SECTION_BENCHMARKS = {"stacks": ("hf_actor",)}


# ---------------------------------------------------------------- page


def _largest_scale(cells: list[dict]) -> tuple[str, list[str]]:
    present = sorted({c["scale"] for c in cells}, key=lambda s: SCALES.index(s)
                     if s in SCALES else len(SCALES))
    return present[-1], present


def _provenance(cells: list[dict]) -> list[str]:
    def distinct(get):
        return ", ".join(sorted({str(get(c)) for c in cells}))

    return [
        f"- code: `torchrl_extoken` source {distinct(lambda c: c['provenance']['source_fingerprint'])}; "
        f"torch {distinct(lambda c: c['provenance']['versions'].get('torch'))}, "
        f"torchrl {distinct(lambda c: c['provenance']['versions'].get('torchrl'))}",
        f"- machines: {distinct(lambda c: c['provenance']['machine'].get('gpu') or 'CPU')}; "
        f"cell wall time {fmt(sum(c['wall_time_s'] for c in cells), 1)} s in all",
        f"- finished: {min(c['provenance']['finished_at'] for c in cells)} to "
        f"{max(c['provenance']['finished_at'] for c in cells)}",
        f"- commands: {distinct(lambda c: '`' + c['provenance']['command'] + '`')}",
    ]


def t2_step_seconds(rl_climb_cells: list[dict]) -> float | None:
    """This machine's B=512 step: the fastest of #31's T2 cells (GRPO@512, few-shot start),
    the one least slowed by other jobs (the strictest scale for the cost target)."""
    steps = [c["result"]["step_seconds"] for c in rl_climb_cells
             if c["params"].get("start") == "fewshot" and c["params"].get("lever") == "v1"
             and c["params"].get("protocol") == "held_out"]
    return min(steps) if steps else None


def _scale_section(cells: list[dict], title: str, bench: str, scale: str, ctx: Context,
                   by_benchmark: dict) -> list[str]:
    lines = [f"## {title} (`{bench}`, scale `{scale}`)", ""]
    if not cells:
        ctx.blocks[scale] = [f"Few-shot verdict (#33): no `{bench}` cells at scale `{scale}` "
                             "yet."]
        # the rule is on the page before the grid's first cell, as #33 asks
        return lines + [*FEWSHOT_RULE, "", f"The grid has not started: no `{bench}` cell "
                        f"records at scale `{scale}` yet.", ""]
    lines += [f"{len(cells)} cells, seeds {sorted({c['seed'] for c in cells})}.", ""]
    medium = [c for c in by_benchmark.get(bench, []) if c["scale"] == "medium"]
    lines += fewshot(cells, ctx, t2_step_seconds(by_benchmark.get("rl_climb", [])), medium)
    return lines + ["", *_provenance(cells), ""]


def render(records: list[dict], ctx: Context, results_label: str) -> str:
    """The Markdown page for ``records``, then the file sections (read under
    ``ctx.results``); writes the plots through ``ctx``."""
    by_benchmark = defaultdict(list)
    for r in records:
        by_benchmark[r["benchmark"]].append(r)
    lines = ["# Benchmark results", "",
             f"Generated by `python benchmarks/make_results.py` from the cell records under "
             f"`{results_label}` (`**/cells/*.json`), and the Stacks section from the result "
             "files it names; do not edit by hand. Intervals are "
             "two-sided 95% Student-t intervals over seeds (a single seed gives a degenerate "
             "one).", ""]
    for bench, title in SECTIONS.items():
        for (owner, scale), own_title in SCALE_SECTIONS.items():
            own = sorted((c for c in by_benchmark.get(bench, []) if (owner, c["scale"]) ==
                          (bench, scale)), key=lambda c: c["name"])
            if owner == bench:
                lines += _scale_section(own, own_title, bench, scale, ctx, by_benchmark)
        lines += [f"## {title} (`{bench}`)", ""]
        cells = [c for c in by_benchmark.get(bench, [])
                 if (bench, c["scale"]) not in SCALE_SECTIONS]
        if not cells:
            lines += [f"No results yet: no `{bench}` cell records.", ""]
            continue
        scale, present = _largest_scale(cells)
        if bench not in ALL_SCALES:
            cells = sorted((c for c in cells if c["scale"] == scale), key=lambda c: c["name"])
        others = [s for s in present if s != scale and bench not in ALL_SCALES]
        scale_line = [f"Scale `{scale}`: {len(cells)} cells, seeds "
                      f"{sorted({c['seed'] for c in cells})}"
                      + (f" (also recorded at: {', '.join(others)}; not shown)" if others
                         else "") + ".", ""]
        body = RENDERERS[bench](cells, ctx)
        # a section over every scale opens with its own summary line; its table says the scale
        lines += body if bench in ALL_SCALES else scale_line + body
        lines += ["", *_provenance(cells), ""]
    for name, title in FILE_SECTIONS.items():
        lines += [f"## {title}", "", *FILE_RENDERERS[name](ctx)]
        lines += [""] if lines[-1] else []
    shown = set(SECTIONS).union(*FILE_SECTION_BENCHMARKS.values())
    unknown = sorted(set(by_benchmark) - shown)
    if unknown:
        lines += ["## Other records", "",
                  *(f"- `{b}`: {len(by_benchmark[b])} cells (no section renders it)"
                    for b in unknown), ""]
    return "\n".join(lines).rstrip("\n") + "\n"


def write_headline(readme: Path, lines: list[str], name: str = "headline",
                   empty: str = "No sample-efficiency records yet.") -> None:
    """Replaces the README's block between the ``<!-- name:start -->`` and
    ``<!-- name:end -->`` markers (atomic; no markers: no-op)."""
    if not readme.is_file():
        return
    start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    text = readme.read_text()
    if start not in text or end not in text:
        return
    head, rest = text.split(start, 1)
    _, tail = rest.split(end, 1)
    body = lines or [empty]
    new = head + start + "\n" + "\n".join(body) + "\n" + end + tail
    if new != text:
        atomic_write(readme, lambda tmp: Path(tmp).write_text(new))


def main(argv=None) -> Path:
    """Writes the page and its plots; returns the page's path.

    Args:
        argv: the command line (None: ``sys.argv``); ``--help`` lists the options.

    Example:
        >>> main(["--results", "results", "--out", "/tmp/report/RESULTS.md"])  # doctest: +SKIP
    """
    parser = argparse.ArgumentParser(description=DESCRIPTION)
    parser.add_argument("--results", default="results", help="folder searched for cells/*.json")
    parser.add_argument("--out", default=str(DEFAULT_OUT))
    parser.add_argument("--threshold", type=float, default=None,
                        help="success level for interactions-to-threshold (default: the "
                             "reference method's final success at its largest budget)")
    parser.add_argument("--window", type=int, default=1,
                        help="trailing mean over this many evaluations before the threshold test")
    parser.add_argument("--readme", default=None,
                        help="README whose headline block (between the headline:start and "
                             "headline:end comments) gets the sample-efficiency verdict and "
                             "table (default: the repository's README when --out is the "
                             "default RESULTS.md, else none)")
    parser.add_argument("--reference", default="grpo",
                        help="the sample-efficiency method the ratios compare against")
    args = parser.parse_args(argv)
    out = Path(args.out)
    ctx = Context(out.parent / "plots", "plots", args.threshold, args.window, args.reference,
                  results=Path(args.results))
    records = load_cells(args.results)
    page = render(records, ctx, Path(args.results).as_posix())
    # a section that lost its records must not keep showing an old figure
    if ctx.plots.is_dir():
        for png in ctx.plots.glob("*.png"):
            if png not in ctx.written and png.name.startswith(tuple(SECTIONS)):
                png.unlink()
    atomic_write(out, lambda tmp: Path(tmp).write_text(page))
    readme = args.readme
    if readme is None and out.resolve() == DEFAULT_OUT.resolve():
        readme = DEFAULT_OUT.parents[1] / "README.md"
    if readme:
        fewshot_lines = [x for line in ctx.blocks.get("fewshot", []) for x in (line, "")]
        write_headline(Path(readme), fewshot_lines + ctx.headline if ctx.headline
                       else fewshot_lines)
        write_headline(Path(readme), ctx.blocks.get("recap", []), "recap",
                       "No RECAP records yet.")
    print(f"wrote {out} ({len(records)} cell records, {len(ctx.written)} plots)", file=sys.stderr)
    return out

