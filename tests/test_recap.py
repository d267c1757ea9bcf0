"""RECAP: the value, the labels, the advantage-conditioned policy, the dataset and resume.

Real MuJoCo rollouts through the GRPO collectors, a real TorchRL ReplayBuffer on
LazyMemmapStorage, the real warm-up SFT; tiny sizes.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from torchrl_extoken.checkpoint import load_checkpoint
from torchrl_extoken.modules import ExTokenActor
from torchrl_extoken.modules.value import make_success_value
from torchrl_extoken.recipes import prepare_rl
from torchrl_extoken.training import (
    RecapConfig,
    RecapDataset,
    advantage_labels,
    fit_value,
    recap_samples,
    rollout_rows,
    train_recap,
    warmup,
)
from torchrl_extoken.training.grpo_collection import make_grpo_collector
from torchrl_extoken.training.recap import predict_value
from torchrl_extoken.validation import MissingKeyError

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def start():
    return prepare_rl("spatial", tasks=[0], demos_per_task=4, warmup_steps=20,
                      selector_warmup_steps=5, K=2, progress=False)


def _config(out=None, **kw):
    base = dict(suite="spatial", tasks=[0], steps=2, rollouts_per_step=16, group_size=4,
                eval_init_states=2, tokens="selector", sft_steps=12, sft_batch_size=64,
                value_steps=20, collector="single", progress=False, sampling="gaussian",
                eval_decoding="mean", out=None if out is None else str(out),
                sft_checkpoint_every=4)
    return RecapConfig(**{**base, **kw})


def _run(start, out=None, **kw):
    config = _config(out, **kw)
    name = "baseline" if config.tokens is None else "extoken"
    actor = start.warmup.policies[name].with_advantage_input()
    import copy
    selector = copy.deepcopy(start.selector) if config.tokens == "selector" else None
    result = train_recap(config, actor, selector, demos=start.demos, demo_tokens=start.book)
    return result, actor


# ---------------------------------------------------------------- the value
@pytest.mark.slow
def test_the_value_fits_a_known_success_to_go():
    # success-to-go 0.9 ** (steps to the end), the steps written into the state; task 1
    # always fails, so its value is 0 whatever the state says
    gen = torch.Generator().manual_seed(0)
    n = 2048
    steps = torch.randint(0, 30, (n,), generator=gen)
    task = torch.randint(0, 2, (n, 1), generator=gen)
    state = torch.randn(n, 5, generator=gen)
    state[:, 0] = steps.float() / 30
    target = torch.where(task.squeeze(-1) == 0, 0.9 ** steps.float(), torch.zeros(n))
    data = TensorDict({("observation", "state"): state, "task_id": task,
                       "success_to_go": target}, [n])
    value = make_success_value(5, num_tasks=2, seed=0)
    before = (predict_value(value, data) - target).abs().mean()
    metrics = fit_value(value, torch.optim.Adam(value.parameters(), lr=3e-3), data,
                        steps=1500, batch_size=256, seed=0)
    assert before > 0.2
    assert metrics["value/mae"] < 0.03, metrics
    assert metrics["value/loss_last"] < metrics["value/loss_first"]
    # the same seed and start give the same fit
    again = make_success_value(5, num_tasks=2, seed=0)
    m2 = fit_value(again, torch.optim.Adam(again.parameters(), lr=3e-3), data, steps=1500,
                   batch_size=256, seed=0)
    assert m2 == metrics


# ---------------------------------------------------------------- the labels
def test_indicator_labels_follow_the_advantage_threshold():
    gen = torch.Generator().manual_seed(1)
    adv = torch.randn(1000, generator=gen)
    task = torch.arange(1000) % 3
    labels, eps = advantage_labels(adv, task, threshold=0.25)
    assert torch.equal(labels, (adv > 0.25).long())
    assert set(eps.values()) == {0.25}
    # per task, the quantile threshold: positive_fraction of each task's rows
    labels, eps = advantage_labels(adv + task, task, positive_fraction=0.3)
    for t in range(3):
        rows = task == t
        assert abs(labels[rows].float().mean() - 0.3) < 0.01
        assert torch.equal(labels[rows], ((adv + task)[rows] > eps[t]).long())
    assert eps[2] > eps[1] > eps[0]  # each task's own threshold


def test_training_labels_every_row_by_its_advantage_and_keeps_every_rollout(start, tmp_path):
    result, _ = _run(start, tmp_path)
    rows = result.dataset.data()
    demos = int((rows["source"] == 0).sum())
    assert demos > 0 and set(rows["iteration"].unique().tolist()) == {0, 1, 2}
    # every decision of every rollout is kept: 16 episodes per iteration
    for it in (1, 2):
        episodes = rows["episode"][rows["iteration"] == it].unique()
        assert episodes.numel() == 16
    # the stored labels are I = [advantage > eps], eps the 0.7 quantile of the task
    adv, ind = rows["advantage"], rows["advantage_indicator"].reshape(-1)
    assert set(ind.unique().tolist()) == {0, 1}
    eps = torch.quantile(adv, 0.7)
    assert torch.equal(ind, (adv > eps).long())
    # the value targets: success * gamma ** steps_to_end
    assert torch.allclose(rows["success_to_go"],
                          rows["success"].float() * 0.99 ** rows["steps_to_end"].float())
    assert result.history[-1]["data/rows"] == rows.batch_size[0]
    assert 0.25 < result.history[-1]["data/positive"] < 0.35


# ---------------------------------------------------------------- the policy
def test_with_advantage_input_starts_bit_identical_and_switches():
    base = ExTokenActor(instruction="none", num_tokens=3, chunk_size=4, seed=0)
    recap = base.with_advantage_input()
    td = TensorDict({("observation", "state"): torch.randn(6, 31),
                     "exploration_token": torch.tensor([[0], [1], [2], [0], [1], [2]]),
                     "advantage_indicator": torch.tensor([[1], [0], [-1], [1], [0], [-1]])}, [6])
    for fixed in ("input", 1, 0, None):
        recap.set_advantage(fixed)
        assert torch.equal(base.get_dist(td.clone()).logits, recap.get_dist(td.clone()).logits)
    assert not base.advantage_input and recap.advantage_input
    assert recap.in_keys[-1] == "advantage_indicator"


@pytest.mark.slow
def test_the_policy_acts_differently_under_i1_and_i0_after_training_on_data_where_they_differ():
    # the same states, two actions: +0.5 where I = 1, -0.5 where I = 0; a 30% dropped share
    torch.manual_seed(0)
    actor = ExTokenActor(instruction="none", chunk_size=4, seed=0, decoding="mean"
                         ).with_advantage_input()
    n = 512
    state = torch.randn(n, 31)
    indicator = (torch.arange(n) % 2).long()
    action = (indicator.float() - 0.5)[:, None, None].expand(n, 4, 4).clone()
    data = TensorDict({("observation", "state"): state, "task_id": torch.zeros(n, 1).long(),
                       "exploration_token": torch.full((n, 1), -1),
                       "action": action, "action_is_pad": torch.zeros(n, 4, dtype=torch.bool)},
                      [n])
    samples = recap_samples(data, indicator, dropout=0.3, seed=0)
    assert abs(float((samples["advantage_indicator"] == -1).float().mean()) - 0.3) < 0.06
    warmup(actor, samples, steps=300, batch_size=128, lr=1e-3, progress=False)
    probe = TensorDict({("observation", "state"): torch.randn(64, 31)}, [64])
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    means = {}
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for fixed in (1, 0, None):
            actor.set_advantage(fixed)
            means[fixed] = float(actor(probe.clone())["action"].detach().mean())
    assert means[1] > 0.35 and means[0] < -0.35, means
    # unconditioned: the dropped rows saw both actions; it acts between them
    assert means[0] + 0.2 < means[None] < means[1] - 0.2, means


# ---------------------------------------------------------------- the dataset
def test_rollout_rows_cover_whole_episodes_with_their_success_to_go(start):
    config = _config(tokens=None)
    actor = start.warmup.policies["baseline"].with_advantage_input().set_advantage(1)
    collector, _ = make_grpo_collector(config, actor)
    try:
        batch = next(iter(collector)).reshape(-1)
    finally:
        collector.shutdown()
    rows = rollout_rows(batch, iteration=3, gamma=0.5)
    assert rows["episode"].unique().numel() == 16
    for e in rows["episode"].unique():
        r = rows[rows["episode"] == e]
        # steps to the end fall by the chunk's executed steps, and end inside the last chunk
        assert (r["steps_to_end"][:-1] - r["steps_to_end"][1:] == 8).all()
        assert 1 <= int(r["steps_to_end"][-1]) <= 8
        executed = (~r["action_is_pad"][-1]).sum()
        assert int(executed) == int(r["steps_to_end"][-1])
    assert (rows["iteration"] == 3).all() and (rows["exploration_token"] == -1).all()
    missing = batch.exclude(("next", "success"))
    with pytest.raises(MissingKeyError, match="success"):
        rollout_rows(missing, iteration=1, gamma=0.9)


def test_the_dataset_saves_atomically_and_reloads_equal(tmp_path, start):
    from torchrl_extoken.training import demo_rows

    rows = demo_rows(start.demos, 8, tokens=start.book, gamma=0.9)
    ds = RecapDataset(1000, gamma=0.9)
    ds.add(rows)
    path = ds.save(tmp_path / "dataset-0001")
    again = RecapDataset.load(path, 1000, gamma=0.9)
    assert (again.data() == ds.data()).all()
    with pytest.raises(FileExistsError):
        ds.save(path)
    # a dump cut mid-write leaves a temporary folder; cleaning keeps only the named dump
    (tmp_path / ".dataset-0002.tmp-dead").mkdir()
    (tmp_path / "dataset-0002-collected").mkdir()
    RecapDataset.clean(tmp_path, keep=path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dataset-0001"]
    with pytest.raises(MissingKeyError, match="success"):
        ds.add(rows.exclude("success"))
    with pytest.raises(ValueError, match="capacity"):
        RecapDataset(10).add(rows)


@pytest.mark.slow
def test_the_dataset_survives_a_cut_between_iterations(start, tmp_path):
    first, _ = _run(start, tmp_path, steps=1)
    saved = first.dataset.data()
    # the next run finds the dump the checkpoint names, and a stray half-written one
    (tmp_path / ".dataset-0002.tmp-cut").mkdir()
    second, _ = _run(start, tmp_path, steps=2)
    rows = second.dataset.data()
    n = saved.batch_size[0]
    keep = [k for k in saved.keys(True, True) if k not in ("advantage", "advantage_indicator")]
    assert (rows[:n].select(*keep) == saved.select(*keep)).all()
    assert set(rows["iteration"][n:].unique().tolist()) == {2}
    assert not (tmp_path / ".dataset-0002.tmp-cut").exists()
    assert sorted(p.name for p in tmp_path.glob("*dataset-*")) == ["dataset-0002"]


_CUT_SCRIPT = textwrap.dedent("""
    import copy, sys, torch
    torch.set_num_threads(1)
    sys.path.insert(0, {tests!r})
    import test_recap as t
    from torchrl_extoken.recipes import prepare_rl
    start = prepare_rl("spatial", tasks=[0], demos_per_task=4, warmup_steps=20,
                       selector_warmup_steps=5, K=2, progress=False)
    t._run(start, {out!r}, sft_steps=80)
