"""GRPO on Ray: a local instance, two remote TorchRL collectors, every mode, a dead worker.

Needs the ``[ray]`` extra (CI installs it). Ray starts once per module on loopback only
(``ray.init(num_cpus=2)``); every remote collector is a real TorchRL ``Collector`` actor
stepping the real env.
"""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest
import torch
from process_helpers import ray_collector_pids
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_extoken.modules import ExTokenActor, TokenSelector
from torchrl_extoken.training import GRPOConfig, StepPlanner, token_records, train_grpo
from torchrl_extoken.training.grpo_collection import (
    canonical_order,
    make_grpo_collector,
    trajectory_summary,
)
from torchrl_extoken.training.watchdog import WorkerDiedError
from torchrl_extoken.transforms import ResetPlan

ray = pytest.importorskip("ray", reason="the [ray] extra is not installed")

G = 8
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    from torchrl_extoken.training.ray_collection import init_ray

    started = not ray.is_initialized()
    init_ray(num_cpus=2)
    yield
    if started:
        ray.shutdown()


def _actor(use_token=True) -> ExTokenActor:
    return ExTokenActor(num_tokens=3, instruction="task_id", num_tasks=10, chunk_size=8, seed=0,
                        use_token=use_token)


def _selector() -> TokenSelector:
    return TokenSelector(num_tokens=3, instruction="task_id", num_tasks=10, seed=0)


def _collect(kind: str, selector, actor):
    cfg = GRPOConfig(rollouts_per_step=32, group_size=G, tasks=[0, 1], tokens="selector",
                     token_assignment="per_rollout", collector=kind, num_workers=2, seed=3)
    planner = StepPlanner(cfg, num_tokens=3, selector=selector)
    plan = ResetPlan(32, share=kind != "ray")
    collector, _ = make_grpo_collector(cfg, actor, plan=plan)
    try:
        draw = planner.draw(0)
        plan.write(task=draw.task, init=draw.init, token=draw.token, log_prob=draw.log_prob)
        collector.set_seed(0)
        with set_exploration_type(ExplorationType.RANDOM):
            batch = canonical_order(next(iter(collector)).reshape(-1))
        weights = collector.worker_weights(1) if kind == "ray" else None
    finally:
        collector.shutdown()
        plan.close()
    return draw, batch, weights


def _starts(batch):
    ends = batch["next", "done"].reshape(-1).nonzero().squeeze(-1)
    return torch.cat([ends.new_zeros(1), ends[:-1] + 1])


def test_ray_groups_arrive_whole_and_records_equal_the_one_process_path():
    selector, actor = _selector(), _actor()
    with torch.no_grad():  # weights unlike any fresh policy's: the workers must get these
        for p in actor.parameters():
            p.add_(0.01)
    out = {kind: _collect(kind, selector, actor) for kind in ("single", "ray")}
    (d1, b1, _), (d2, b2, weights) = out["single"], out["ray"]
    summary = trajectory_summary(b2)
    _, per_group = summary["group"].unique(return_counts=True)
    assert per_group.tolist() == [G] * 4  # 4 groups of 8, each whole (2 per worker)
    starts = _starts(b2)
    assert b2["init_id"].reshape(-1)[starts].tolist() == d2.init.tolist()
    assert b2["exploration_token"].reshape(-1)[starts].tolist() == d2.token.tolist()
    for key in ("task", "init", "token", "log_prob"):
        assert torch.equal(getattr(d1, key), getattr(d2, key))
    keys = [("observation", "state"), "task_id"]
    a, b = token_records(b1, in_keys=keys), token_records(b2, in_keys=keys)
    for key in (("observation", "state"), "task_id", "exploration_token", "group_size"):
        assert torch.equal(a[key], b[key]), key
    # the remote worker collected with this process's weights, not the pickled ones
    local = TensorDict.from_module(actor).data
    names = sorted(local.keys(True, True), key=str)
    assert names == sorted(weights.keys(True, True), key=str) and names
    assert all(torch.equal(weights[k], local[k]) for k in names)


@pytest.mark.parametrize("mode", ["grpo", "uniform", "extoken"])
def test_train_grpo_on_two_ray_workers_in_every_mode(mode):
    torch.set_num_threads(1)
    tokens = {"grpo": None, "uniform": "uniform", "extoken": "selector"}[mode]
    cfg = GRPOConfig(rollouts_per_step=32, group_size=G, tasks=[0, 1], steps=2, eval_every=0,
                     eval_init_states=1, tokens=tokens, collector="ray", num_workers=2,
                     progress=False, seed=1, selector_every=1)
    result = train_grpo(cfg, _actor(use_token=tokens is not None),
                        selector=_selector() if tokens == "selector" else None)
    assert len(result.history) == 2
    for row in result.history:
        assert row["train/groups_kept"] + row["train/groups_dropped"] == 4
        assert row["charts/env_decisions"] >= 32
    assert result.history[1]["charts/interactions"] > result.history[0]["charts/interactions"]
    if mode == "extoken":
        assert all("selector/num_records" in row for row in result.history)


def test_a_killed_ray_worker_stops_train_grpo_fast_with_an_error_naming_it(tmp_path):
    torch.set_num_threads(1)
    killed = {}

    def kill_a_worker_after_the_first_checkpoint():
        deadline = time.monotonic() + 600
        while not (tmp_path / "checkpoint.pt").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        pids = ray_collector_pids()
        if pids:
            killed["pid"], killed["t"] = max(pids), time.perf_counter()
            os.kill(killed["pid"], signal.SIGKILL)

    threading.Thread(target=kill_a_worker_after_the_first_checkpoint, daemon=True).start()
    cfg = GRPOConfig(rollouts_per_step=16, group_size=G, tasks=[0], steps=50, eval_every=0,
                     eval_init_states=1, tokens="uniform", collector="ray", num_workers=2,
                     progress=False, seed=3, out=str(tmp_path), checkpoint_every=1)
    # where the trainer waits on Ray, or from the watchdog (no exit code: Ray's reaper
    # holds it), whichever sees it first
    with pytest.raises(WorkerDiedError, match=r"ray worker [01] \(pid \d+\) died(, no exit "
                                              r"code)?; the run stopped") as err:
        train_grpo(cfg, _actor())
    assert "pid" in killed, "no Ray collector process was found to kill"
    assert err.value.pid == killed["pid"]
    assert time.perf_counter() - killed["t"] < 60


def test_ray_collector_refuses_a_selector_drawing_at_reset():
    with pytest.raises(ValueError, match="collector='ray' cannot honour"):
        GRPOConfig(tokens="selector", collector="ray", token_draw="at_reset").validate()
