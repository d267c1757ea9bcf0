"""benchmarks/selector_replay.py: the selector's REINFORCE replayed on a known bandit."""

import pytest
import torch
from tensordict import TensorDict

from torchrl_extoken.modules import TokenSelector

LAYOUTS_PER_TASK, K, ROLLOUTS = 100, 3, 8


def _bandit(seed=0):
    """2 tasks; the best token is 0 where state[0] > 0, else 2 (p 0.8 against 0.2)."""
    g = torch.Generator().manual_seed(seed)
    n = 2 * LAYOUTS_PER_TASK
    state = 0.1 * torch.randn(n, 31, generator=g)
    state[:, 0] = torch.where(torch.rand(n, generator=g) < 0.5, -1.0, 1.0)
    obs = TensorDict({("observation", "state"): state,
                      "task_id": torch.arange(2).repeat_interleave(LAYOUTS_PER_TASK)[:, None]},
                     [n])
    best = torch.where(state[:, 0] > 0, 0, 2)
    p = torch.full((n, K), 0.2).scatter_(1, best[:, None], 0.8)
    sampled = (torch.rand(ROLLOUTS, n, K, generator=g) < p).float()
    return obs, p, sampled


def test_held_out_reachable_scores_the_choice_on_the_other_half(load_benchmark):
    bench = load_benchmark("selector_replay")
    # one layout, 2 tokens, 4 rollouts: token 1 wins on the first half (2 of 2) but only
    # 0 of 2 on the second; token 0 wins the second half (1 of 2) and scores 0 on the first
    sampled = torch.tensor([[[0.0, 1.0]], [[0.0, 1.0]], [[1.0, 0.0]], [[0.0, 0.0]]])
    assert bench.held_out_reachable(sampled).item() == 0.0
    assert bench.held_out_reachable(torch.ones(4, 1, 2)).item() == 1.0


@pytest.mark.slow
def test_reinforce_replay_and_the_full_information_fit_learn_a_state_dependent_token(
        load_benchmark):
    bench = load_benchmark("selector_replay")
    obs, p, sampled = _bandit()
    selector = TokenSelector(num_tokens=K, instruction="task_id", num_tasks=2, seed=0)
    before = {k: v.clone() for k, v in selector.state_dict().items()}
    variant = dict(token_assignment="per_group", selector_baseline="task",
                   selector_temperature=1.0, selector_every=2, selector_lr=3e-3,
                   selector_epochs=5)
    run = bench.replay(selector, obs, p, sampled, variant, seed=0, steps=40, budget=128,
                       group_size=8, eval_every=10)
    # a fresh selector is uniform, its argmax token 0: right on about half the layouts
    assert abs(run["start"] - 0.5) < 0.15
    assert [s for s, _ in run["curve"]] == [0, 10, 20, 30, 40]
    assert run["gap_closed"] > 0.5, run
    # the replay trains a copy: the start selector is untouched
    assert all(torch.equal(before[k], v) for k, v in selector.state_dict().items())
    again = bench.replay(selector, obs, p, sampled, variant, seed=0, steps=40, budget=128,
                         group_size=8, eval_every=10)
    assert again == run  # the same seed, the same replay
    fit = bench.full_information_fit(selector, obs, p, sampled, seed=0)
    assert fit["gap_closed"] > 0.5, fit


def test_the_recipes_selector_training_is_the_measured_variant(load_benchmark):
    from torchrl_extoken.recipes import RECIPE_GRPO, RECIPE_SELECTOR
    from torchrl_extoken.training import GRPOConfig

    bench = load_benchmark("selector_learning")
    measured = {**bench.VARIANTS, **bench.EXTRA_VARIANTS}["rollout_state_t1_ep5_entropy"]
    recipe = {**RECIPE_GRPO, **RECIPE_SELECTOR}
    assert {k: recipe[k] for k in measured} == measured
    GRPOConfig(tokens="selector", **recipe).validate()
    # the replay replays the same variant
    assert load_benchmark("selector_replay").VARIANTS["rollout_state_t1_ep5_entropy"] == measured