""")


@pytest.mark.slow
def test_resume_mid_iteration_equals_an_uninterrupted_run(start, tmp_path):
    whole, actor = _run(start, tmp_path / "whole", sft_steps=80)
    # a real cut: the run is killed once iteration 2's SFT has checkpointed itself
    out = tmp_path / "cut"
    script = _CUT_SCRIPT.format(tests=str(ROOT / "tests"), out=str(out))
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    deadline = time.time() + 240
    while not (out / "sft-0002.pt").exists():
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        assert time.time() < deadline, "the run never reached iteration 2's SFT"
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    ckpt = load_checkpoint(out / "checkpoint.pt", restore_rng=False)
    assert (ckpt.extra["iteration"], ckpt.extra["phase"]) == (1, "collected")
    resumed, resumed_actor = _run(start, out, sft_steps=80)
    for a, b in zip(actor.state_dict().values(), resumed_actor.state_dict().values()):
        assert torch.equal(a, b)
    for a, b in zip(whole.value.state_dict().values(), resumed.value.state_dict().values()):
        assert torch.equal(a, b)
    assert (whole.dataset.data() == resumed.dataset.data()).all()
    assert [e["success"] for e in whole.evals] == [e["success"] for e in resumed.evals]
    assert whole.history[-1]["charts/interactions"] == resumed.history[-1]["charts/interactions"]


# ---------------------------------------------------------------- bad input
def test_bad_input_is_named(start):
    plain = start.warmup.policies["extoken"]
    with pytest.raises(ValueError, match="built without one"):
        plain.set_advantage(1)
    with pytest.raises(ValueError, match="with_advantage_input"):
        train_recap(_config(), plain, start.selector)
    recap = plain.with_advantage_input()
    with pytest.raises(ValueError, match="advantage must be"):
        recap.set_advantage(2)
    with pytest.raises(ValueError, match=r"eps=5.0 lies outside the advantages' range"):
        advantage_labels(torch.tensor([-0.2, 0.1, 0.3]), torch.zeros(3), threshold=5.0)
    with pytest.raises(ValueError, match=r"eps=-1.0 lies outside"):
        advantage_labels(torch.tensor([-0.2, 0.1, 0.3]), torch.zeros(3), threshold=-1.0)
    data = TensorDict({("observation", "state"): torch.zeros(4, 31),
                       "task_id": torch.zeros(4, 1).long()}, [4])
    value = make_success_value(31, 1)
    with pytest.raises(ValueError, match="no 'success_to_go' entry"):
        fit_value(value, torch.optim.Adam(value.parameters()), data, steps=1, batch_size=2,
                  seed=0)
    with pytest.raises(ValueError, match="indicator at key 'advantage_indicator' must be 1, 0"):
        recap.set_advantage("input")
        td = TensorDict({("observation", "state"): torch.zeros(2, 31),
                         "task_id": torch.zeros(2, 1).long(),
                         "exploration_token": torch.zeros(2, 1).long(),
                         "advantage_indicator": torch.tensor([[3], [1]])}, [2])
        recap(td)
    for change, match in ((dict(indicator_dropout=1.5), "indicator_dropout"),
                          (dict(positive_fraction=1.0), "positive_fraction"),
                          (dict(gamma=0.0), "gamma"),
                          (dict(candidates_per_group=8, rollout_filter="random"),
                           "keeps every rollout")):
        with pytest.raises(ValueError, match=match):
            _config(**change).validate()
    with pytest.raises(ValueError, match="demo_tokens"):
        train_recap(_config(), recap, start.selector, demos=start.demos)


@pytest.mark.slow
def test_multisync_workers_act_at_i1_with_the_weights_of_the_last_sft(start):
    # RECAP changes the weights between collections (SFT) and fixes I = 1 in every
    # worker's copy; a stale copy, or one reading no indicator, would log other log-probs
    config = _config(tokens=None, collector="multisync", num_workers=2, rollouts_per_step=16)
    actor = start.warmup.policies["baseline"].with_advantage_input()
    from torchrl_extoken.training.run_common import collect_step, configure_actor

    configure_actor(actor, config)
    actor.set_advantage(1)
    collector, _ = make_grpo_collector(config, actor)
    try:
        iterator = iter(collector)
        collect_step(iterator, collector, config, 0, {})
        with torch.no_grad():  # what an SFT step does: the weights change in place
            actor.net.advantage_embedding.weight.normal_(std=0.5)
        batch = collect_step(iterator, collector, config, 1, {})
    finally:
        collector.shutdown()
    logged = batch["action_log_prob"]

    def recomputed(fixed):
        actor.set_advantage(fixed)
        return actor.get_dist(batch.copy()).log_prob(batch["action"])

    assert torch.allclose(logged, recomputed(1), atol=1e-4)
    assert not torch.allclose(logged, recomputed(None), atol=1e-2)
