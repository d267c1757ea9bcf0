"""GRPO on the embedded suite: collection, group advantages, the loss, the trainer."""

import dataclasses

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_extoken.checkpoint import load_checkpoint
from torchrl_extoken.modules import ExTokenActor
from torchrl_extoken.objectives.grpo import ReferenceKL, make_grpo_buffer, make_grpo_loss
from torchrl_extoken.training.grpo import (
    GRPOConfig,
    make_grpo_collector,
    train_grpo,
    trajectory_summary,
)

G = 4


def _actor(**kw):
    return ExTokenActor(instruction="task_id", num_tasks=10, seed=0, **kw)


def _collect(actor, B=16, tasks=(0, 1), max_steps=None, seed=0, **cfg):
    config = GRPOConfig(rollouts_per_step=B, group_size=G, tasks=list(tasks),
                        collector="single", **cfg)
    collector, env = make_grpo_collector(config, actor)
    if max_steps is not None:
        env.base_env.max_steps = max_steps
    collector.set_seed(seed)
    torch.manual_seed(seed)
    with set_exploration_type(ExplorationType.RANDOM):
        batch = next(iter(collector))
    collector.shutdown()
    return batch.reshape(-1)


def test_collector_yields_B_whole_fresh_episodes_from_train_states():
    actor = _actor()
    batch = _collect(actor, B=16)
    s = trajectory_summary(batch)
    assert len(s["success"]) == 16
    # every group holds G whole episodes of one (task, init state), starting at t = 0
    ends = batch["next", "done"].reshape(-1).nonzero().squeeze(-1)
    starts = torch.cat([ends.new_zeros(1), ends[:-1] + 1])
    assert torch.allclose(batch["observation", "state"][starts, 2], torch.full((16,), 0.15),
                          atol=2e-3)  # the gripper's start height: fresh resets
    for g in s["group"].unique():
        rows = starts[s["group"] == g]
        assert len(rows) == G
        assert batch["init_id"][rows].unique().numel() == 1
    # episodes last until truncation at the suite's max steps (no success at random init):
    # 14 decisions of 8 steps, the last one cut at step 110
    assert (s["decisions"] == 14).all() and (s["env_steps"] == 110).all()


def test_ratio_is_exactly_one_at_the_first_minibatch():
    for level, temperature, sampling in (("element", 0.7, "bins"), ("chunk", 1.3, "bins"),
                                         ("element", 1.0, "gaussian")):
        actor = _actor()
        actor.set_distribution(temperature=temperature, log_prob_level=level,
                               sampling=sampling, noise_std=0.1)
        batch = _collect(actor, B=8, tasks=(0,))
        loss = make_grpo_loss(actor)
        batch.set("advantage", torch.randn(batch.shape[0], 1))
        out = loss(batch)
        assert float(out["clip_fraction"]) == 0.0
        assert float(out["kl_approx"]) == 0.0
        lp = actor.get_dist(batch.copy()).log_prob(batch["action"])
        assert torch.equal(lp, batch["action_log_prob"]), level


def _fake_successes(batch, succeed):
    # a small collected batch, with the success reward set by hand on the last decision
    # of the chosen trajectories (a random policy never succeeds here)
    batch = batch.clone()
    done = batch["next", "done"].reshape(-1)
    ends = done.nonzero().squeeze(-1)
    reward = torch.zeros_like(batch["next", "reward"])
    for i in succeed:
        reward[ends[i]] = 1.0
    batch.set(("next", "reward"), reward)
    return batch


