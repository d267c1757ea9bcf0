"""The ``Stacks`` section: the stacks users bring, from the non-cell benchmarks' result files.

Four parts, each read from one benchmark's JSON under the records' folder, each "Not
measured yet" while its file is absent:

* the device benchmark (``device/device.json``, ``benchmarks/device.py``): one GRPO
  step's time split into collection, update and weight sync, per device;
* demos from files (``demo_files/demo_files.json``, ``benchmarks/demo_files.py``): demos
  written and read back in each file format, the tokens' NMI against the modes the file
  carries, and whether the labels equal those of the demos in memory;
* the transformers policy (``hf_actor/<scale>/hf_actor.json``, ``benchmarks/hf_actor.py``,
  the largest scale present): its success before and after RL, and its step time beside
  ``ExTokenActor``'s;
* the auto rule (``auto_tokens/auto_tokens.json``, ``benchmarks/auto_tokens.py``): NMI per
  suite and on the held-out task, beside K=3.
"""

from __future__ import annotations

from torchrl_extoken.recipes.cells import SCALES

from .context import NA, Context, fmt, md_table, rate, result_file

#: the size ``benchmarks/device.py`` reports by default
DEVICE_B = 512
#: the devices the device table always shows a row for
DEVICES = ("cpu", "cuda")


def _not_measured(label: str, command: str) -> list[str]:
    return [f"Not measured yet: no `{label}` (`{command}` writes it)."]


def _source(label: str, command: str | None, fingerprint: str | None) -> str:
    return (f"Read from `{label}`, written by `{command or NA}` "
            f"(source {fingerprint or NA}).")


def device_part(ctx: Context) -> list[str]:
    """The device table: per device, collect / update / sync / step seconds."""
    payload, label = result_file(ctx, "device/device.json")
    if payload is None:
        return _not_measured(label, "python benchmarks/device.py")
    c = payload["config"]
    lines = [_source(label, payload.get("command"), payload.get("fingerprint")), "",
             f"One GRPO step at B={c['B']} (G={c['G']}, collector {c['collector']}, "
             f"{c['num_workers']} workers, {c['epochs']} epochs of minibatch "
             f"{c['minibatch_size']}): the envs and the collection on the CPU, the update on "
             "the device."
             + (f" The benchmark's size is B={DEVICE_B}; this file holds B={c['B']}."
                if c["B"] != DEVICE_B else ""), ""]
    by_type = {}
    for row in payload["rows"]:
        by_type.setdefault(row["device"].split(":")[0], []).append(row)
    rows = []
    for device in sorted(set(DEVICES) | set(by_type), key=lambda d: (d not in DEVICES, d)):
        for row in by_type.get(device, []):
            name = row["device"] + (f" ({payload['gpu']})" if device == "cuda"
                                    and payload.get("gpu") else "")
            rows.append([name, fmt(row["collect_s"], 2), fmt(row["update_s"], 2),
                         fmt(row["sync_s"], 3), fmt(row["step_s"], 2), str(row["decisions"])])
        if device not in by_type:
            rows.append([device, "not run: no GPU was lent" if device == "cuda" else "not run",
                         NA, NA, NA, NA])
    return lines + md_table(["device", "collect (s)", "update (s)", "weight sync (s)",
                             "step (s)", "decisions"], rows)


def demo_files_part(ctx: Context) -> list[str]:
    """Per suite and file format: demos read, read time, NMI, labels against memory."""
    payload, label = result_file(ctx, "demo_files/demo_files.json")
    if payload is None:
        return _not_measured(label, "python benchmarks/demo_files.py")
    c = payload["config"]
    methods = list(c["methods"])
    lines = [_source(label, payload.get("command"), payload.get("source_sha1")), "",
             f"Suites {', '.join(c['suites'])}: {c['demos_per_task']} expert demos per task "
             f"(seed {c['seed']}) written in each format and read back; tokens fitted on each "
             "read, NMI (mean over tasks) against the modes the file carries. A file holds "
             "no task frame: the reader takes the layout's first object's start and no goal, "
             "where the suite uses the manipulated object's start and the direction to its "
             "goal, so the embeddings, and with them the tokens, can differ from those of the "
             "demos in memory.", ""]

    def yes(flag) -> str:
        return "yes" if flag else "no"

    rows = [[r["suite"], r["format"], str(r["demos"]), str(r["tasks"]), fmt(r["read_s"], 2),
             yes(r["modes_equal"]), yes(r["frame_equal"]),
             *(fmt(r["nmi"][m]) for m in methods),
             *(yes(r["labels_equal"][m]) for m in methods)] for r in payload["rows"]]
    return lines + md_table(["suite", "format", "demos", "tasks", "read (s)",
                             "modes read = true", "task frames = suite's",
                             *(f"NMI {m}" for m in methods),
                             *(f"labels {m} = in memory" for m in methods)], rows)


