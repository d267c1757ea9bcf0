"""The GRPO levers of "RL that climbs": learned std, KL control, dynamic init states, peer split."""

import math

import pytest
import torch

from torchrl_extoken.modules import ExTokenActor
from torchrl_extoken.objectives.grpo import make_grpo_buffer, make_grpo_loss
from torchrl_extoken.recipes import RECIPE_GRPO, RECIPE_GRPO_V1
from torchrl_extoken.training.grpo import (
    GRPOConfig,
    _adapt_lr,
    grpo_update,
    make_grpo_collector,
    train_grpo,
)
from torchrl_extoken.training.step_plan import StepPlanner

G = 4


def _actor(**kw):
    return ExTokenActor(instruction="task_id", num_tasks=10, seed=0, sampling="gaussian",
                        log_prob_level="element", **kw)


def _small(**kw):
    return dict(collector="single", rollouts_per_step=8, group_size=G, tasks=[0],
                eval_init_states=1, eval_every=0, progress=False, keep_return_bounds=None,
                **kw)


def test_learned_std_starts_at_the_fixed_std_and_the_first_ratio_is_exactly_one():
    fixed = _actor()
    learned = fixed.with_learned_noise(0.1, (0.01, 0.2))
    assert torch.allclose(learned.net.noise_std_value(), torch.full((4,), 0.1))
    config = GRPOConfig(**_small(noise_std_bounds=(0.01, 0.2), sampling="gaussian"))
    collector, _ = make_grpo_collector(config, learned)
    batch = next(iter(collector)).reshape(-1)
    collector.shutdown()
    batch.set("advantage", torch.randn(batch.shape[0], 1))
    out = make_grpo_loss(learned)(batch)
    assert float(out["kl_approx"]) == 0.0 and float(out["clip_fraction"]) == 0.0
    lp = learned.get_dist(batch.copy()).log_prob(batch["action"])
    assert torch.equal(lp, batch["action_log_prob"])


def _buffer_with_successes(actor, config):
    """One collected step whose first trajectory of each group succeeds: real advantages
    (a random policy never succeeds by itself)."""
    collector, _ = make_grpo_collector(config, actor)
    batch = next(iter(collector)).reshape(-1)
    collector.shutdown()
    # one trajectory of each group succeeds (a random policy never does): real advantages
    done = batch["next", "done"].reshape(-1).nonzero().squeeze(-1)
    reward = torch.zeros_like(batch["next", "reward"])
    reward[done[[0, 4]]] = 1.0
    batch.set(("next", "reward"), reward)
    rb = make_grpo_buffer(G, 10_000, minibatch_size=config.minibatch_size,
                          keep_return_bounds=None)
    rb.extend(batch)
    return rb


def _update(actor, config):
    rb = _buffer_with_successes(actor, config)
    params = [p for p in actor.parameters() if p.requires_grad]
    return grpo_update(rb, make_grpo_loss(actor), torch.optim.Adam(params, lr=config.lr),
                       params, config)


def test_learned_std_moves_and_stays_in_bounds():
    actor = _actor().with_learned_noise(0.1, (0.01, 0.2))
    _update(actor, GRPOConfig(**_small(noise_std_bounds=(0.01, 0.2), lr=0.3, epochs=10,
                                       minibatch_size=16)))
    std = actor.net.noise_std_value().detach()
    assert not torch.allclose(std, torch.full((4,), 0.1))  # the update reached the std
    assert bool(((std > 0.01) & (std < 0.2)).all())


@pytest.mark.slow
def test_learned_std_resumes_exactly(tmp_path):
    base = _small(noise_std_bounds=(0.01, 0.2), lr=3e-2, checkpoint_every=1)
    actor = _actor().with_learned_noise(0.1, (0.01, 0.2))
    full = train_grpo(GRPOConfig(steps=2, out=str(tmp_path / "a"), **base), actor)
    assert "train/noise_std" in full.history[-1]
    part = _actor().with_learned_noise(0.1, (0.01, 0.2))
    train_grpo(GRPOConfig(steps=1, out=str(tmp_path / "b"), **base), part)
    resumed = _actor().with_learned_noise(0.1, (0.01, 0.2))
    train_grpo(GRPOConfig(steps=2, out=str(tmp_path / "b"), **base), resumed)
    assert torch.equal(resumed.net.noise_logit, actor.net.noise_logit)


