"""Selector replay: the selector's REINFORCE on measured outcomes, offline, in seconds.

A ``selector_only`` cell (``benchmarks/selector_learning.py``) spends ~10 minutes of
simulation to learn which of K tokens suits a layout, and the frozen policy's success of
every token on every eval layout is already measured (the reference's 8 sampled rollouts
per (layout, token), ``reference.json``). This script replays that bandit: the library's
own :class:`~torchrl_extoken.training.SelectorTrainer` (the update ``train_grpo`` runs)
learns from outcomes drawn as Bernoulli(``p_k(s)``), with ``p_k(s)`` the reference's
sampled success, so a schedule or lever can be compared over 10 seeds in a minute.

**Protocol.** Per seed, each task's 50 eval layouts are split at random into 25 to learn
on and 25 to score on. A step draws ``budget / G`` groups of the learning half; each
group's G rollouts take the selector's tokens (one per group, or one per rollout, as the
variant says) at its temperature and epsilon; every (group, token) becomes a selector
record (mean success, rollouts), as :func:`~torchrl_extoken.training.token_records`
builds them. The score is ``p_sel``: ``p`` of the selector's argmax token, over the
scoring half; the gap is to the held-out reachable value there (choose the token on 4 of
the 8 rollouts, score it on the other 4). **Primary metric**, the same as the cells':
the fraction of that gap closed at the last step.

**The full-information fit** answers whether the best token is predictable from s0 at all:
the same start selector, fitted by cross-entropy to ``softmax(beta * p(s))`` over every
token of every learning layout (all 8 rollouts per (layout, token), 6,000 rollouts, about
the cells' 5,120) and scored the same way. REINFORCE sees only the tokens it samples.

What the replay leaves out: the learning and scoring layouts are both eval layouts (the
cells learn on the train split and score on all 500 eval layouts), and the outcome of a
token on a layout is the reference's, not a fresh simulation.

Usage::

    python benchmarks/selector_learning.py --reference   # first, once
    python benchmarks/selector_replay.py                  # minutes on one core; resumable
    python benchmarks/make_results.py
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from torchrl_extoken.recipes import default_out
from torchrl_extoken.training import GRPOConfig, SelectorTrainer, config_record
from torchrl_extoken.utils import atomic_write_json

# the sibling benchmark defines the cells' variants and the start; the folder is not a
# package, so it is imported from this file's folder
sys.path.insert(0, str(Path(__file__).resolve().parent))
import selector_learning  # noqa: E402

BENCHMARK = "selector_learning"

#: the cells' variants (selector_learning.py), which the replay also runs
CELLS = {**selector_learning.VARIANTS, **selector_learning.EXTRA_VARIANTS}


def _lever(**overrides) -> dict:
    """A replay-only variant: rollout_state_every5 (per-rollout tokens, same-state
    baseline, T=2, every 5 steps) with ``overrides``."""
    return {**CELLS["rollout_state_every5"], **overrides}


#: the replayed variants: GRPOConfig's selector fields (the missing ones at their
#: defaults); the cells' variants first, then levers one at a time (replay only)
VARIANTS = {
    **{name: CELLS[name] for name in ("paper", "t1_every1", "rollout_state",
                                      "rollout_state_every5", "rollout_state_t1_ep5",
                                      "paper_t1_ep5")},
    "rollout_state_lr3e-4": _lever(selector_lr=3e-4),
    "rollout_state_lr3e-4_ep5": _lever(selector_lr=3e-4, selector_epochs=5),
    "rollout_state_lr3e-4_ep10": _lever(selector_lr=3e-4, selector_epochs=10),
    "rollout_state_ep10": _lever(selector_epochs=10),
    "rollout_state_t1_ep5_lr1e-3": _lever(selector_temperature=1.0, selector_lr=1e-3,
                                          selector_epochs=5),
    "rollout_state_t4_ep5": _lever(selector_temperature=4.0, selector_lr=3e-4,
                                   selector_epochs=5),
    **{name: CELLS[name] for name in ("rollout_state_t1_ep5_eps0.3",
                                      "rollout_state_t1_ep5_entropy")},
    "rollout_state_t1_ep5_eps0.3_entropy": {**CELLS["rollout_state_t1_ep5_eps0.3"],
                                            "selector_entropy_coef": 0.05},
    "rollout_state_t1_ep5_entropy0.1": {**CELLS["rollout_state_t1_ep5_entropy"],
                                        "selector_entropy_coef": 0.1},
}

#: GRPOConfig's selector defaults (the fields a variant may leave out)
DEFAULTS = {name: config_record(GRPOConfig())[name] for name in (
    "token_assignment", "selector_baseline", "selector_temperature", "selector_every",
    "selector_lr", "selector_epochs", "selector_epsilon", "selector_entropy_coef",
    "selector_baseline_decay")}


def eval_observations(tasks: int, init_states: int) -> TensorDict:
    """The initial observation of every eval layout, ``[tasks * init_states]``, task-major."""
    from torchrl_extoken.envs import LiberoLikeEnv

    env = LiberoLikeEnv("spatial", num_envs=tasks * init_states, split="eval",
                        n_init_states=init_states, instruction_key=None)
    task = torch.arange(tasks).repeat_interleave(init_states)
    init = torch.arange(init_states).repeat(tasks)
    env.set_reset_targets(task.tolist(), init.tolist())
    td = env.reset()
    if td["task_id"].flatten().tolist() != task.tolist() or \
            td["init_id"].flatten().tolist() != init.tolist():
        raise RuntimeError("The eval env did not start on the requested layouts.")
    env.close()
    return td.select(("observation", "state"), "task_id").clone()


def split_layouts(task: torch.Tensor, generator: torch.Generator):
    """Each task's layouts in two random halves: (learn, score) index tensors."""
    learn, score = [], []
    perm = torch.randperm(task.numel(), generator=generator)
    for t in task.unique():
        mine = perm[task[perm] == t]
        learn.append(mine[: mine.numel() // 2])
        score.append(mine[mine.numel() // 2:])
    return torch.cat(learn), torch.cat(score)


def argmax_value(selector, obs: TensorDict, table: torch.Tensor) -> float:
    """``table[layout, argmax token]`` averaged over the layouts of ``obs``."""
    with torch.no_grad():
        logits = selector.net(obs.clone()).get(selector.logits_key)
    return float(table.gather(1, logits.argmax(-1, keepdim=True)).mean())


def held_out_reachable(sampled: torch.Tensor) -> torch.Tensor:
    """Per layout: choose the token on one half of the rollouts, score it on the other
    (both ways, averaged); ``sampled`` ``[R, layouts, K]``."""
    half = sampled.shape[0] // 2
    a, b = sampled[:half].mean(0), sampled[half:].mean(0)
    return 0.5 * (b.gather(1, a.argmax(1, keepdim=True)) + a.gather(1, b.argmax(1, keepdim=True)))


def replay(selector, obs, p, sampled, variant: dict, *, seed: int, steps: int, budget: int,
           group_size: int, eval_every: int) -> dict:
    """One replayed selector_only run; returns the p_sel curve on the scoring half."""
    v = {**DEFAULTS, **variant}
    g = torch.Generator().manual_seed(seed)
    task = obs["task_id"].reshape(-1)
    learn, score = split_layouts(task, g)
    selector = copy.deepcopy(selector)
    selector.set_temperature(v["selector_temperature"])
    selector.set_epsilon(v["selector_epsilon"])
    num_tasks = int(task.max()) + 1
    trainer = SelectorTrainer(selector, update_every=v["selector_every"], lr=v["selector_lr"],
                              epochs=v["selector_epochs"], num_tasks=num_tasks,
                              baseline_decay=v["selector_baseline_decay"],
                              entropy_coef=v["selector_entropy_coef"],
                              baseline=v["selector_baseline"], num_tokens=p.shape[1])
    reach = float(held_out_reachable(sampled[:, score]).mean())
    curve = [(0, argmax_value(selector, obs[score], p[score]))]
    per_rollout = v["token_assignment"] == "per_rollout"
    G, groups = group_size, budget // group_size
    group_id = 0
    for step in range(steps):
        layouts = learn[torch.randint(learn.numel(), (groups,), generator=g)]
        draws = G if per_rollout else 1
        start = obs[layouts].unsqueeze(1).expand(groups, draws).reshape(-1).clone()
        torch.manual_seed(int(torch.randint(2 ** 31 - 1, (1,), generator=g)))
        with torch.no_grad():
            token = selector(start)["exploration_token"].reshape(groups, draws)
        token = token.expand(groups, G)
        success = (torch.rand(groups, G, generator=g) < p[layouts].gather(1, token)).float()
        # one record per (group, token): its mean success over the rollouts that had it
        onehot = torch.nn.functional.one_hot(token, p.shape[1]).float()  # [groups, G, K]
        count = onehot.sum(1)
        mean = (onehot * success.unsqueeze(-1)).sum(1) / count.clamp_min(1)
        gi, ki = count.nonzero(as_tuple=True)
        records = obs[layouts[gi]].clone()
        records.set("exploration_token", ki.reshape(-1, 1))
        records.set("reward", mean[gi, ki].reshape(-1, 1))
        records.set("group_id", (group_id + gi).reshape(-1, 1))
        records.set("group_size", count[gi, ki].long().reshape(-1, 1))
        group_id += groups
        trainer.add_records(records)
        trainer.step(step)
        if (step + 1) % eval_every == 0 or step + 1 == steps:
            curve.append((step + 1, argmax_value(selector, obs[score], p[score])))
    start_value, end_value = curve[0][1], curve[-1][1]
    return {"curve": curve, "reachable_held_out": reach, "start": start_value,
            "end": end_value, "gap_closed": (end_value - start_value) / (reach - start_value),
            "worst_dip": min(c[1] for c in curve) - start_value}


def full_information_fit(selector, obs, p, sampled, *, seed: int, steps: int = 200,
                         lr: float = 1e-3, beta: float = 10.0) -> dict:
    """The start selector fitted to softmax(beta * p) on every token of the learning half."""
    g = torch.Generator().manual_seed(seed)
    learn, score = split_layouts(obs["task_id"].reshape(-1), g)
    selector = copy.deepcopy(selector)
    start = argmax_value(selector, obs[score], p[score])
    reach = float(held_out_reachable(sampled[:, score]).mean())
    target = torch.softmax(beta * p[learn], -1)
    optim = torch.optim.Adam(selector.net.parameters(), lr=lr)
    x = obs[learn]
    for _ in range(steps):
        logits = selector.net(x.clone()).get(selector.logits_key)
        loss = -(target * torch.log_softmax(logits, -1)).sum(-1).mean()
        optim.zero_grad()
        loss.backward()
        optim.step()
    end = argmax_value(selector, obs[score], p[score])
    return {"start": start, "end": end, "reachable_held_out": reach,
            "gap_closed": (end - start) / (reach - start)}


def _summary(runs: list[dict]) -> dict:
    t = torch.tensor([r["gap_closed"] for r in runs])
    d = torch.tensor([r["end"] - r["start"] for r in runs])
    return {"gap_closed_mean": float(t.mean()),
            "gap_closed_se": float(t.std() / len(runs) ** 0.5) if len(runs) > 1 else None,
            "p_sel_gain_mean": float(d.mean()),
            "worst_dip": min(r.get("worst_dip", 0.0) for r in runs),
            "seeds_below_start": int(sum(r["end"] < r["start"] for r in runs))}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=None, help="the selector_learning results folder "
                        "(default: results/selector_learning/small)")
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--variants", default=None, help="comma-separated (default: all)")
    parser.add_argument("--force", action="store_true",
                        help="replay every variant again (default: keep those in replay.json)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(default_out(BENCHMARK, "small") if args.out is None else args.out)
    ref = json.loads((out / "reference.json").read_text())
    s = selector_learning.SCALES["small"]
    sampled = torch.tensor(ref["sampled"]).float()  # [rollouts, K, tasks, init states]
    n_rollouts, n_tokens, n_tasks, n_init = sampled.shape
    sampled = sampled.permute(0, 2, 3, 1).reshape(n_rollouts, n_tasks * n_init, n_tokens)
    p = sampled.mean(0)
    obs = eval_observations(n_tasks, n_init)
    selector = selector_learning.load_start().selector
    names = list(VARIANTS) if args.variants is None else args.variants.split(",")
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise ValueError(f"Unknown variant(s) {unknown}; expected some of {list(VARIANTS)}.")
    seeds = list(range(args.seeds))
    began = time.time()
    protocol = {"seeds": seeds, "steps": s["steps"], "budget": s["budget"], "group_size": 8,
                "learn_score_split": "25/25 eval layouts per task",
                "outcomes": "Bernoulli(p_k(s)), p from reference.json's sampled rollouts"}
    path = out / "replay.json"
    record = {"protocol": protocol, "variants": {}, "wall_time": 0.0}
    if path.exists() and not args.force:
        # resumable: a variant already replayed with the same protocol and settings is kept
        saved = json.loads(path.read_text())
        if saved["protocol"] == protocol:
            record = saved
    for name in names:
        kept = record["variants"].get(name)
        if kept is not None and kept["settings"] == VARIANTS[name]:
            continue
        runs = [replay(selector, obs, p, sampled, VARIANTS[name], seed=sd, steps=s["steps"],
                       budget=s["budget"], group_size=8, eval_every=s["eval_every"])
                for sd in seeds]
        record["variants"][name] = {"settings": VARIANTS[name], **_summary(runs),
                                    "runs": runs}
        m = record["variants"][name]
        print(f"{name:32s} gap closed {m['gap_closed_mean']:+.2f} (se {m['gap_closed_se']:.2f}), "
              f"p_sel {m['p_sel_gain_mean']:+.3f}, worst dip {m['worst_dip']:+.3f}", flush=True)
        atomic_write_json(path, record)
    if "full_information_fit" not in record:
        fits = [full_information_fit(selector, obs, p, sampled, seed=sd) for sd in seeds]
        record["full_information_fit"] = {**_summary(fits), "runs": fits,
                                          "settings": {"steps": 200, "lr": 1e-3, "beta": 10.0}}
    print(f"full-information fit: gap closed "
          f"{record['full_information_fit']['gap_closed_mean']:+.2f}", flush=True)
    # the variants in VARIANTS order, whichever run replayed them
    record["variants"] = {k: record["variants"][k] for k in VARIANTS if k in record["variants"]}
    record["wall_time"] = record.get("wall_time", 0.0) + time.time() - began
    atomic_write_json(path, record)
    print(f"wrote {path}")
    return record


if __name__ == "__main__":
    main()
