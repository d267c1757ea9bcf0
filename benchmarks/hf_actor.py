"""The transformers policy through the whole loop: its success before and after RL, and its step time.

One cell per seed, on 2 tasks of the embedded ``spatial`` suite:

* expert demos, tokens (K=3), a warm-up SFT of :class:`~torchrl_extoken.modules.HFActor`
  (a tiny randomly initialised Llama built from a config: ``hidden_size`` and
  ``num_layers`` of the scale; nothing is downloaded), its greedy success on the eval
  init states, GRPO with a uniform token per group (``RECIPE_GRPO``), its greedy success
  again;
* one GRPO step's time at batch ``step_B`` (collection on the CPU, the update on
  ``--device``), for the HF policy and for the default
  :class:`~torchrl_extoken.modules.ExTokenActor`, measured in the same cell
  (``benchmarks/device.py``'s ``device_step``).

Each cell's record lands in ``results/hf_actor/<scale>/cells/seed=<s>.json``
(:func:`~torchrl_extoken.recipes.run_cells`), with ``hf_actor.json`` / ``hf_actor.md``
beside them: the table of every finished cell.

Usage::

    python benchmarks/hf_actor.py --scale small --out /tmp/hf_actor   # a smoke run, minutes
    python benchmarks/hf_actor.py --scale medium                      # first numbers
    python benchmarks/hf_actor.py --scale paper --device auto         # the reported size
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from tensordict import TensorDictBase

from torchrl_extoken.envs import get_suite
from torchrl_extoken.evaluation import evaluate
from torchrl_extoken.modules import ExTokenActor, HFActor, word_tokenizer
from torchrl_extoken.recipes import (
    RECIPE_GRPO,
    Grid,
    make_book,
    make_demos,
    run_config,
    write_results,
)
from torchrl_extoken.recipes.cells import cell_out, grid_main
from torchrl_extoken.training import GRPOConfig, chunk_dataset, train_grpo, warmup

sys.path.insert(0, str(Path(__file__).resolve().parent))
from device import device_step  # noqa: E402  (benchmarks/ is not a package)

BENCHMARK = "hf_actor"
TASKS = [0, 1]
#: per scale: demos per task, SFT steps, GRPO steps at B rollouts, eval init states per
#: task, the timed step's batch, the tiny Llama's size, the seeds
SCALES = {
    "small": dict(demos_per_task=4, warmup_steps=20, rl_steps=1, B=8, eval_init_states=2,
                  step_B=8, hidden_size=32, num_layers=2, seeds=[0]),
    "medium": dict(demos_per_task=30, warmup_steps=1000, rl_steps=10, B=64, eval_init_states=20,
                   step_B=128, hidden_size=64, num_layers=2, seeds=[0, 1]),
    "paper": dict(demos_per_task=50, warmup_steps=3000, rl_steps=30, B=128, eval_init_states=50,
                  step_B=512, hidden_size=64, num_layers=2, seeds=[0, 1, 2]),
}


def make_grid(args) -> Grid:
    """One cell per seed of the scale; the rest of the scale is the cells' settings."""
    settings = {k: v for k, v in SCALES[args.scale].items() if k != "seeds"}
    settings.update(suite="spatial", tasks=TASKS, K=3, chunk_size=8, device=args.device)
    return Grid(BENCHMARK, {"seed": SCALES[args.scale]["seeds"]}, settings)


def tiny_hf_actor(s: dict, book, seed: int) -> HFActor:
    """The HF policy of a cell: a randomly initialised Llama of the scale's size."""
    import transformers

    instructions = get_suite(s["suite"]).instructions
    tokenizer = word_tokenizer(instructions)
    config = transformers.LlamaConfig(
        vocab_size=len(tokenizer), hidden_size=s["hidden_size"],
        intermediate_size=2 * s["hidden_size"], num_hidden_layers=s["num_layers"],
        num_attention_heads=4, num_key_value_heads=4, max_position_embeddings=128)
    return HFActor.from_config(config, tokenizer, num_tokens=book, instructions=instructions,
                               chunk_size=s["chunk_size"], decoding="mean", seed=seed)