def test_learned_std_and_the_config_must_agree():
    with pytest.raises(ValueError, match="with_learned_noise"):
        train_grpo(GRPOConfig(steps=1, **_small(noise_std_bounds=(0.01, 0.2))), _actor())
    with pytest.raises(ValueError, match="noise_std_bounds is None"):
        train_grpo(GRPOConfig(steps=1, **_small()), _actor().with_learned_noise())
    with pytest.raises(ValueError, match="learns it"):
        _actor().with_learned_noise().set_distribution(noise_std=0.2)
    with pytest.raises(ValueError, match="strictly inside"):
        _actor().with_learned_noise(0.5, (0.01, 0.2))


def test_target_kl_stops_the_epochs_early():
    base = _small(lr=3e-3, epochs=20, minibatch_size=16)
    free = _update(_actor(), GRPOConfig(**base))
    stopped = _update(_actor(), GRPOConfig(target_kl=1e-4, **base))
    assert 1 <= stopped["train/optim_steps"] < free["train/optim_steps"]


def test_adaptive_lr_follows_the_kl_within_its_range():
    param = torch.nn.Parameter(torch.zeros(1))
    optim = torch.optim.Adam([param], lr=1e-4)
    config = GRPOConfig(lr=1e-4, target_kl=0.01, adaptive_lr=True)
    _adapt_lr(optim, config, kl=0.05)
    assert math.isclose(optim.param_groups[0]["lr"], 1e-4 / 1.5)
    _adapt_lr(optim, config, kl=0.01)  # inside the band: unchanged
    assert math.isclose(optim.param_groups[0]["lr"], 1e-4 / 1.5)
    for _ in range(30):
        _adapt_lr(optim, config, kl=0.0)
    assert math.isclose(optim.param_groups[0]["lr"], 1e-3)  # capped at 10 x lr


def test_skip_solved_passes_over_solved_starts_then_readmits_them():
    config = GRPOConfig(rollouts_per_step=8, group_size=G, tasks=[0], train_init_states=2,
                        skip_solved=3)
    assert config.plans_every_start
    planner = StepPlanner(config)
    counts = [0, 0]
    for step in range(60):
        draw = planner.draw(step)
        for init in draw.init[::G].tolist():
            counts[init] += 1
        # state 0 always solves, state 1 never: 0 is drawn only every 4th time it lands
        planner.record(draw.task, draw.init, (draw.init == 0).float())
    assert 0 < counts[0] < 0.5 * counts[1], counts
    # a start that fails once is no longer solved
    planner.record(torch.tensor([0] * 4), torch.tensor([1] * 4), torch.ones(4))
    planner.record(torch.tensor([0] * 4), torch.tensor([1] * 4), torch.tensor([1., 0, 1, 1]))
    assert (0, 1) not in planner.solved
    # the planner's marks round-trip through its state dict
    planner.record(torch.tensor([0] * 4), torch.tensor([1] * 4), torch.ones(4))
    other = StepPlanner(config)
    other.load_state_dict(planner.state_dict())
    assert other.solved == planner.solved
    assert torch.equal(other.draw(9).init, planner.draw(9).init)


def test_skip_solved_off_keeps_the_draws_of_before():
    config = GRPOConfig(rollouts_per_step=16, group_size=G, tasks=[0, 1], tokens="uniform")
    a = StepPlanner(config, num_tokens=3).draw(4)
    assert a.task.shape == (16,)
    b = StepPlanner(config, num_tokens=3).draw(4)
    assert torch.equal(a.init, b.init) and torch.equal(a.task, b.task)