def _hf_actor_file(ctx: Context) -> tuple[dict | None, str, str | None]:
    """The largest scale's ``hf_actor.json`` (scales in :data:`SCALES` order)."""
    found = None, result_file(ctx, "hf_actor/<scale>/hf_actor.json")[1], None
    for scale in SCALES:
        payload, label = result_file(ctx, f"hf_actor/{scale}/hf_actor.json")
        if payload is not None:
            found = payload, label, scale
    return found


def hf_actor_part(ctx: Context) -> list[str]:
    """The HF policy's greedy success before and after RL, and both actors' step time."""
    payload, label, scale = _hf_actor_file(ctx)
    if payload is None:
        return _not_measured(label, "python benchmarks/hf_actor.py --scale medium")
    records = sorted(payload["records"], key=lambda r: r["seed"])
    if not records:
        return [f"Not measured yet: `{label}` holds no finished cell."]
    p = records[0]["provenance"]
    s = records[0]["settings"]
    lines = [_source(label, p.get("command"), p.get("source_fingerprint")), "",
             f"Scale `{scale}`: {s['suite']} tasks {s['tasks']}, a {s['num_layers']}-layer "
             f"Llama of hidden size {s['hidden_size']} (randomly initialised), "
             f"{s['warmup_steps']} warm-up steps on {s['demos_per_task']} demos per task, then "
             f"{s['rl_steps']} GRPO step{'s' * (s['rl_steps'] != 1)} of B={s['B']}; greedy "
             f"success on {s['eval_init_states']} eval init states per task. Step time: one "
             "GRPO step at "
             f"B={s['step_B']}, each actor at the same config, back to back in one cell "
             "(compare the two within a row: cells may run beside other jobs).", ""]
    rows = []
    for r in records:
        res, step = r["result"], r["result"]["step"]
        rows.append([str(r["seed"]), fmt(res["success_before"]), fmt(res["success_after"]),
                     fmt(step["hf"]["step_s"], 2), fmt(step["extoken"]["step_s"], 2),
                     str(res["parameters"]), step["hf"]["device"]])
    if len(records) > 1:
        rows.append(["mean [95% t]", rate([r["result"]["success_before"] for r in records]),
                     rate([r["result"]["success_after"] for r in records]), "", "", "", ""])
    return lines + md_table(["seed", "HF success, warm-up", "HF success, after RL",
                             "HF step (s)", "ExTokenActor step (s)", "HF parameters",
                             "device"], rows)


def auto_tokens_part(ctx: Context) -> list[str]:
    """The auto rule's NMI per suite and on the held-out task, beside K=3."""
    payload, label = result_file(ctx, "auto_tokens/auto_tokens.json")
    if payload is None:
        return _not_measured(label, "python benchmarks/auto_tokens.py")
    c = payload["config"]
    tol = payload["tolerance"]
    lines = [_source(label, payload.get("command"), payload.get("source_sha1")), "",
             f"NMI of per-task tokens against the true modes, {c['demos_per_task']} demos per "
             f"task, seed {c['seed']}; `auto` is `K=\"auto\", features=\"auto\"` (K_max "
             f"{c['K_max']}). Target: `auto` within {fmt(tol, 2)} of `K=3` on every suite "
             "that has one. The held-out task was kept out of the rule's tuning.", ""]

    def row(name: str, res: dict, target: dict | None) -> list[str]:
        k3, auto = res["K=3"]["nmi"], res["auto"]["nmi"]
        verdict = "n/a" if target is None else "met" if target["met"] else "missed"
        return [name, str(len(res["auto"]["per_task"])), fmt(k3), fmt(auto),
                fmt(auto - k3), verdict]

    rows = [row(suite, payload["results"][suite], payload["targets"].get(suite))
            for suite in c["suites"] if suite in payload["results"]]
    held = payload.get("held_out_task")
    if held and "results" in held:
        rows.append(row(f"{held['name']} (not ours, not tuned on)", held["results"], None))
    return lines + md_table(["suite", "tasks", "K=3", "auto", "auto - K=3", "target"], rows)


#: the parts, in page order: title -> (the file it reads, under the records' folder; its renderer)
PARTS = {
    "Device: one GRPO step, collection and update": ("device/device.json", device_part),
    "Demos from files": ("demo_files/demo_files.json", demo_files_part),
    "A transformers policy (HFActor)": ("hf_actor/<scale>/hf_actor.json", hf_actor_part),
    "Tokens on a new task: the auto rule": ("auto_tokens/auto_tokens.json", auto_tokens_part),
}


def stacks(ctx: Context) -> list[str]:
    """The section's lines: each part under its heading, from its result file.

    Raises:
        ValueError: a result file lacks an entry its part reads (naming the file and the
            entry).
    """
    lines = ["The stacks users bring: their GPU, their demo files, a transformers policy, "
             "and tokens on a task no one here tuned on. Each part is read from its "
             "benchmark's result file.", ""]
    for title, (file, part) in PARTS.items():
        try:
            body = part(ctx)
        except KeyError as e:
            raise ValueError(f"Stacks, {title!r}: the result file {file} has no entry {e} "
                             "that the part reads.") from e
        lines += [f"### {title}", "", *body, ""]
    return lines
