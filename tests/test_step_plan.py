"""Planned steps: tokens and init states drawn in the main process, applied in any collector;
selector_only; per-rollout tokens; the selector's levers (state baseline, epsilon,
label smoothing)."""

import copy
import pickle

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_extoken.envs import LiberoLikeEnv
from torchrl_extoken.modules import ExTokenActor, TemperedCategorical, TokenSelector
from torchrl_extoken.objectives import TokenReinforceLoss
from torchrl_extoken.training import GRPOConfig, StepPlanner, token_records, train_grpo
from torchrl_extoken.training.grpo_collection import (
    canonical_order,
    make_grpo_collector,
    trajectory_summary,
)
from torchrl_extoken.transforms import PlannedResets, ResetPlan

G = 4


def _actor(**kw):
    return ExTokenActor(instruction="task_id", num_tasks=10, seed=0, num_tokens=3, **kw)


def _selector(seed=0):
    return TokenSelector(num_tokens=3, instruction="task_id", num_tasks=10, seed=seed)


def _starts(batch):
    ends = batch["next", "done"].reshape(-1).nonzero().squeeze(-1)
    return torch.cat([ends.new_zeros(1), ends[:-1] + 1])


# ---------------------------------------------------------------- the plan


def test_reset_plan_is_shared_through_pickling_and_views():
    plan = ResetPlan(4, share=True)
    try:
        worker = pickle.loads(pickle.dumps(plan.view(2, 2)))
        plan.write(task=[0, 0, 5, 5], init=[1, 1, 9, 9], token=[2, 2, 1, 0],
                   log_prob=[-0.1, -0.2, -0.3, -0.4])
        assert worker.version == 1
        assert worker.task.tolist() == [5, 5] and worker.init.tolist() == [9, 9]
        assert worker.token.tolist() == [1, 0]
        assert torch.allclose(worker.log_prob, torch.tensor([-0.3, -0.4]))
        with pytest.raises(ValueError, match="out of the plan's 4 rows"):
            plan.view(3, 2)
    finally:
        plan.close()


def test_planned_resets_apply_at_full_resets_and_carry_the_token():
    plan = ResetPlan(4)
    env = TransformedEnv(LiberoLikeEnv("spatial", num_envs=4, group_repeats=2),
                         PlannedResets(plan, num_tokens=3))
    plan.write(task=[2, 2, 7, 7], init=[11, 11, 3, 3], token=[0, 1, 2, 2])
    td = env.reset()
    assert td["task_id"].flatten().tolist() == [2, 2, 7, 7]
    assert td["init_id"].flatten().tolist() == [11, 11, 3, 3]
    roll = env.rollout(3, auto_reset=False, tensordict=td)
    assert (roll["exploration_token"].squeeze(-1) == torch.tensor([0, 1, 2, 2])[:, None]).all()
    # every full reset starts from the plan; a partial one keeps the planned token
    assert env.reset()["init_id"].flatten().tolist() == [11, 11, 3, 3]
    partial = env.reset(TensorDict({"_reset": torch.tensor([[True], [False], [False],
                                                            [False]])}, [4]))
    assert int(partial["exploration_token"][0]) == 0


def test_planner_spreads_a_group_over_tokens_per_rollout_and_not_per_group():
    common = dict(rollouts_per_step=64, group_size=8, tasks=[0, 1, 2], tokens="uniform")
    per_rollout = StepPlanner(GRPOConfig(token_assignment="per_rollout", **common),
                              num_tokens=3).draw(0)
    per_group = StepPlanner(GRPOConfig(token_assignment="per_group", **common),
                            num_tokens=3).draw(0)
    for draw in (per_rollout, per_group):  # a group shares its start either way
        assert (draw.task.reshape(8, 8) == draw.task.reshape(8, 8)[:, :1]).all()
        assert (draw.init.reshape(8, 8) == draw.init.reshape(8, 8)[:, :1]).all()
        assert set(draw.task.tolist()) <= {0, 1, 2}
    assert (per_group.token.reshape(8, 8) == per_group.token.reshape(8, 8)[:, :1]).all()
    distinct = [len(set(row)) for row in per_rollout.token.reshape(8, 8).tolist()]
    # 8 uniform draws from 3 tokens: P(one token only) = 3 / 3^8, P(all 3) ~ 0.92
    assert min(distinct) >= 2 and sum(d == 3 for d in distinct) >= 5
    # the plan is a function of (seed, step): another step, other starts
    again = StepPlanner(GRPOConfig(token_assignment="per_rollout", **common), num_tokens=3)
    assert torch.equal(again.draw(0).token, per_rollout.token)
    assert not torch.equal(again.draw(1).init, per_rollout.init)