def _step_times(s: dict, actor) -> dict:
    """One GRPO step of each actor at the same config: uniform tokens, K=3 for both."""
    config = GRPOConfig(rollouts_per_step=s["step_B"], group_size=8, tasks=s["tasks"],
                        tokens="uniform", token_draw="at_reset", device=s["device"],
                        progress=False,
                        **{k: RECIPE_GRPO[k] for k in ("sampling", "noise_std", "epochs",
                                                       "minibatch_size", "lr")}).validate()
    default = ExTokenActor(num_tokens=s["K"], instruction="task_id",
                           num_tasks=config.env.num_tasks, chunk_size=s["chunk_size"], seed=0)
    return {"hf": device_step(config, actor), "extoken": device_step(config, default)}


def make_cell_fn(out: Path, progress):
    """The cell: warm-up, greedy success, GRPO, greedy success, then the step times."""

    def cell(c) -> dict:
        s, seed = c.settings, c.seed
        torch.manual_seed(seed)
        demos = make_demos(s["suite"], s["demos_per_task"], tasks=s["tasks"], seed=seed,
                           progress=progress)
        book = make_book(demos, s["K"], seed=seed)
        actor = tiny_hf_actor(s, book, seed)
        c.scratch.mkdir(parents=True, exist_ok=True)
        data: TensorDictBase = chunk_dataset(demos, s["chunk_size"], tokens=book)
        warmup(actor, data, steps=s["warmup_steps"], batch_size=64, lr=1e-3, seed=seed,
               progress=progress, device=s["device"], checkpoint=c.scratch / "warmup.pt")
        actor.to("cpu")
        ev = dict(tokens="uniform", tasks=s["tasks"], n_init_states=s["eval_init_states"],
                  seed=seed, progress=progress)
        before = evaluate(actor, s["suite"], **ev)
        config = run_config("uniform", ["grpo"], suite=s["suite"], tasks=s["tasks"],
                            steps=s["rl_steps"], rollouts_per_step=s["B"], eval_every=0,
                            seed=seed, device=s["device"], progress=progress,
                            out=str(c.scratch / "grpo"))
        grpo = train_grpo(config, actor)
        actor.to("cpu")
        after = evaluate(actor, s["suite"], **ev)
        return {"success_before": before.mean, "success_after": after.mean,
                "per_task_before": before.per_task(), "per_task_after": after.per_task(),
                "ratio_first": [row.get("losses/ratio_first") for row in grpo.history],
                "parameters": sum(p.numel() for p in actor.parameters()),
                "step": _step_times(s, actor)}

    return cell


def format_table(records: list[dict]) -> str:
    """Markdown: per seed, the HF policy's greedy success and both actors' step time."""
    lines = ["| seed | HF success, warm-up | HF success, after RL | HF step (s) | "
             "ExTokenActor step (s) | B | device |", "|---|---:|---:|---:|---:|---:|---|"]
    for r in records:
        res, step = r["result"], r["result"]["step"]
        lines.append(f"| {r['seed']} | {res['success_before']:.2f} | {res['success_after']:.2f} "
                     f"| {step['hf']['step_s']:.2f} | {step['extoken']['step_s']:.2f} | "
                     f"{r['settings']['step_B']} | {step['hf']['device']} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> list[dict]:
    def add_arguments(parser):
        parser.add_argument("--device", default="cpu",
                            help="where the SFT and the GRPO update run: cpu, cuda, auto")

    holder = {}

    def before_cells(args, parser):
        holder["args"] = args

    records = grid_main(BENCHMARK, make_grid, make_cell_fn, argv,
                        description=__doc__.splitlines()[0], add_arguments=add_arguments,
                        before_cells=before_cells)
    args = holder["args"]
    out = cell_out(BENCHMARK, args)
    table = format_table(records)
    write_results(out, BENCHMARK, {"records": records}, table=table)
    print(table)
    return records


if __name__ == "__main__":
    main()