def test_group_advantages_match_a_hand_computation_with_dropped_groups():
    batch = _collect(_actor(), B=16)
    # groups of 4 trajectories: 1/4 succeed, 0/4 (dropped), 4/4 (dropped), 2/4
    batch = _fake_successes(batch, succeed=[0, 8, 9, 10, 11, 12, 13])
    s = trajectory_summary(batch)
    rb = make_grpo_buffer(G, 10_000, minibatch_size=64, keep_return_bounds=(0.1, 0.9))
    rb.extend(batch)
    data = rb[:]
    kept = data["group_id"].unique().tolist()
    groups = s["group"].unique(sorted=False)
    expected_kept = []
    for g in groups.tolist():
        r = s["success"][s["group"] == g]
        if not 0.1 < float(r.mean()) < 0.9:
            assert g not in kept
            continue
        expected_kept.append(g)
        adv = (r - r.mean()) / r.std().clamp_min(1e-6)  # unbiased std, as MCAdvantage
        rows = data[data["group_id"].squeeze(-1) == g]
        ends = rows["next", "done"].reshape(-1).nonzero().squeeze(-1)
        starts = torch.cat([ends.new_zeros(1), ends[:-1] + 1])
        # every decision of a trajectory carries its trajectory's advantage
        for k, (a, b) in enumerate(zip(starts.tolist(), ends.tolist())):
            got = rows["advantage"][a : b + 1].reshape(-1)
            torch.testing.assert_close(got, torch.full_like(got, float(adv[k])))
    assert sorted(kept) == sorted(expected_kept) and len(kept) == 2


def test_zero_variance_groups_give_zeros_not_nan():
    batch = _fake_successes(_collect(_actor(), B=8), succeed=[0, 1, 2, 3])
    rb = make_grpo_buffer(G, 10_000, minibatch_size=64, keep_return_bounds=None)
    rb.extend(batch)
    adv = rb[:]["advantage"]
    assert torch.isfinite(adv).all() and (adv == 0).all()


def test_all_dropped_step_is_skipped_and_logged(tmp_path):
    # an untrained policy never succeeds: every group is all-fail and dropped
    actor = _actor()
    before = [p.clone() for p in actor.parameters()]
    cfg = GRPOConfig(collector="single", rollouts_per_step=8, group_size=G, steps=1, tasks=[0],
                     eval_init_states=1, progress=False, out=str(tmp_path))
    result = train_grpo(cfg, actor)
    row = result.history[0]
    assert row["train/skipped"] == 1 and row["train/groups_kept"] == 0
    assert row["train/groups_dropped"] == 2
    assert all(torch.equal(a, b) for a, b in zip(before, actor.parameters()))
    assert (tmp_path / "logs").exists() and (tmp_path / "result.json").exists()


def _metrics(history):
    # wall times differ run to run; an interrupted run also evaluates where it stopped
    return [{k: v for k, v in row.items() if not k.startswith(("time/", "eval/"))}
            for row in history]


@pytest.mark.slow
def test_resume_continues_exactly_and_same_seed_same_metrics(tmp_path):
    base = dict(collector="single", rollouts_per_step=8, group_size=G, tasks=[0],
                eval_init_states=1,
                eval_every=0, progress=False, keep_return_bounds=None, lr=1e-3,
                checkpoint_every=1)
    full = train_grpo(GRPOConfig(steps=2, out=str(tmp_path / "a"), **base), _actor())
    again = train_grpo(GRPOConfig(steps=2, out=str(tmp_path / "b"), **base), _actor())
    assert _metrics(full.history) == _metrics(again.history)
    # interrupted after one step, then resumed from its checkpoint
    actor = _actor()
    train_grpo(GRPOConfig(steps=1, out=str(tmp_path / "c"), **base), actor)
    resumed_actor = _actor()
    resumed = train_grpo(GRPOConfig(steps=2, out=str(tmp_path / "c"), **base), resumed_actor)
    assert _metrics(resumed.history) == _metrics(full.history)
    with pytest.raises(ValueError, match="other settings"):
        train_grpo(GRPOConfig(steps=3, out=str(tmp_path / "c"), **{**base, "lr": 1e-4}),
                   _actor())
    final = _actor()
    load_checkpoint(tmp_path / "a" / "checkpoint.pt", modules={"policy": final})
    for a, b in zip(final.parameters(), resumed_actor.parameters()):
        assert torch.equal(a, b)


def test_updates_move_the_policy_and_track_clip_and_kl():
    actor = _actor()
    batch = _fake_successes(_collect(actor, B=8), succeed=[0, 5])
    rb = make_grpo_buffer(G, 10_000, minibatch_size=32, keep_return_bounds=(0.1, 0.9))
    rb.extend(batch)
    loss = make_grpo_loss(actor)
    optim = torch.optim.Adam(actor.parameters(), lr=1e-2)
    kls = []
    for _ in range(6):
        out = loss(rb.sample())
        optim.zero_grad()
        out["loss_objective"].backward()
        optim.step()
        kls.append(abs(float(out["kl_approx"])))
    assert kls[0] == 0.0 and max(kls[1:]) > 0