def test_planner_samples_the_selectors_tempered_mixed_distribution():
    selector = _selector()
    last = [m for m in selector.net.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor([0.0, 2.0, 0.0]))
    cfg = GRPOConfig(rollouts_per_step=512, group_size=8, tasks=[0], tokens="selector",
                     token_assignment="per_rollout")
    selector.set_temperature(2.0).set_epsilon(0.3)
    draw = StepPlanner(cfg, num_tokens=3, selector=selector).draw(0)
    want = TemperedCategorical(torch.tensor([0.0, 2.0, 0.0]), temperature=2.0,
                               epsilon=0.3).probs
    freq = torch.bincount(draw.token, minlength=3).float() / 512
    assert torch.allclose(freq, want, atol=0.06)  # ~3 standard errors at n = 512
    assert torch.allclose(draw.log_prob, want.log()[draw.token], atol=1e-6)
    # the group's initial observation is what the selector read
    assert draw.observation["task_id"].flatten().tolist() == [0] * 64


# ---------------------------------------------------------------- collectors


def _collect_planned(collector_kind, selector, step=0):
    cfg = GRPOConfig(rollouts_per_step=16, group_size=G, tasks=[0, 1], tokens="selector",
                     token_assignment="per_rollout", collector=collector_kind,
                     num_workers=2, seed=3)
    planner = StepPlanner(cfg, num_tokens=3, selector=selector)
    plan = ResetPlan(16, share=True)
    collector, _ = make_grpo_collector(cfg, _actor(), plan=plan)
    try:
        draw = planner.draw(step)
        plan.write(task=draw.task, init=draw.init, token=draw.token, log_prob=draw.log_prob)
        collector.set_seed(0)
        with set_exploration_type(ExplorationType.RANDOM):
            batch = canonical_order(next(iter(collector)).reshape(-1))
    finally:
        collector.shutdown()
        plan.close()
    return draw, batch


@pytest.mark.slow
def test_multisync_extoken_records_equal_the_one_process_path():
    selector = _selector()
    draws, records = {}, {}
    for kind in ("single", "multisync"):
        draw, batch = _collect_planned(kind, selector)
        starts = _starts(batch)
        # every trajectory started where the plan said, with the plan's token
        assert batch["task_id"].reshape(-1)[starts].tolist() == draw.task.tolist()
        assert batch["init_id"].reshape(-1)[starts].tolist() == draw.init.tolist()
        assert batch["exploration_token"].reshape(-1)[starts].tolist() == draw.token.tolist()
        # and from the initial observation the selector read in this process
        obs = draw.observation["observation", "state"].repeat_interleave(G, 0)
        assert torch.equal(batch["observation", "state"][starts], obs)
        draws[kind] = draw
        records[kind] = token_records(batch, in_keys=[("observation", "state"), "task_id"])
    for key in ("task", "init", "token", "log_prob"):
        assert torch.equal(getattr(draws["single"], key), getattr(draws["multisync"], key))
    a, b = records["single"], records["multisync"]
    for key in (("observation", "state"), "task_id", "exploration_token", "group_size"):
        assert torch.equal(a[key], b[key]), key


def test_ratio_is_one_at_the_first_minibatch_with_planned_tokens():
    cfg = GRPOConfig(rollouts_per_step=16, group_size=G, tasks=[0], steps=1, eval_every=0,
                     eval_init_states=1, tokens="uniform", token_assignment="per_rollout",
                     collector="single", progress=False, keep_return_bounds=None)
    result = train_grpo(cfg, _actor())
    assert result.history[0]["losses/ratio_first"] == pytest.approx(1.0, abs=1e-6)


# ---------------------------------------------------------------- selector_only


def test_selector_only_leaves_the_policy_bit_identical_and_trains_the_selector():
    actor, selector = _actor(), _selector()
    before = copy.deepcopy(actor.state_dict())
    cfg = GRPOConfig(rollouts_per_step=16, group_size=G, tasks=[0, 1], steps=2,
                     eval_every=0, eval_init_states=1, tokens="selector", update_policy=False,
                     token_assignment="per_rollout", selector_baseline="state",
                     selector_every=1, collector="single", progress=False)
    result = train_grpo(cfg, actor, selector=selector)
    assert all(torch.equal(before[k], v) for k, v in actor.state_dict().items())
    assert all(h["train/skipped"] == 1 for h in result.history)
    assert all(h["selector/num_records"] >= 4 for h in result.history)  # >= 1 per group


