"""A dead collector worker ends a run with an error naming it, and the run then resumes exactly."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import threading
import time

import pytest
import torch

from torchrl_extoken.modules import ExTokenActor
from torchrl_extoken.training import GRPOConfig, train_grpo
from torchrl_extoken.training.watchdog import WorkerDiedError, WorkerWatchdog


def test_watchdog_raises_in_the_main_thread_within_a_second_naming_the_worker():
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=time.sleep, args=(60,)) for _ in range(2)]
    for p in procs:
        p.start()
    t0 = time.perf_counter()
    with pytest.raises(WorkerDiedError, match=r"worker 1 \(pid \d+\) died, killed by SIGKILL") as err:
        with WorkerWatchdog(procs, what="worker", interval=0.1):
            os.kill(procs[1].pid, signal.SIGKILL)
            time.sleep(30)  # a blocked main thread: the signal interrupts it
    assert time.perf_counter() - t0 < 5
    assert err.value.worker == 1 and err.value.exitcode == -signal.SIGKILL
    for p in procs:  # the survivor was killed too, so nothing waits on it
        p.join(timeout=5)
        assert not p.is_alive()


def test_watchdog_names_the_worker_behind_another_error_and_checks_its_input():
    ctx = mp.get_context("spawn")
    p = ctx.Process(target=time.sleep, args=(60,))
    p.start()
    p.kill()
    p.join()
    # the main thread met the death first (as TorchRL's own check does): the error still
    # names the worker, with the original error as its cause
    with pytest.raises(WorkerDiedError, match="worker 0") as err:
        with WorkerWatchdog([p], interval=5.0):
            raise RuntimeError("At least one process failed")
    assert isinstance(err.value.__cause__, RuntimeError)
    with WorkerWatchdog(lambda: [], interval=0.1) as dog:  # no workers: nothing happens
        time.sleep(0.3)
    dog.check()
    with pytest.raises(ValueError, match="interval must be > 0"):
        WorkerWatchdog([], interval=0)


def _config(out, steps: int = 3) -> GRPOConfig:
    return GRPOConfig(tasks=[0], rollouts_per_step=16, steps=steps, eval_every=0,
                      eval_init_states=1, collector="multisync", num_workers=2, tokens="uniform",
                      progress=False, out=str(out), checkpoint_every=1, seed=3)


def _actor() -> ExTokenActor:
    return ExTokenActor(num_tokens=3, instruction="task_id", num_tasks=10, chunk_size=8, seed=0)


def _comparable(history):
    return [{k: v for k, v in row.items() if not k.startswith("time/")} for row in history]


@pytest.mark.slow
def test_a_killed_multisync_worker_stops_train_grpo_fast_and_the_rerun_resumes_exactly(tmp_path):
    torch.set_num_threads(1)
    killed = {}

    def kill_a_worker_after_the_first_checkpoint():
        deadline = time.monotonic() + 300
        while not (tmp_path / "cut" / "checkpoint.pt").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        workers = [p for p in mp.active_children() if p.is_alive()]
        if workers:
            killed["pid"], killed["t"] = workers[-1].pid, time.perf_counter()
            os.kill(workers[-1].pid, signal.SIGKILL)

    threading.Thread(target=kill_a_worker_after_the_first_checkpoint, daemon=True).start()
    with pytest.raises(WorkerDiedError, match=r"multisync worker \d \(pid \d+\) died, killed by "
                                              r"SIGKILL; the run stopped\. Rerun") as err:
        train_grpo(_config(tmp_path / "cut", steps=50), _actor())
    assert err.value.pid == killed["pid"]
    assert time.perf_counter() - killed["t"] < 60

    # the rerun resumes from the last checkpoint and ends where an uncut run ends
    cut = _actor()
    resumed = train_grpo(_config(tmp_path / "cut"), cut)
    whole = _actor()
    reference = train_grpo(_config(tmp_path / "whole"), whole)
    assert _comparable(resumed.history) == _comparable(reference.history)
    assert all(torch.equal(a, b) for a, b in zip(cut.state_dict().values(),
                                                 whole.state_dict().values()))
