"""Faults during a run: a killed or stalled worker, a full disk, a signal mid-write, and
resume from each point.

Each table row is a fault and what the user must get: an error of a type whose message
names what failed (the worker, the file, what was waited for), the previous checkpoint
intact, and a rerun that ends bit-identical (weights and history) to a run never cut.
The writes are the library's own; only the OS is faked (a write that fails with
``ENOSPC`` partway), and the workers are killed or stopped with real signals.
"""

from __future__ import annotations

import errno
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch
from fault_battery import TALLY, comparable_history, weights_hash
from process_helpers import kill_if_alive, ray_collector_pids

from torchrl_extoken.checkpoint import load_checkpoint, save_checkpoint
from torchrl_extoken.modules import ExTokenActor
from torchrl_extoken.tokens import TokenBook
from torchrl_extoken.training import GRPOConfig, train_grpo
from torchrl_extoken.training.grpo_collection import make_grpo_collector
from torchrl_extoken.training.run_common import worker_processes
from torchrl_extoken.training.watchdog import (
    CollectionTimeoutError,
    WorkerDiedError,
    WorkerWatchdog,
)
from torchrl_extoken.utils import atomic_write_json

SURFACE = "run faults"


def _tally(kind: str = "clear") -> None:
    TALLY[SURFACE]["cases"] += 1
    TALLY[SURFACE][kind] += 1


def _actor(use_token: bool = True) -> ExTokenActor:
    return ExTokenActor(num_tokens=3, instruction="task_id", num_tasks=10, chunk_size=8, seed=0,
                        use_token=use_token)


def _config(out, collector: str = "single", steps: int = 3, tokens="uniform") -> GRPOConfig:
    return GRPOConfig(tasks=[0], rollouts_per_step=16, group_size=8, steps=steps, eval_every=0,
                      eval_init_states=1, collector=collector, num_workers=2, tokens=tokens,
                      progress=False, out=str(out), checkpoint_every=1, seed=3)


def _temporaries(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob(".*.tmp"))


# ---------------------------------------------------------------- a full disk (fast lane)