def test_selector_only_bad_input():
    base = dict(rollouts_per_step=16, group_size=G, tasks=[0], steps=1, collector="single",
                progress=False)
    with pytest.raises(ValueError, match="tokens='selector'"):
        GRPOConfig(update_policy=False, **base).validate()
    with pytest.raises(ValueError, match=r"use_token=False"):
        train_grpo(GRPOConfig(update_policy=False, tokens="selector", **base),
                   ExTokenActor(instruction="task_id", num_tasks=10, seed=0, use_token=False),
                   selector=_selector())


def test_groups_that_do_not_divide_over_workers_are_refused():
    with pytest.raises(ValueError, match="does not divide"):
        GRPOConfig(rollouts_per_step=24, group_size=8, collector="multisync",
                   num_workers=2).validate()
    with pytest.raises(ValueError, match="needs the step's ResetPlan"):
        make_grpo_collector(GRPOConfig(rollouts_per_step=16, group_size=G, tokens="uniform",
                                       collector="single"), _actor())


# ---------------------------------------------------------------- the levers


def test_state_baseline_compares_tokens_at_the_same_state():
    selector = _selector()
    last = [m for m in selector.net.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.bias.copy_(torch.tensor([1.0, 0.0, -1.0]))  # log-probs that differ by token
    loss = TokenReinforceLoss(selector, num_tasks=10, baseline="state")
    # one group (8 rollouts): token 0 succeeded 2/2, token 1 0/6; a second group, one token
    records = TensorDict({
        ("observation", "state"): torch.zeros(3, 31),
        "task_id": torch.zeros(3, 1, dtype=torch.long),
        "exploration_token": torch.tensor([[0], [1], [2]]),
        "reward": torch.tensor([[1.0], [0.0], [0.5]]),
        "group_id": torch.tensor([[7], [7], [9]]),
        "group_size": torch.tensor([[2], [6], [8]]),
    }, [3])
    out = loss(records)
    lp = selector.get_dist(records.copy()).log_prob(records["exploration_token"]).reshape(-1)
    adv = torch.tensor([0.75, -0.25, 0.0]) * 8 / 7  # leave-one-out, group mean 0.25
    want = -(torch.tensor([2.0, 6.0, 8.0]) * adv * lp.detach()).sum() / 16
    assert abs(float(want)) > 0.02 and torch.allclose(out["loss_reinforce"], want)
    with pytest.raises(ValueError, match="group_size"):
        loss(records.exclude("group_size"))
    with pytest.raises(ValueError, match="baseline must be one of"):
        TokenReinforceLoss(selector, baseline="batch")


def test_epsilon_and_label_smoothing_keep_the_selector_exploring():
    from torchrl_extoken.recipes import make_book, make_demos, make_selector
    from torchrl_extoken.training import selector_samples

    dist = TemperedCategorical(torch.tensor([[30.0, 0.0, 0.0]]), temperature=1.0, epsilon=0.3)
    assert float(dist.probs.min()) == pytest.approx(0.1, abs=1e-6)
    with pytest.raises(ValueError, match="epsilon"):
        TokenSelector(num_tokens=3, seed=0, epsilon=1.0)
    demos = make_demos("spatial", 12, tasks=[0, 1], progress=False)
    book = make_book(demos, K=3)
    entropy = {}
    for eps in (0.0, 0.4):
        sel, _ = make_selector(demos, book, steps=150, label_smoothing=eps)
        td = selector_samples(demos, book)
        entropy[eps] = float(sel.get_dist(td.copy()).entropy().mean())
    assert entropy[0.4] > entropy[0.0] + 0.05
    with pytest.raises(ValueError, match="label_smoothing"):
        make_selector(demos, book, steps=1, label_smoothing=1.0)


def test_trajectories_of_a_planned_uniform_step_are_whole_groups():
    draw, batch = None, None
    cfg = GRPOConfig(rollouts_per_step=16, group_size=G, tasks=[0, 1], tokens="uniform",
                     token_assignment="per_group", collector="single")
    planner = StepPlanner(cfg, num_tokens=3)
    plan = ResetPlan(16)
    collector, _ = make_grpo_collector(cfg, _actor(), plan=plan)
    try:
        draw = planner.draw(5)
        plan.write(task=draw.task, init=draw.init, token=draw.token, log_prob=draw.log_prob)
        with set_exploration_type(ExplorationType.RANDOM):
            batch = next(iter(collector)).reshape(-1)
    finally:
        collector.shutdown()
    s = trajectory_summary(batch)
    _, counts = s["group"].unique(return_counts=True)
    assert (counts == G).all() and len(counts) == 4
    lp = batch["exploration_token_log_prob"].reshape(-1)
    assert torch.allclose(lp, torch.full_like(lp, -torch.log(torch.tensor(3.0))))