def test_reference_kl_is_zero_at_the_start_and_grows():
    actor = _actor()
    batch = _collect(actor, B=8, tasks=(0,))
    kl = ReferenceKL(actor)
    assert float(kl(batch)) == pytest.approx(0.0, abs=1e-6)
    with torch.no_grad():
        actor.net.head.bias.add_(torch.randn_like(actor.net.head.bias))
    assert float(kl(batch)) > 0.01
    assert all(not p.requires_grad for p in kl.reference.parameters())


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(rollouts_per_step=10, group_size=4), "multiple of group_size"),
        (dict(group_size=1, rollouts_per_step=8), "group_size"),
        (dict(temperature=0.0), "temperature"),
        (dict(tokens="selectorr"), "tokens"),
        (dict(collector="slurm"), "collector"),
        (dict(suite="spatail"), "spatail"),
        (dict(train_init_states=0), "train_init_states"),
        (dict(sampling="beta"), "sampling must be one of"),
        (dict(noise_std=-0.1), "noise_std must be > 0, got -0.1"),
    ],
)
def test_bad_config_errors(change, match):
    with pytest.raises(ValueError, match=match):
        GRPOConfig(**{"collector": "single", **change}).validate()


def test_bad_input_errors():
    with pytest.raises(ValueError, match="tasks"):
        make_grpo_collector(GRPOConfig(collector="single", tasks=[], rollouts_per_step=8, group_size=4), _actor())
    with pytest.raises(ValueError, match="token-conditioned"):
        make_grpo_collector(GRPOConfig(collector="single", tokens="uniform", rollouts_per_step=8, group_size=4),
                            _actor())
    with pytest.raises(ValueError, match="exploration token"):
        make_grpo_collector(GRPOConfig(collector="single", rollouts_per_step=8, group_size=4),
                            _actor(num_tokens=3))
    batch = _collect(_actor(), B=8, tasks=(0,))
    batch["next", "reward"][0] = float("nan")
    with pytest.raises(ValueError, match="NaN reward"):
        trajectory_summary(batch)
    batch["next", "reward"][0] = 0.0
    batch.set("advantage", torch.zeros(batch.shape[0], 1))
    with pytest.raises(KeyError, match="'adv'"):
        make_grpo_loss(_actor(), advantage_key="adv")(batch)


@pytest.mark.slow
def test_multisync_collector_with_two_workers_gives_whole_groups():
    actor = _actor()
    cfg = GRPOConfig(rollouts_per_step=16, group_size=G, tasks=[0, 1], collector="multisync",
                     num_workers=2)
    collector, env = make_grpo_collector(cfg, actor)
    assert env is None
    try:
        batch = next(iter(collector)).reshape(-1)
    finally:
        collector.shutdown()
    s = trajectory_summary(batch)
    assert len(s["success"]) == 16
    counts = torch.stack([(s["group"] == g).sum() for g in s["group"].unique()])
    assert (counts == G).all() and len(counts) == 4  # worker group ids do not collide


@pytest.mark.slow
def test_multisync_collects_for_a_policy_that_reads_the_instruction_string():
    # the instruction arrives as a string; TorchRL's shared buffers cannot ship one between
    # processes (the worker's send failed in a feeder thread and the collection hung)
    actor = ExTokenActor(instruction="hash", seed=0)
    cfg = GRPOConfig(rollouts_per_step=8, group_size=G, tasks=[0], collector="multisync",
                     num_workers=2)
    collector, _ = make_grpo_collector(cfg, actor)
    try:
        batch = next(iter(collector)).reshape(-1)
    finally:
        collector.shutdown()
    assert len(trajectory_summary(batch)["success"]) == 8
    instructions = batch.get("language_instruction").tolist()
    assert len(instructions) == batch.numel() and all(isinstance(x, str) for x in instructions)
    assert set(instructions) == {"pick up the red cube and place it on the plate"}  # task 0


