"""Demos read from each file format users have, and the tokens fitted on them.

Per suite (default ``spatial`` and ``goal``), ``--demos-per-task`` expert demos per task
from :func:`~torchrl_extoken.envs.generate_demos` are written out and read back in each
format:

* ``hdf5 (LIBERO)``: :func:`~torchrl_extoken.envs.demos_to_hdf5`, one file per task, one
  observation row per state;
* ``hdf5 (robomimic)``: the same with robomimic's ``next_obs`` layout;
* ``lerobot v3.0``: :func:`~torchrl_extoken.envs.demos_to_lerobot`, the frames over two
  parquet files;

read with :func:`~torchrl_extoken.envs.demos_from_hdf5` /
:func:`~torchrl_extoken.envs.demos_from_lerobot`, the state split into named
observation keys as a file holds it. Tokens are fitted on every read (``K=3`` and the
auto rule, ``K="auto", features="auto"``) and on the demos in memory, and scored by
:func:`~torchrl_extoken.tokens.cluster_quality` against the modes the file carries (the
demo attribute ``mode`` in HDF5, the ``mode`` column in LeRobot). Recorded per suite and
format: demos, tasks, write and read seconds, whether the modes read equal the true ones,
whether the task frames (``frame_origin``, ``frame_yaw``) equal the suite's (a file holds
no frame: the reader takes the layout's first object's start and no goal, the suite the
manipulated object's start and the direction to its goal),
each method's mean NMI, and whether its labels equal those of the demos in memory, demo
for demo.

Writes ``--out/demo_files.json`` and ``--out/demo_files.md`` atomically, and prints a
progress line per suite and format.

Usage::

    python benchmarks/demo_files.py                 # 30 demos per task, spatial and goal
    python benchmarks/demo_files.py --suites spatial --demos-per-task 6 --out /tmp/demo_files
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from torchrl_extoken.envs import (
    SUITE_STATE_LAYOUT,
    demos_from_hdf5,
    demos_from_lerobot,
    demos_to_hdf5,
    demos_to_lerobot,
    generate_demos,
)
from torchrl_extoken.envs.suite.suites import SUITES
from torchrl_extoken.recipes import command_line, source_fingerprint, versions, write_results
from torchrl_extoken.tokens import AUTO, nmi_against_modes

#: the state split into named observation keys, as a file holds it
OBS_KEYS = {"ee_pos": slice(0, 3), "gripper_states": slice(3, 4), "object_states": slice(4, None)}
#: method name -> fit_tokens keyword arguments
METHODS = {"K=3": {"K": 3}, "auto": {"K": AUTO, "features": AUTO}}
#: the formats, in table order
FORMATS = ("hdf5 (LIBERO)", "hdf5 (robomimic)", "lerobot v3.0")


def write_and_read(demos, fmt: str, folder: Path) -> tuple:
    """Writes ``demos`` in format ``fmt`` under ``folder`` and reads them back.

    Returns:
        ``(read demos, write seconds, read seconds)``.
    """
    max_steps = demos.meta["max_steps"]
    start = time.perf_counter()
    if fmt == "lerobot v3.0":
        root = demos_to_lerobot(demos, folder / "lerobot", files=2)
    elif fmt in ("hdf5 (LIBERO)", "hdf5 (robomimic)"):
        files = demos_to_hdf5(demos, folder / "hdf5", obs_keys=OBS_KEYS,
                              next_obs=fmt == "hdf5 (robomimic)")
    else:
        raise ValueError(f"Unknown format {fmt!r}; expected one of {FORMATS}.")
    written = time.perf_counter()
    if fmt == "lerobot v3.0":
        read = demos_from_lerobot(root, SUITE_STATE_LAYOUT, mode_key="mode", max_steps=max_steps)
    else:
        read = demos_from_hdf5(files, SUITE_STATE_LAYOUT, state_keys=list(OBS_KEYS),
                               max_steps=max_steps)
    return read, written - start, time.perf_counter() - written


def _labels(scored: dict) -> dict:
    return {name: torch.as_tensor(r["book"].labels) for name, r in scored.items()}


def run(args) -> dict:
    """Every suite and format; the payload of ``demo_files.json``."""
    start = time.perf_counter()
    rows = []
    for suite in args.suites:
        demos = generate_demos(suite, args.demos_per_task, seed=args.seed, progress=False)
        memory = nmi_against_modes(demos, METHODS, seed=args.seed)
        print(f"{suite:8s} {'in memory':17s} {len(demos)} demos  NMI "
              + "  ".join(f"{m} {r['nmi']:.3f}" for m, r in memory.items()), flush=True)
        rows.append({"suite": suite, "format": "in memory", "demos": len(demos),
                     "tasks": len(set(demos.td["task_id"].tolist())), "write_s": None,
                     "read_s": None, "modes_equal": True, "frame_equal": True,
                     "nmi": {m: r["nmi"] for m, r in memory.items()},
                     "labels_equal": dict.fromkeys(METHODS, True)})
        memory_labels = _labels(memory)
        for fmt in FORMATS:
            with tempfile.TemporaryDirectory() as tmp:
                read, write_s, read_s = write_and_read(demos, fmt, Path(tmp))
                scored = nmi_against_modes(read, METHODS, seed=args.seed)
            labels = _labels(scored)
            row = {"suite": suite, "format": fmt, "demos": len(read),
                   "tasks": len(set(read.td["task_id"].tolist())), "write_s": write_s,
                   "read_s": read_s,
                   "modes_equal": bool(torch.equal(read.td["mode"], demos.td["mode"])),
                   "frame_equal": all(torch.equal(read.td[k], demos.td[k])
                                      for k in ("frame_origin", "frame_yaw")),
                   "nmi": {m: r["nmi"] for m, r in scored.items()},
                   "labels_equal": {m: bool(torch.equal(labels[m], memory_labels[m]))
                                    for m in METHODS}}
            rows.append(row)
            print(f"{suite:8s} {fmt:17s} {row['demos']} demos  read {read_s:.2f} s  NMI "
                  + "  ".join(f"{m} {v:.3f}" for m, v in row["nmi"].items())
                  + f"  labels = in memory: {row['labels_equal']}", flush=True)
    payload = {"benchmark": "demo_files", "command": command_line(),
               "config": {"suites": list(args.suites), "demos_per_task": args.demos_per_task,
                          "seed": args.seed, "formats": list(FORMATS), "methods": METHODS},
               "rows": rows, "seconds": round(time.perf_counter() - start, 1),
               "versions": versions(), "source_sha1": source_fingerprint()}
    write_results(args.out, "demo_files", payload, table=format_table(payload))
    return payload


def format_table(payload: dict) -> str:
    """Markdown: per suite and format, the demos read, their read time and the tokens' NMI."""
    methods = list(payload["config"]["methods"])
    lines = [f"{payload['config']['demos_per_task']} demos per task, seed "
             f"{payload['config']['seed']}; NMI against the modes the file carries.", "",
             "| suite | format | demos | tasks | read (s) | modes read = true | "
             "task frames = suite's | "
             + " | ".join(f"NMI {m}" for m in methods) + " | "
             + " | ".join(f"labels {m} = in memory" for m in methods) + " |",
             "|---|---|---:|---:|---:|---|---|" + "---:|" * len(methods) + "---|" * len(methods)]
    for r in payload["rows"]:
        read = "n/a" if r["read_s"] is None else f"{r['read_s']:.2f}"
        lines.append(f"| {r['suite']} | {r['format']} | {r['demos']} | {r['tasks']} | {read} | "
                     f"{'yes' if r['modes_equal'] else 'no'} | "
                     f"{'yes' if r['frame_equal'] else 'no'} | "
                     + " | ".join(f"{r['nmi'][m]:.3f}" for m in methods) + " | "
                     + " | ".join("yes" if r["labels_equal"][m] else "no" for m in methods)
                     + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--suites", nargs="*", default=["spatial", "goal"], choices=list(SUITES))
    p.add_argument("--demos-per-task", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="results/demo_files")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    payload = run(args)
    print(format_table(payload))
    return payload


if __name__ == "__main__":
    main()