@pytest.mark.slow
def test_skip_solved_runs_in_the_trainer_and_resumes_exactly(tmp_path):
    base = _small(skip_solved=3, checkpoint_every=1, train_init_states=2)
    full = train_grpo(GRPOConfig(steps=2, out=str(tmp_path / "a"), **base), _actor())
    train_grpo(GRPOConfig(steps=1, out=str(tmp_path / "b"), **base), _actor())
    resumed = train_grpo(GRPOConfig(steps=2, out=str(tmp_path / "b"), **base), _actor())
    assert "train/starts_marked" in full.history[0]
    assert [h["train/success"] for h in resumed.history] == \
        [h["train/success"] for h in full.history]


def test_peer_protocol_trains_on_the_eval_split():
    config = GRPOConfig(**_small(train_split="eval"))
    collector, env = make_grpo_collector(config, _actor())
    assert env.base_env.split == "eval"
    collector.shutdown()


@pytest.mark.parametrize("change, match", [
    (dict(train_split="test"), "train_split must be 'train'"),
    (dict(noise_std_bounds=(0.2, 0.3)), "0 < low < noise_std"),
    (dict(noise_std_bounds=(0.01, 0.2), sampling="bins"), "needs sampling='gaussian'"),
    (dict(target_kl=0.0), "target_kl must be > 0"),
    (dict(adaptive_lr=True), "adapts the learning rate to target_kl"),
    (dict(adaptive_lr=True, target_kl=0.01, anneal_lr=True), "choose one"),
    (dict(skip_solved=-1), "skip_solved must be an integer >= 0"),
    (dict(skip_solved=1.5), "skip_solved must be an integer >= 0"),
])
def test_bad_lever_settings_are_named(change, match):
    with pytest.raises(ValueError, match=match):
        GRPOConfig(**{"collector": "single", **change}).validate()


def test_recipe_v1_is_frozen():
    # the grids recorded before "RL that climbs" resume only with these exact values
    assert RECIPE_GRPO_V1 == dict(group_size=8, sampling="gaussian", noise_std=0.1, lr=3e-5,
                                  epochs=4, minibatch_size=256, eval_decoding="mean",
                                  token_assignment="per_group", selector_every=5)
    GRPOConfig(**RECIPE_GRPO).validate()


def test_mean_offset_starts_bit_identical_and_moves_the_deployed_action():
    actor = _actor(decoding="mean")
    offset = actor.with_mean_offset()
    config = GRPOConfig(**_small(mean_offset=True, lr=0.1, epochs=4, minibatch_size=16))
    collector, _ = make_grpo_collector(config, offset)
    batch = next(iter(collector)).reshape(-1)
    collector.shutdown()
    before = actor.get_dist(batch[:4].copy()).mean
    assert torch.equal(before, offset.get_dist(batch[:4].copy()).mean)
    _update(offset, config)
    assert not torch.allclose(before, offset.get_dist(batch[:4].copy()).mean)
    with pytest.raises(ValueError, match="with_mean_offset"):
        train_grpo(GRPOConfig(steps=1, **_small(mean_offset=True)), _actor())
    with pytest.raises(ValueError, match="needs sampling='gaussian'"):
        GRPOConfig(mean_offset=True, sampling="bins").validate()