def test_token_transform_slots_in_per_group():
    actor = _actor(num_tokens=3)
    batch = _collect(actor, B=16, tokens="uniform", token_assignment="per_group",
                     token_draw="at_reset")
    s = trajectory_summary(batch)
    ends = batch["next", "done"].reshape(-1).nonzero().squeeze(-1)
    starts = torch.cat([ends.new_zeros(1), ends[:-1] + 1])
    tok = batch["exploration_token"].reshape(-1)
    for a, b in zip(starts.tolist(), ends.tolist()):  # one token per episode
        assert tok[a : b + 1].unique().numel() == 1
    for g in s["group"].unique():  # and one per group
        assert tok[starts[s["group"] == g]].unique().numel() == 1


def test_config_is_a_plain_dataclass_with_a_paper_preset():
    cfg = GRPOConfig.paper()
    assert cfg.rollouts_per_step == 512 and cfg.steps == 100 and cfg.group_size == 8
    assert dataclasses.asdict(cfg)["clip_epsilon"] == (0.2, 0.28)


def test_anneal_lr_decays_linearly_to_zero():
    cfg = GRPOConfig(collector="single", rollouts_per_step=8, group_size=G, steps=2, tasks=[0], eval_every=0,
                     eval_init_states=1, progress=False, lr=1e-4, anneal_lr=True)
    history = train_grpo(cfg, _actor()).history
    assert [row["charts/lr"] for row in history] == pytest.approx([1e-4, 5e-5])



