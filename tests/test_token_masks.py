"""Per-task token masks: a task with k_t < K tokens never draws, samples or picks the others.

Every place a token is drawn or scored gets the mask (``TokenBook.token_mask()``): the
uniform draw of ExplorationTokenTransform and of StepPlanner, the selector's logits
(``-inf``, so probability 0, finite log-probs, argmax allowed), its epsilon mixture,
REINFORCE and the cross-entropy warm-up. Real components, seeded, no mocks.
"""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_extoken.envs import LiberoLikeEnv, generate_demos
from torchrl_extoken.modules import TemperedCategorical, TokenSelector, TokenSelectorNet
from torchrl_extoken.objectives import TokenReinforceLoss
from torchrl_extoken.tokens import fit_tokens
from torchrl_extoken.training import GRPOConfig, SelectorTrainer, StepPlanner, warmup_selector
from torchrl_extoken.transforms import ExplorationTokenTransform
from torchrl_extoken.validation import MissingKeyError, allowed_tokens, check_token_mask

torch.set_num_threads(1)

K = 4
#: task 0 has 2 tokens, task 1 all 4, task 2 only token 3 (a mask need not be a prefix)
MASK = torch.tensor([[True, True, False, False],
                     [True, True, True, True],
                     [False, False, False, True]])


def _tasks(n: int, seed: int = 0) -> torch.Tensor:
    return torch.randint(3, (n, 1), generator=torch.Generator().manual_seed(seed))


