"""A killed run loses nothing before its last checkpoint: a real ``train_grpo`` run in a
child process is killed (``SIGKILL``) at a random moment, 20 seeds, and the rerun must
end bit-identical (weights, history) to a run never killed.

The child is forked from the test process, so it starts with the library imported and
each kill costs no interpreter start. A kill can land anywhere: before the first
checkpoint (the rerun starts over), mid-step, mid-write of ``checkpoint.pt`` (the
previous one stays whole) or after the end (the rerun only reads the result).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import random
import signal
import time

import pytest
import torch
from fault_battery import TALLY, comparable_history, weights_hash

from torchrl_extoken.checkpoint import load_checkpoint
from torchrl_extoken.modules import ExTokenActor
from torchrl_extoken.training import GRPOConfig, train_grpo

#: the seeds of the kill moments (docs/RELIABILITY.md records them and the test's time)
SEEDS = tuple(range(20))


def _actor() -> ExTokenActor:
    return ExTokenActor(num_tokens=3, instruction="task_id", num_tasks=10, chunk_size=8, seed=0)


def _config(out) -> GRPOConfig:
    return GRPOConfig(tasks=[0], rollouts_per_step=16, group_size=8, steps=3, eval_every=0,
                      eval_init_states=1, collector="single", tokens="uniform", progress=False,
                      out=str(out), checkpoint_every=1, seed=3)


def _train(out: str) -> None:
    """The child: the whole run; exits without Python's teardown (as a killed one would not
    get to either)."""
    try:
        train_grpo(_config(out), _actor())
    finally:
        os._exit(0)


@pytest.mark.slow
def test_a_run_killed_at_random_points_resumes_bit_identical(tmp_path):
    torch.set_num_threads(1)
    t_start = time.perf_counter()
    whole_actor = _actor()
    whole = train_grpo(_config(tmp_path / "whole"), whole_actor)
    run_seconds = time.perf_counter() - t_start
    expected = (comparable_history(whole.history), whole.evals and [e["success"] for e in whole.evals],
                weights_hash(whole_actor))

    ctx = mp.get_context("fork")
    kills = []
    for seed in SEEDS:
        out = tmp_path / f"seed{seed}"
        delay = random.Random(seed).uniform(0.0, run_seconds)
        child = ctx.Process(target=_train, args=(str(out),))
        child.start()
        time.sleep(delay)
        os.kill(child.pid, signal.SIGKILL)
        child.join(timeout=60)
        ckpt = out / "checkpoint.pt"
        at = load_checkpoint(ckpt, restore_rng=False).step if ckpt.exists() else 0
        kills.append((seed, round(delay, 2), at))

        actor = _actor()
        resumed = train_grpo(_config(out), actor)
        got = (comparable_history(resumed.history), resumed.evals and [e["success"] for e in
                                                                resumed.evals],
               weights_hash(actor))
        assert got == expected, f"seed {seed}: killed after {delay:.2f} s (checkpoint step {at})"
        TALLY["run faults (random kill)"]["cases"] += 1
        TALLY["run faults (random kill)"]["clear"] += 1
    print(f"\nrandom-kill: {len(SEEDS)} seeds, a run of {run_seconds:.1f} s, test "
          f"{time.perf_counter() - t_start:.0f} s; (seed, kill after s, checkpoint step): "
          f"{kills}")