def _biased_selector(token=2, K=3):
    from torchrl_extoken.modules import TokenSelector

    selector = TokenSelector(num_tokens=K, instruction="task_id", num_tasks=10, seed=0)
    last = [m for m in selector.net.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.bias.zero_()
        last.bias[token] = 50.0  # dominant even at temperature 2
    return selector


def test_extoken_mode_draws_group_tokens_from_the_selector_and_resumes_exactly(tmp_path):
    base = dict(collector="single", rollouts_per_step=8, group_size=G, tasks=[0, 1],
                eval_init_states=2, eval_every=0, progress=False, lr=1e-3,
                tokens="selector", selector_every=1, checkpoint_every=1)
    selector = _biased_selector()
    full = train_grpo(GRPOConfig(steps=2, out=str(tmp_path / "a"), **base),
                      _actor(num_tokens=3), selector=selector)
    # the selector was updated every step on one record per group (2 groups of 4)
    assert [h["selector/num_records"] for h in full.history] == [2, 2]
    # evaluation runs the selector's argmax token on every eval episode
    assert all(t == 2 for row in full.evals[-1]["tokens"] for t in row)
    # resume: the selector's state (weights, optimiser, baseline) is checkpointed too
    train_grpo(GRPOConfig(steps=1, out=str(tmp_path / "b"), **base), _actor(num_tokens=3),
               selector=_biased_selector())
    resumed_selector = _biased_selector()
    resumed = train_grpo(GRPOConfig(steps=2, out=str(tmp_path / "b"), **base),
                         _actor(num_tokens=3), selector=resumed_selector)
    assert _metrics(resumed.history) == _metrics(full.history)
    for a, b in zip(selector.parameters(), resumed_selector.parameters()):
        assert torch.equal(a, b)


def test_extoken_collection_uses_the_selectors_token_per_group():
    collector_cfg = dict(tokens="selector", token_assignment="per_group", token_draw="at_reset")
    config = GRPOConfig(rollouts_per_step=16, group_size=G, tasks=[0, 1], collector="single",
                        **collector_cfg)
    collector, _ = make_grpo_collector(config, _actor(num_tokens=3),
                                       selector=_biased_selector(token=1))
    try:
        with set_exploration_type(ExplorationType.RANDOM):
            batch = next(iter(collector)).reshape(-1)
    finally:
        collector.shutdown()
    assert (batch["exploration_token"] == 1).all()


def test_extoken_mode_bad_input():
    actor = _actor(num_tokens=3)
    cfg = dict(collector="single", rollouts_per_step=8, group_size=G, tasks=[0], steps=1,
               progress=False)
    with pytest.raises(ValueError, match="needs selector="):
        train_grpo(GRPOConfig(tokens="selector", **cfg), actor)
    with pytest.raises(ValueError, match="set tokens='selector'"):
        train_grpo(GRPOConfig(tokens="uniform", **cfg), actor, selector=_biased_selector())
    with pytest.raises(ValueError, match="token_draw='planned'"):
        GRPOConfig(tokens="selector", token_assignment="per_rollout",
                   token_draw="at_reset").validate()
    # a selector drawing at reset lives with the envs: multisync workers cannot honour it
    with pytest.raises(ValueError, match="cannot honour"):
        GRPOConfig(tokens="selector", collector="multisync", token_draw="at_reset").validate()
    with pytest.raises(ValueError, match="token_assignment='per_rollout'"):
        GRPOConfig(tokens="selector", selector_baseline="state").validate()
    with pytest.raises(ValueError, match="selector_epsilon"):
        GRPOConfig(tokens="selector", selector_epsilon=1.0).validate()
    with pytest.raises(ValueError, match="selector_epochs must be an integer >= 1, got 0"):
        GRPOConfig(tokens="selector", selector_epochs=0).validate()
    with pytest.raises(ValueError, match="selector_every must be an integer >= 1, got 2.5"):
        GRPOConfig(tokens="selector", selector_every=2.5).validate()
    with pytest.raises(ValueError, match="K"):
        train_grpo(GRPOConfig(tokens="selector", **cfg), actor,
                   selector=_biased_selector(K=4, token=0))


@pytest.mark.slow
def test_multisync_batches_are_reproducible_in_the_trainers_order():
    # the trainer builds its iterator once, then reseeds before every step; the workers'
    # trajectories then arrive in a varying order, which canonical_order fixes
    from torchrl_extoken.training.grpo_collection import canonical_order, seed_step

    def collect():
        cfg = GRPOConfig(rollouts_per_step=16, group_size=G, tasks=[0, 1],
                         collector="multisync", num_workers=2)
        collector, _ = make_grpo_collector(cfg, _actor())
        try:
            iterator, batches = iter(collector), []
            for step in range(2):
                seed_step(collector, cfg, step)
                with set_exploration_type(ExplorationType.RANDOM):
                    batches.append(canonical_order(next(iterator).reshape(-1)))
        finally:
            collector.shutdown()
        return batches

    for a, b in zip(collect(), collect()):
        assert torch.equal(a["action"], b["action"])
        assert torch.equal(a["group_id"], b["group_id"])


def test_auto_collector_is_multisync_except_with_a_selector_at_reset():
    assert GRPOConfig().resolved_collector == "multisync"
    assert GRPOConfig(tokens="selector").resolved_collector == "multisync"  # planned
    assert GRPOConfig(tokens="selector", token_draw="at_reset").resolved_collector == "single"
    assert GRPOConfig(rollouts_per_step=24, group_size=8).resolved_collector == "single"
    assert GRPOConfig(collector="parallel").resolved_collector == "parallel"


def test_oracle_sweeps_run_only_at_the_evaluations_eval_oracle_every_names(tmp_path):
    actor = ExTokenActor(num_tokens=2, instruction="task_id", num_tasks=10, seed=0)
    cfg = GRPOConfig(collector="single", rollouts_per_step=8, group_size=G, steps=3, tasks=[0],
                     tokens="uniform", eval_every=1, eval_init_states=1, eval_oracle=True,
                     eval_oracle_every=2, progress=False, out=str(tmp_path))
    evals = train_grpo(cfg, actor).evals
    assert [e["step"] for e in evals] == [0, 1, 2, 3]
    # step 1 is not a multiple of 2; the start and the end always sweep
    assert ["oracle" in e for e in evals] == [True, False, True, True]
    assert all(len(e["token_success"]) == 2 for e in evals if "oracle" in e)


def test_eval_num_envs_batches_the_evaluation_without_changing_it():
    from torchrl_extoken.training import evaluate_run

    actor = ExTokenActor(num_tokens=2, instruction="task_id", num_tasks=10, seed=0)
    base = dict(tasks=[0, 1], eval_init_states=3, tokens="uniform", eval_oracle=True)
    whole = evaluate_run(actor, GRPOConfig(**base), episodes=True)
    # 6 (task, init) pairs in batches of 4 and 2 sub-envs
    batched = evaluate_run(actor, GRPOConfig(eval_num_envs=4, **base), episodes=True)
    assert batched["episodes"] == whole["episodes"] and batched["oracle"] == whole["oracle"]