def _obs(n: int, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict({("observation", "state"): torch.randn(n, 31, generator=g),
                       "task_id": _tasks(n, seed)}, [n])


def _never_masked(tokens: torch.Tensor, tasks: torch.Tensor) -> bool:
    return bool(MASK[tasks.reshape(-1), tokens.reshape(-1)].all())


# ---------------------------------------------------------------- the mask itself
def test_check_token_mask_and_allowed_tokens_errors():
    assert check_token_mask(MASK, K).dtype == torch.bool
    with pytest.raises(TypeError, match="token_mask must be a bool tensor"):
        check_token_mask(MASK.long(), K)
    with pytest.raises(ValueError, match=r"shape \[num_tasks, 5\].*got \[3, 4\]"):
        check_token_mask(MASK, 5)
    gap = torch.tensor([[True, False], [False, False]])  # task 1: not in the book
    with pytest.raises(ValueError, match=r"task ids \[1\] have no token"):
        allowed_tokens(gap, torch.tensor([0, 1]))
    with pytest.raises(ValueError, match=r"must lie in \[0, 2\) \(the token mask's rows\)"):
        allowed_tokens(gap, torch.tensor([2]))


# ---------------------------------------------------------------- uniform draws
def test_transform_uniform_draw_never_picks_a_masked_token():
    t = ExplorationTokenTransform(K, token_mask=MASK, seed=0)
    td = t(TensorDict({"task_id": _tasks(3000)}, [3000]))
    tok, task = td["exploration_token"], td["task_id"]
    assert _never_masked(tok, task)
    for k in range(3):  # every allowed token is drawn, with log-prob -log k_t
        sel = task.reshape(-1) == k
        assert tok.reshape(-1)[sel].unique().tolist() == torch.nonzero(MASK[k]).flatten().tolist()
        lp = td["exploration_token_log_prob"].reshape(-1)[sel]
        assert torch.allclose(lp, torch.full_like(lp, -math.log(int(MASK[k].sum()))))
    again = ExplorationTokenTransform(K, token_mask=MASK, seed=0)
    assert torch.equal(again(TensorDict({"task_id": _tasks(3000)}, [3000]))["exploration_token"], tok)
    # without a mask: the unchanged uniform draw over all K
    plain = ExplorationTokenTransform(K, seed=0)(TensorDict({"task_id": _tasks(3000)}, [3000]))
    ref = torch.randint(K, (3000,), generator=torch.Generator().manual_seed(0))
    assert torch.equal(plain["exploration_token"].reshape(-1), ref)


def test_transform_mask_in_an_env_per_group_and_errors():
    base = LiberoLikeEnv("spatial", num_envs=6, group_repeats=2, max_steps=4, instruction_key=None,
                         tasks=[0, 1, 2])
    env = TransformedEnv(base, ExplorationTokenTransform(K, token_mask=MASK, assignment="per_group",
                                                         seed=0))
    env.set_seed(0)
    for _ in range(20):
        td = env.reset()
        assert _never_masked(td["exploration_token"], td["task_id"])
        tok = td["exploration_token"].reshape(3, 2)
        assert bool((tok[:, 0] == tok[:, 1]).all())
    env.close()
    fixed = ExplorationTokenTransform(K, token_mask=MASK, source="fixed", fixed_token=2)
    with pytest.raises(ValueError, match=r"fixed token 2 does not exist for task 0, which has the tokens \[0, 1\]"):
        fixed(TensorDict({"task_id": torch.tensor([[1], [0]])}, [2]))
    with pytest.raises(MissingKeyError, match="token_mask needs each reset sub-env's task id at 'task_id'"):
        ExplorationTokenTransform(K, token_mask=MASK)(TensorDict({}, [2]))
    with pytest.raises(ValueError, match=r"shape \[num_tasks, 6\]"):
        ExplorationTokenTransform(6, token_mask=MASK)


def test_step_planner_uniform_draw_respects_the_mask():
    cfg = GRPOConfig(rollouts_per_step=16, group_size=4, tokens="uniform",
                     token_assignment="per_rollout", tasks=[0, 1, 2])
    planner = StepPlanner(cfg, num_tokens=K, token_mask=MASK)
    seen = {0: set(), 1: set(), 2: set()}
    try:
        for step in range(150):
            draw = planner.draw(step)
            assert _never_masked(draw.token, draw.task)
            counts = MASK.sum(-1)[draw.task].float()
            assert torch.allclose(draw.log_prob, -counts.log())
            for t, k in zip(draw.task.tolist(), draw.token.tolist()):
                seen[t].add(k)
        assert {t: sorted(v) for t, v in seen.items()} == {0: [0, 1], 1: [0, 1, 2, 3], 2: [3]}
        assert torch.equal(planner.draw(7).token, StepPlanner(cfg, num_tokens=K, token_mask=MASK).draw(7).token)
    finally:
        planner.close()
    with pytest.raises(ValueError, match="token_mask needs num_tokens"):
        StepPlanner(GRPOConfig(rollouts_per_step=4, group_size=4), token_mask=MASK)


def test_step_planner_with_selector_needs_a_masked_selector():
    cfg = GRPOConfig(rollouts_per_step=8, group_size=4, tokens="selector",
                     token_assignment="per_rollout", tasks=[0, 2])
    masked = TokenSelector(num_tokens=K, instruction="task_id", num_tasks=3, seed=0, token_mask=MASK)
    planner = StepPlanner(cfg, num_tokens=K, selector=masked, token_mask=MASK)
    try:
        for step in range(10):
            draw = planner.draw(step)
            assert _never_masked(draw.token, draw.task) and torch.isfinite(draw.log_prob).all()
    finally:
        planner.close()
    plain = TokenSelector(num_tokens=K, instruction="task_id", num_tasks=3, seed=0)
    planner = StepPlanner(cfg, num_tokens=K, selector=plain, token_mask=MASK)
    try:
        with pytest.raises(ValueError, match="build the selector with the same token_mask"):
            planner.draw(0)
    finally:
        planner.close()


# ---------------------------------------------------------------- the selector
@pytest.mark.parametrize("epsilon", [0.0, 0.3])
def test_selector_masked_logits_samples_argmax_and_log_probs(epsilon):
    sel = TokenSelector(num_tokens=K, instruction="task_id", num_tasks=3, seed=0, token_mask=MASK,
                        epsilon=epsilon)
    with torch.no_grad():  # make the masked tokens the most attractive ones
        sel.net.head.bias.copy_(torch.tensor([0.0, 0.0, 20.0, 30.0]))
    obs = _obs(2000)
    torch.manual_seed(0)
    out = sel(obs.clone())
    logits = out["exploration_token_logits"]
    task = obs["task_id"].reshape(-1)
    assert bool(torch.isneginf(logits[~MASK[task]]).all()) and bool(torch.isfinite(logits[MASK[task]]).all())
    assert _never_masked(out["exploration_token"], obs["task_id"])
    assert torch.isfinite(out["exploration_token_log_prob"]).all()
    dist = sel.get_dist(obs.clone())
    assert bool((dist.probs[~MASK[task]] == 0).all())
    assert torch.allclose(dist.probs.sum(-1), torch.ones(2000))
    assert torch.isfinite(dist.entropy()).all()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        greedy = sel(obs.clone())["exploration_token"]
    assert _never_masked(greedy, obs["task_id"])
    assert greedy.reshape(-1)[task == 0].unique().tolist() == [0]  # the best of tokens {0, 1}
    assert greedy.reshape(-1)[task == 1].unique().tolist() == [3]
    assert sel.num_tokens == K and "module.0.token_mask" in sel.state_dict()


def test_unmasked_selector_is_unchanged_and_all_masked_rows_raise():
    sel = TokenSelector(num_tokens=K, instruction="task_id", num_tasks=3, seed=0)
    assert not any("token_mask" in k for k in sel.state_dict())
    assert sel.net.in_keys == [("observation", "state"), "task_id"]
    # the net reads the task id for the mask even when its instruction is hashed
    net = TokenSelectorNet(K, instruction="none", token_mask=MASK)
    assert net.in_keys == [("observation", "state"), "task_id"]
    with pytest.raises(ValueError, match=r"Every token's logit is -inf in rows \[1\]"):
        TemperedCategorical(torch.tensor([[0.0, float("-inf")], [float("-inf"), float("-inf")]]))
    with pytest.raises(ValueError, match=r"The task id at key 'task_id' must lie in \[0, 3\)"):
        net(TensorDict({("observation", "state"): torch.zeros(1, 31),
                        "task_id": torch.tensor([[5]])}, [1]))
    eps = TemperedCategorical(torch.tensor([[5.0, 0.0, float("-inf")]]), epsilon=0.5)
    assert eps.probs[0, 2] == 0 and torch.isclose(eps.probs.sum(), torch.tensor(1.0))


def test_reinforce_and_trainer_stay_finite_with_a_mask():
    sel = TokenSelector(num_tokens=K, instruction="task_id", num_tasks=3, seed=0, token_mask=MASK,
                        epsilon=0.1)
    obs = _obs(64, seed=1)
    torch.manual_seed(1)
    records = sel(obs.clone()).select(("observation", "state"), "task_id", "exploration_token")
    records["reward"] = torch.rand(64, 1, generator=torch.Generator().manual_seed(2))
    loss = TokenReinforceLoss(sel, num_tasks=3, entropy_coef=0.05)
    out = loss(records)
    total = out["loss_reinforce"] + out["loss_entropy"]
    assert torch.isfinite(total)
    total.backward()
    grads = [p.grad for p in sel.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    trainer = SelectorTrainer(sel, update_every=1, num_tasks=3, lr=0.05, entropy_coef=0.05, epochs=3)
    for step in range(5):
        trainer.add_records(records)
        metrics = trainer.step(step)
        assert all(math.isfinite(v) for v in metrics.values() if isinstance(v, float))
    assert _never_masked(sel(obs.clone())["exploration_token"], obs["task_id"])


def test_warmup_on_an_auto_book_with_label_smoothing_stays_finite():
    ds = generate_demos("spatial", demos_per_task=8, tasks=[0, 1], seed=0, progress=False)
    book = fit_tokens(ds, K="auto", K_max=4, seed=0)
    mask = book.token_mask()
    sel = TokenSelector(num_tokens=book, instruction="task_id", num_tasks=2, seed=0, token_mask=mask)
    res = warmup_selector(sel, ds, book, steps=30, held_out=0.0, label_smoothing=0.2, seed=0)
    assert all(math.isfinite(h["loss"]) for h in res.history)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        obs = TensorDict({("observation", "state"): ds.td["steps", "observation", "state"][:, 0],
                          "task_id": ds.td["task_id"].reshape(-1, 1)}, [len(ds)])
        greedy = sel(obs)["exploration_token"].reshape(-1)
    assert bool(mask[ds.td["task_id"], greedy].all())


def test_make_env_forwards_the_mask_to_its_uniform_draw():
    from torchrl_extoken.recipes import make_env

    env = make_env("spatial", 6, group_repeats=2, tokens="uniform", num_tokens=K, token_mask=MASK,
                   seed=0, tasks=[0, 2], instruction_key=None, max_steps=4)
    try:
        for _ in range(10):
            td = env.reset()
            assert _never_masked(td["exploration_token"], td["task_id"])
    finally:
        env.close()
    with pytest.raises(ValueError, match="token_mask is used with tokens='uniform' only"):
        make_env("spatial", 2, token_mask=MASK)


def test_grpo_config_token_mask_reaches_the_planner_and_the_training_env():
    """``GRPOConfig.token_mask`` is what ``train_grpo`` hands its planner and its envs."""
    from torchrl_extoken.modules import ExTokenActor
    from torchrl_extoken.training import train_grpo
    from torchrl_extoken.training.grpo_envs import make_grpo_env

    mask = [[True, False, False]] + [[True, True, True]] * 9  # spatial: task 0 has token 0
    cfg = GRPOConfig(rollouts_per_step=32, group_size=4, tasks=[0, 1], tokens="uniform",
                     token_mask=mask, seed=0, collector="single", steps=1, epochs=1,
                     eval_every=0, eval_init_states=1, progress=False).validate()
    assert cfg.token_mask[0] == (True, False, False)  # plain tuples, for JSON and resume
    draw = StepPlanner(cfg, num_tokens=3, token_mask=cfg.token_mask).draw(step=0)
    assert (draw.token[draw.task == 0] == 0).all() and (draw.task == 1).any()
    actor = ExTokenActor(instruction="task_id", num_tasks=10, num_tokens=3, seed=0)
    at_reset = GRPOConfig(**{**cfg.__dict__, "token_draw": "at_reset"})
    td = make_grpo_env(at_reset, actor).reset()
    tokens, tasks = td["exploration_token"].reshape(-1), td["task_id"].reshape(-1)
    assert (tokens[tasks == 0] == 0).all() and (tokens[tasks == 1] > 0).any()
    assert len(train_grpo(cfg, actor).history) == 1
    with pytest.raises(ValueError, match="rows"):
        GRPOConfig(tokens="uniform", token_mask=mask[:3], tasks=[0, 5]).validate()
    with pytest.raises(ValueError, match="token mode"):
        GRPOConfig(token_mask=mask).validate()


def test_evaluation_draws_and_sweeps_only_each_tasks_own_tokens():
    from torchrl_extoken.evaluation import evaluate, evaluate_tokens, uniform_tokens
    from torchrl_extoken.modules import ExTokenActor

    mask = torch.tensor([[True, True, False], [True, False, False]])

    def never_masked(tokens):
        return bool(torch.gather(mask, 1, tokens).all())

    table = uniform_tokens(3, 2, 200, seed=0, allowed=mask)
    assert never_masked(table)
    assert set(table[0].tolist()) == {0, 1}  # both of task 0's tokens are drawn
    actor = ExTokenActor(num_tokens=3, instruction="task_id", num_tasks=2, chunk_size=8,
                         seed=0)
    small = dict(tasks=[0, 1], n_init_states=4, max_steps=8, progress=False)
    res = evaluate(actor, "spatial", tokens="uniform", token_mask=mask, **small)
    assert never_masked(res.tokens)
    with pytest.raises(ValueError, match=r"Token 1 of task row 1 .* is masked: that task has "
                                         r"tokens \[0\] only"):
        evaluate(actor, "spatial", tokens=1, token_mask=mask, **small)
    sweep = evaluate_tokens(actor, "spatial", token_mask=mask, **small)
    assert sweep.success.shape == (3, 2, 4)
    assert sweep.token_mask.tolist() == mask.T.tolist()
    # masked cells were not run: failures, and never a task's best token
    assert not sweep.success[~mask.T].any()
    best = sweep.best_token_per_task()
    assert bool(mask[torch.arange(2), best].all())
