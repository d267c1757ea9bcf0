"""Env throughput on Meta-World push-v3: bare gym ``env.step`` against the contract env.

Needs the ``[metaworld]`` extra (``pip install -e ".[metaworld]"``). With random actions
in ``[-1, 1]^4``, each of ``--rounds`` interleaved rounds times:

1. ``bare_one``: ``steps * N`` bare ``env.step`` calls on one gym push-v3 env (Meta-World's
   goal-observable class behind :class:`~torchrl_extoken.envs.adapters.metaworld.SeededMetaWorldEnv`,
   reset when it reaches Meta-World's 500-step cap);
2. ``bare_n``: the same number of calls spread over ``N`` such envs in turn (the work of
   the batched env without TorchRL);
3. ``contract``: ``steps`` batched steps (``step_and_maybe_reset``) of
   :func:`~torchrl_extoken.envs.adapters.metaworld.make_metaworld_env` with ``N`` sub-envs (a
   TorchRL ``SerialEnv`` of ``GymWrapper`` envs, one process).

Rates are env-steps/s (sub-env steps), medians over the rounds; interleaving keeps a
shared machine's load changes from favouring one of them. Writes
``results/metaworld_throughput.json`` and ``.md`` atomically (temporary file, then
``os.replace``, by :func:`~torchrl_extoken.recipes.write_results`).

Usage::

    python benchmarks/metaworld_throughput.py [--num-envs 8] [--rounds 5] [--steps 40]
        [--out results]
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

import numpy as np
import torch

from torchrl_extoken.envs.adapters.metaworld import (
    MAX_PATH_LENGTH,
    make_metaworld_env,
    metaworld_task_env,
)
from torchrl_extoken.recipes import versions, write_results

TASK = "push-v3"


def _bare_steps(envs, counts, actions) -> float:
    """Steps ``envs`` in turn with ``actions`` ``[steps, len(envs), 4]``; returns seconds."""
    t0 = time.perf_counter()
    for a in actions:
        for j, (env, aj) in enumerate(zip(envs, a)):
            if counts[j] >= MAX_PATH_LENGTH:
                env.reset()
                counts[j] = 0
            env.step(aj)
            counts[j] += 1
    return time.perf_counter() - t0


def throughput(num_envs: int, rounds: int, steps: int, seed: int) -> dict:
    """env-steps/s of a bare gym loop (1 and N envs) and of the contract env, interleaved."""
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    env = make_metaworld_env([TASK], num_envs, seed=seed)
    env.set_seed(seed)
    torch.manual_seed(seed)
    td = env.reset()  # makes the sub-envs' Meta-World envs (lazily, at their first reset)
    build_s = time.perf_counter() - t0
    one = [metaworld_task_env(TASK)]
    many = [metaworld_task_env(TASK) for _ in range(num_envs)]
    for k, e in enumerate(one + many):
        e.reset(seed=k)
    count_one, count_many = [0], [0] * num_envs
    rates: dict[str, list[float]] = {"bare_one": [], "bare_n": [], "contract": []}
    for _ in range(rounds):
        actions = rng.uniform(-1, 1, (steps * num_envs, 1, 4))
        rates["bare_one"].append(steps * num_envs / _bare_steps(one, count_one, actions))
        actions = rng.uniform(-1, 1, (steps, num_envs, 4))
        rates["bare_n"].append(steps * num_envs / _bare_steps(many, count_many, actions))
        t0 = time.perf_counter()
        for _ in range(steps):
            td = env.rand_action(td)
            _, td = env.step_and_maybe_reset(td)
        rates["contract"].append(steps * num_envs / (time.perf_counter() - t0))
    env.close()
    for e in one + many:
        e.close()
    med = {k: float(np.median(v)) for k, v in rates.items()}
    return {
        "task": TASK, "num_envs": num_envs, "rounds": rounds,
        "steps_per_sub_env_per_round": steps, "build_and_first_reset_s": build_s,
        "bare_one_env_steps_per_s": med["bare_one"],
        "bare_n_envs_steps_per_s": med["bare_n"],
        "contract_env_steps_per_s": med["contract"],
        "contract_vs_bare_one": med["contract"] / med["bare_one"],
        "contract_vs_bare_n": med["contract"] / med["bare_n"],
        "per_round": rates,
    }


def table(res: dict) -> str:
    """The results as a Markdown table."""
    n = res["num_envs"]
    rows = [
        f"# Meta-World {res['task']} env throughput (random actions, 1 process)",
        "",
        "| loop | env-steps/s | vs bare (1 env) |",
        "|---|---|---|",
        f"| bare gym `env.step`, 1 env | {res['bare_one_env_steps_per_s']:.0f} | 1.00 |",
        f"| bare gym `env.step`, {n} envs in turn | {res['bare_n_envs_steps_per_s']:.0f} | "
        f"{res['bare_n_envs_steps_per_s'] / res['bare_one_env_steps_per_s']:.2f} |",
        f"| contract env (`make_metaworld_env`, N={n}, SerialEnv) | "
        f"{res['contract_env_steps_per_s']:.0f} | {res['contract_vs_bare_one']:.2f} |",
        "",
        f"Medians of {res['rounds']} interleaved rounds of {res['steps_per_sub_env_per_round']} "
        f"steps per sub-env; load average at the start {res['load_average']}, "
        f"{res['cpu_count']} CPUs. Build + first reset of the contract env: "
        f"{res['build_and_first_reset_s']:.1f} s.",
    ]
    return "\n".join(rows) + "\n"


def main(argv=None) -> None:
    """CLI: measure and write ``results/metaworld_throughput.{json,md}``."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore", module="metaworld")
    from importlib.metadata import version

    load = [round(x, 2) for x in os.getloadavg()]
    res = throughput(args.num_envs, args.rounds, args.steps, args.seed)
    res.update(load_average=load, cpu_count=os.cpu_count(),
               versions={**versions(), "metaworld": version("metaworld"),
                         "gymnasium": version("gymnasium")})
    paths = write_results(args.out, "metaworld_throughput", res, table=table(res))
    print(table(res))
    print("wrote", ", ".join(str(p) for p in paths.values()))


if __name__ == "__main__":
    main()