def _half_then_enospc(real_save):
    """A ``torch.save`` whose disk fills up halfway through the file."""
    def save(obj, f, *args, **kwargs):
        real_save(obj, f, *args, **kwargs)
        size = os.path.getsize(f)
        with open(f, "r+b") as fh:
            fh.truncate(size // 2)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    return save


def _write_checkpoint(path: Path, step: int) -> None:
    save_checkpoint(path, step=step, modules={"policy": torch.nn.Linear(2, 2)})


def _read_checkpoint(path: Path):
    return load_checkpoint(path, restore_rng=False).step


def _write_book(path: Path, step: int) -> None:
    one = torch.zeros(1, dtype=torch.long)
    TokenBook(K=1, centroids={0: torch.zeros(1, 2, dtype=torch.float64)}, labels=one,
              task_ids=one, demo_index=one, embeddings=torch.zeros(1, 2),
              fitted=torch.ones(1, dtype=torch.bool), encoder_config={}, encoder_state=None,
              seed=step).save(path)


def _read_book(path: Path):
    return TokenBook.load(path).seed


def _write_json(path: Path, step: int) -> None:
    atomic_write_json(path, {"step": step, "rows": list(range(1000))})


def _read_json(path: Path):
    import json

    return json.loads(path.read_text())["step"]


@dataclass(frozen=True)
class DiskFull:
    id: str
    name: str
    write: object
    read: object
    patch: str  # what the full disk breaks: torch.save, or json's writes


DISK_FULL = [
    DiskFull("checkpoint", "checkpoint.pt", _write_checkpoint, _read_checkpoint, "torch.save"),
    DiskFull("token-book", "token_book_K3.pt", _write_book, _read_book, "torch.save"),
    DiskFull("result-json", "result.json", _write_json, _read_json, "json"),
]


@pytest.mark.parametrize("case", DISK_FULL, ids=[c.id for c in DISK_FULL])
def test_a_full_disk_mid_write_keeps_the_previous_file_and_names_it(case, tmp_path,
                                                                     monkeypatch):
    path = tmp_path / case.name
    case.write(path, 1)
    if case.patch == "torch.save":
        monkeypatch.setattr(torch, "save", _half_then_enospc(torch.save))
    else:
        import json

        real_dump = json.dump

        def dump(obj, f, **kwargs):
            f.write('{"step": 2, "rows": [1, 2')  # half a file, then the disk is full
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        monkeypatch.setattr(json, "dump", dump)
        assert real_dump is not dump
    with pytest.raises(OSError) as err:
        case.write(path, 2)
    monkeypatch.undo()
    assert err.value.errno == errno.ENOSPC
    for fragment in ("No space left on device", str(path), "left as it was"):
        assert fragment in str(err.value), str(err.value)
    assert case.read(path) == 1  # the previous file, whole
    assert _temporaries(tmp_path) == []
    _tally()


# ---------------------------------------------------------------- a signal mid-write (slow)

_WRITER = textwrap.dedent("""
    import sys, time
    from torchrl_extoken.utils import atomic_write

    def slow(tmp):
        with open(tmp, "w") as f:
            for i in range(600):
                f.write("x" * 1000)
                f.flush()
                if i == 10:
                    print("writing", flush=True)
                time.sleep(0.01)
    atomic_write(sys.argv[1], slow)
""")


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_mid_write_leaves_no_half_written_file(signum, tmp_path):
    path = tmp_path / "checkpoint.pt"
    path.write_text("previous")
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(path)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": os.getcwd()})
    assert proc.stdout.readline().strip() == "writing"
    assert _temporaries(tmp_path), "the write had not started"
    proc.send_signal(signum)
    proc.wait(timeout=60)
    assert proc.returncode != 0  # it died of the signal (SIGINT: a KeyboardInterrupt)
    assert path.read_text() == "previous"
    assert _temporaries(tmp_path) == [], "a half-written temporary file was left"
    _tally()


# ---------------------------------------------------------------- a killed worker (slow)


def _child_pids() -> list[int]:
    return [p.pid for p in mp.active_children() if p.is_alive()]


@dataclass(frozen=True)
class KilledWorker:
    collector: str
    pids: object  # () -> the worker pids to choose from
    names: tuple[str, ...]


KILLED_WORKERS = [
    KilledWorker("parallel", _child_pids, ("parallel worker", "died, killed by SIGKILL")),
    KilledWorker("multisync", _child_pids, ("multisync worker", "died, killed by SIGKILL")),
    KilledWorker("ray", ray_collector_pids, ("ray worker", "died")),
]


@pytest.fixture
def ray_if_needed(request):
    case = request.getfixturevalue("case")
    if case.collector != "ray":
        yield
        return
    ray = pytest.importorskip("ray", reason="the [ray] extra is not installed")
    started = not ray.is_initialized()
    yield
    if started and ray.is_initialized():
        ray.shutdown()


@pytest.mark.slow
@pytest.mark.parametrize("case", KILLED_WORKERS, ids=[c.collector for c in KILLED_WORKERS])
def test_a_killed_worker_is_named_and_the_rerun_resumes_bit_identical(case, ray_if_needed,
                                                                     tmp_path):
    torch.set_num_threads(1)
    killed = {}
    cut_dir = tmp_path / "cut"

    def kill_a_worker_after_the_first_checkpoint():
        deadline = time.monotonic() + 600
        while not (cut_dir / "checkpoint.pt").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        pids = case.pids()
        if pids:
            killed["pid"] = max(pids)
            os.kill(killed["pid"], signal.SIGKILL)

    threading.Thread(target=kill_a_worker_after_the_first_checkpoint, daemon=True).start()
    with pytest.raises(WorkerDiedError) as err:
        train_grpo(_config(cut_dir, case.collector, steps=50), _actor())
    assert "pid" in killed, "no worker process was found to kill"
    message = str(err.value)
    for fragment in (*case.names, f"pid {killed['pid']}", "the run stopped"):
        assert fragment in message, message
    assert load_checkpoint(cut_dir / "checkpoint.pt", restore_rng=False).step >= 1

    cut, whole = _actor(), _actor()
    resumed = train_grpo(_config(cut_dir, case.collector), cut)
    reference = train_grpo(_config(tmp_path / "whole", case.collector), whole)
    assert comparable_history(resumed.history) == comparable_history(reference.history)
    assert weights_hash(cut) == weights_hash(whole)
    _tally()


# ---------------------------------------------------------------- a stalled worker (slow)


def _stall_one(pids: list[int]) -> int:
    pid = max(pids)
    os.kill(pid, signal.SIGSTOP)
    return pid


@pytest.mark.slow
def test_a_stalled_multisync_worker_ends_the_wait_with_a_timeout_naming_it(tmp_path):
    config = _config(tmp_path, "multisync", tokens=None)
    collector, env = make_grpo_collector(config, _actor(use_token=False))
    dog = WorkerWatchdog(worker_processes(collector, env), what="multisync worker",
                         interval=0.2)
    stopped = None
    try:
        with pytest.raises(CollectionTimeoutError) as err:
            with dog:
                iterator = iter(collector)
                next(iterator)  # the workers are up and answer
                stopped = _stall_one(_child_pids())
                with dog.deadline("step 2's collection (16 episodes)", 5.0):
                    next(iterator)
        for fragment in ("Waited 5 s for step 2's collection", "multisync worker"):
            assert fragment in str(err.value), str(err.value)
    finally:
        kill_if_alive(stopped)
        collector.shutdown(timeout=5.0)
    _tally()


@dataclass(frozen=True)
class RayFault:
    id: str
    error: type
    names: tuple[str, ...]


RAY_FAULTS = [
    # a worker stopped (SIGSTOP): alive, silent; the collection's ray.get times out
    RayFault("stalled", CollectionTimeoutError, ("ray worker", "gave no answer to",
                                                 "within 5 s", "the run stopped")),
    # a worker killed while the trainer waits on nothing of Ray's: the watchdog sees it
    RayFault("dead-between-calls", WorkerDiedError, ("ray worker", "died", "the run stopped")),
]


@pytest.mark.slow
@pytest.mark.parametrize("fault", RAY_FAULTS, ids=[f.id for f in RAY_FAULTS])
def test_the_ray_collector_has_no_hang(fault, tmp_path):
    ray = pytest.importorskip("ray", reason="the [ray] extra is not installed")
    started = not ray.is_initialized()
    collector, _ = make_grpo_collector(_config(tmp_path, "ray", tokens=None),
                                       _actor(use_token=False))
    pid = None
    try:
        assert [p.is_alive() for p in collector.procs] == [True, True]
        iterator = iter(collector)
        next(iterator)
        with pytest.raises(fault.error) as err:
            with WorkerWatchdog(worker_processes(collector, None), what="ray worker",
                                interval=0.2):
                if fault.id == "stalled":
                    collector.timeout = collector.collect_timeout = 5.0
                    pid = _stall_one(collector.worker_pids)
                    next(iterator)
                else:
                    pid = max(collector.worker_pids)
                    os.kill(pid, signal.SIGKILL)
                    time.sleep(60)  # blocked elsewhere: the watchdog interrupts it
        message = str(err.value)
        for fragment in (*fault.names, f"pid {pid}"):
            assert fragment in message, message
    finally:
        kill_if_alive(pid)
        collector.shutdown()
        if started:
            ray.shutdown()
    _tally()


# ---------------------------------------------------------------- a full disk mid-run (slow)


@pytest.mark.slow
def test_a_full_disk_at_a_checkpoint_stops_the_run_and_the_rerun_resumes_bit_identical(
        tmp_path, monkeypatch):
    torch.set_num_threads(1)
    real_save, calls = torch.save, {"n": 0}

    def save(obj, f, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:  # the second checkpoint: the disk is full halfway through
            return _half_then_enospc(real_save)(obj, f, *args, **kwargs)
        return real_save(obj, f, *args, **kwargs)

    monkeypatch.setattr(torch, "save", save)
    cut_dir = tmp_path / "cut"
    with pytest.raises(OSError) as err:
        train_grpo(_config(cut_dir), _actor())
    monkeypatch.undo()
    assert err.value.errno == errno.ENOSPC
    assert str(cut_dir / "checkpoint.pt") in str(err.value)
    assert load_checkpoint(cut_dir / "checkpoint.pt", restore_rng=False).step == 1
    assert _temporaries(cut_dir) == []

    cut, whole = _actor(), _actor()
    resumed = train_grpo(_config(cut_dir), cut)
    reference = train_grpo(_config(tmp_path / "whole"), whole)
    assert comparable_history(resumed.history) == comparable_history(reference.history)
    assert weights_hash(cut) == weights_hash(whole)
    _tally()