def test_chunk_correlated_noise_matches_the_joint_gaussian_and_starts_at_ratio_one():
    from torch import distributions as D

    from torchrl_extoken.modules import BinnedChunkDistribution

    logits = torch.randn(3, 8, 4, 16, generator=torch.Generator().manual_seed(0))
    dist = BinnedChunkDistribution(logits, sampling="gaussian", noise_std=0.1,
                                   noise_correlation=0.8, log_prob_level="element")
    action = dist.sample()
    cov = 0.01 * (0.2 * torch.eye(8) + 0.8 * torch.ones(8, 8))
    joint = D.MultivariateNormal(dist.mean.transpose(-1, -2), covariance_matrix=cov)
    assert dist.log_prob(action).shape == (3, 4)
    assert torch.allclose(dist.log_prob(action), joint.log_prob(action.transpose(-1, -2)),
                          atol=1e-4)
    noise = dist.sample((4000,)) - dist.mean
    corr = torch.corrcoef(torch.stack([noise[:, 0, 0, 0], noise[:, 0, 6, 0]]))[0, 1]
    assert abs(float(corr) - 0.8) < 0.05
    # in the trainer's distribution: the ratio of the first minibatch is exactly 1
    actor = _actor()
    config = GRPOConfig(**_small(noise_correlation=0.8))
    actor.set_distribution(noise_correlation=0.8)
    collector, _ = make_grpo_collector(config, actor)
    batch = next(iter(collector)).reshape(-1)
    collector.shutdown()
    assert batch["action_log_prob"].shape[-1] == 4
    batch.set("advantage", torch.randn(batch.shape[0], 1))
    out = make_grpo_loss(actor)(batch)
    assert float(out["kl_approx"]) == 0.0 and float(out["clip_fraction"]) == 0.0
    with pytest.raises(ValueError, match="noise_correlation must be in"):
        GRPOConfig(noise_correlation=1.0).validate()
    with pytest.raises(ValueError, match="needs sampling='gaussian'"):
        GRPOConfig(noise_correlation=0.5, sampling="bins").validate()


def test_the_learned_std_can_have_its_own_learning_rate():
    from torchrl_extoken.training.grpo import make_policy_optimizer

    actor = _actor().with_learned_noise()
    config = GRPOConfig(**_small(noise_std_bounds=(0.01, 0.2), noise_std_lr=0.3, lr=1e-6,
                                 minibatch_size=16))
    optim = make_policy_optimizer(actor, config)
    assert [g["lr"] for g in optim.param_groups] == [1e-6, 0.3]
    _update(actor, config)  # _update builds its own Adam at config.lr: use the trainer's
    rb = _buffer_with_successes(actor, config)
    before = actor.net.noise_std_value().detach().clone()
    params = [p for p in actor.parameters() if p.requires_grad]
    grpo_update(rb, make_grpo_loss(actor), optim, params, config)
    moved = (actor.net.noise_std_value().detach() - before).abs().max()
    assert float(moved) > 1e-3
    with pytest.raises(ValueError, match="set noise_std_bounds too"):
        GRPOConfig(noise_std_lr=1e-3).validate()


@pytest.mark.slow
def test_gae_advantage_learns_a_value_keeps_every_group_and_resumes_exactly(tmp_path):
    base = _small(advantage="gae", checkpoint_every=1, lr=1e-3)
    full = train_grpo(GRPOConfig(steps=2, out=str(tmp_path / "a"), **base), _actor())
    row = full.history[-1]
    assert row["train/groups_kept"] == 2 and row["train/groups_dropped"] == 0
    assert "value/loss" in row and math.isfinite(row["value/loss"])
    train_grpo(GRPOConfig(steps=1, out=str(tmp_path / "b"), **base), _actor())
    resumed = train_grpo(GRPOConfig(steps=2, out=str(tmp_path / "b"), **base), _actor())
    assert [h["value/loss"] for h in resumed.history] == [h["value/loss"] for h in full.history]
    with pytest.raises(ValueError, match="advantage must be 'group'"):
        GRPOConfig(advantage="critic").validate()


def test_gae_credits_a_success_to_its_own_trajectory():
    from torchrl_extoken.training.value_baseline import GAEBaseline

    actor = _actor()
    config = GRPOConfig(**_small())
    collector, _ = make_grpo_collector(config, actor)
    batch = next(iter(collector)).reshape(-1)
    collector.shutdown()
    done = batch["next", "done"].reshape(-1).nonzero().squeeze(-1)
    reward = torch.zeros_like(batch["next", "reward"])
    reward[done[0]] = 1.0  # the first trajectory succeeds at its last decision
    batch.set(("next", "reward"), reward)
    out = GAEBaseline(31, 10, seed=0).advantages(batch)
    adv = out["advantage"].reshape(-1)
    first = adv[: int(done[0]) + 1]
    rest = adv[int(done[0]) + 1:]
    assert float(first.mean()) > float(rest.mean())
    assert abs(float(adv.mean())) < 1e-5
