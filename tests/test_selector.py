"""The token selector: its distribution, its warm-up, REINFORCE, and its place in the env."""

from __future__ import annotations

import io
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_extoken.envs import LiberoLikeEnv, get_suite
from torchrl_extoken.modules import TemperedCategorical, TokenSelector, TokenSelectorNet
from torchrl_extoken.objectives import TokenReinforceLoss
from torchrl_extoken.recipes import make_book, make_demos
from torchrl_extoken.training import SelectorTrainer, token_records, warmup_selector
from torchrl_extoken.transforms import ExplorationTokenTransform
from torchrl_extoken.validation import MissingKeyError

S = 31


def _obs(n: int, num_tasks: int = 2, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict({("observation", "state"): torch.randn(n, S, generator=g),
                       "task_id": torch.randint(num_tasks, (n, 1), generator=g)}, [n])


def _selector(k: int = 4, num_tasks: int = 2, **kwargs) -> TokenSelector:
    return TokenSelector(num_tokens=k, instruction="task_id", num_tasks=num_tasks, seed=0,
                         **kwargs)


def _randomise(selector: TokenSelector, seed: int = 1) -> None:
    """A non-uniform head (the fresh one is zero, i.e. uniform)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        selector.net.head.weight.copy_(torch.randn(selector.net.head.weight.shape, generator=g))


# ----------------------------------------------------------------------------- distribution
def test_log_probs_match_get_dist_and_the_tempered_categorical():
    torch.manual_seed(0)
    selector = _selector(temperature=2.0)
    _randomise(selector)
    td = selector(_obs(16))
    token, lp = td["exploration_token"], td["exploration_token_log_prob"]
    assert token.shape == (16, 1) and token.dtype == torch.int64 and lp.shape == (16, 1)
    assert bool(((token >= 0) & (token < 4)).all())
    logits = td["exploration_token_logits"]
    torch.testing.assert_close(selector.get_dist(td).log_prob(token), lp)
    expected = (logits / 2.0).log_softmax(-1).gather(-1, token)
    torch.testing.assert_close(lp, expected)
    # another temperature moves sampling and the log-prob alike
    selector.set_temperature(0.5)
    lp_half = selector.get_dist(td).log_prob(token)
    torch.testing.assert_close(lp_half, (logits / 0.5).log_softmax(-1).gather(-1, token))
    assert not torch.allclose(lp_half, lp)
    td2 = selector(_obs(16, seed=1))
    torch.testing.assert_close(selector.get_dist(td2).log_prob(td2["exploration_token"]),
                               td2["exploration_token_log_prob"])


def test_the_temperature_flattens_the_samples():
    logits = torch.tensor([[3.0, 0.0, 0.0]]).expand(4000, 3)
    torch.manual_seed(0)
    cold = TemperedCategorical(logits, temperature=1.0).sample()
    hot = TemperedCategorical(logits, temperature=4.0).sample()
    p_cold, p_hot = (cold == 0).float().mean(), (hot == 0).float().mean()
    # softmax([3, 0, 0]) = 0.91; softmax([0.75, 0, 0]) = 0.51
    assert abs(float(p_cold) - 0.909) < 0.03 and abs(float(p_hot) - 0.514) < 0.03
    with pytest.raises(ValueError, match="temperature must be > 0"):
        TemperedCategorical(logits, temperature=0.0)


def test_deterministic_interaction_is_the_argmax_of_the_logits():
    selector = _selector()
    _randomise(selector)
    obs = _obs(12)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a = selector(obs.clone())
        b = selector(obs.clone())
    assert torch.equal(a["exploration_token"], b["exploration_token"])
    assert torch.equal(a["exploration_token"],
                       a["exploration_token_logits"].argmax(-1, keepdim=True))
    # the temperature does not move the argmax
    selector.set_temperature(7.0)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        c = selector(obs.clone())
    assert torch.equal(a["exploration_token"], c["exploration_token"])


def test_selector_inputs_and_missing_keys():
    selector = _selector()
    with pytest.raises(MissingKeyError, match=r"the task id at key 'task_id'.*Present keys"):
        selector(TensorDict({("observation", "state"): torch.zeros(2, S)}, [2]))
    with pytest.raises(ValueError, match=r"task id at key 'task_id' must lie in \[0, 2\)"):
        selector(TensorDict({("observation", "state"): torch.zeros(2, S),
                             "task_id": torch.tensor([[0], [5]])}, [2]))
    with pytest.raises(ValueError, match="NaN"):
        selector(TensorDict({("observation", "state"): torch.full((2, S), float("nan")),
                             "task_id": torch.zeros(2, 1, dtype=torch.long)}, [2]))
    # the hashed instruction, and custom keys
    hashed = TokenSelector(num_tokens=3, seed=0, state_key="s", token_key="z",
                           log_prob_key="z_lp")
    out = hashed(TensorDict({"s": torch.zeros(2, S), "language_instruction": "pick"}, [2]))
    assert out["z"].shape == (2, 1) and out["z_lp"].shape == (2, 1)
    # an untrained selector is the uniform draw
    torch.testing.assert_close(out["z_lp"], torch.full((2, 1), -math.log(3)))
    with pytest.raises(ValueError, match="reads nothing"):
        TokenSelectorNet(3, use_state=False, instruction="none")


def test_hf_vision_tower_from_a_local_folder(tmp_path):
    transformers = pytest.importorskip("transformers")
    from torchrl_extoken.modules.hf_vision import HFVisionEncoder

    torch.manual_seed(0)
    cfg = transformers.SiglipVisionConfig(hidden_size=16, intermediate_size=32,
                                          num_hidden_layers=1, num_attention_heads=2,
                                          image_size=16, patch_size=8)
    transformers.SiglipVisionModel(cfg).save_pretrained(tmp_path / "siglip")
    tower = HFVisionEncoder.from_pretrained(tmp_path / "siglip")
    assert tower.out_features == 16
    assert not any(p.requires_grad for p in tower.parameters())
    selector = TokenSelector(num_tokens=3, instruction="none", image_encoder=tower, seed=0)
    td = TensorDict({("observation", "state"): torch.zeros(2, S),
                     ("observation", "image"): torch.randint(0, 255, (2, 3, 64, 64),
                                                             dtype=torch.uint8)}, [2])
    out = selector(td)
    assert out["exploration_token"].shape == (2, 1)
    # only the head trains: the frozen tower gets no gradient
    loss = -selector.get_dist(out).log_prob(out["exploration_token"]).sum()
    loss.backward()
    assert selector.net.head.weight.grad is not None
    with pytest.raises(FileNotFoundError, match="nothing is downloaded"):
        HFVisionEncoder.from_pretrained(tmp_path / "absent")


# ----------------------------------------------------------------------------- warm-up
@pytest.mark.slow
def test_warmup_label_accuracy_beats_chance_on_real_demos():
    demos = make_demos("spatial", 12, tasks=[0, 1], progress=False, seed=0)
    book = make_book(demos, K=3, seed=0)
    selector = TokenSelector(num_tokens=book, instruction="task_id", num_tasks=2, seed=0)
    res = warmup_selector(selector, demos, book, steps=300, lr=3e-3, batch_size=32, seed=0,
                          held_out=0.25)
    assert res.num_train == 18 and res.num_held_out == 6
    assert res.chance == pytest.approx(1 / 3)
    # the initial scene decides which behaviours are feasible, so the demos' tokens are
    # predictable from it: well above chance on the training demos, and above chance on
    # the held-out initial states (measured: 0.89 and 0.67, chance 0.33, majority 0.50)
    assert res.train_accuracy >= 0.75, res.summary()
    assert res.held_out_accuracy > res.chance, res.summary()
    assert res.history[-1]["loss"] < res.history[0]["loss"]
    with pytest.raises(ValueError, match="K=3 tokens per task but the selector picks among K=4"):
        warmup_selector(_selector(4), demos, book, steps=1)


# ----------------------------------------------------------------------------- REINFORCE
def test_reinforce_learns_the_best_token_of_each_state():
    """4 states (tasks), 4 tokens, Bernoulli success; the best token differs per state."""
    torch.manual_seed(0)
    k, n_states, group = 4, 4, 8
    best = torch.tensor([2, 0, 3, 1])
    p = torch.full((n_states, k), 0.2)
    p[torch.arange(n_states), best] = 0.8
    g = torch.Generator().manual_seed(0)
    states = torch.randn(n_states, S, generator=g)
    selector = TokenSelector(num_tokens=k, instruction="task_id", num_tasks=n_states, seed=0)
    trainer = SelectorTrainer(selector, update_every=1, lr=3e-3, num_tasks=n_states,
                              best_tokens=best)
    for step in range(60):
        obs = TensorDict({("observation", "state"): states.repeat(4, 1),
                          "task_id": torch.arange(n_states).repeat(4).reshape(-1, 1)}, [16])
        with torch.no_grad():
            rec = selector(obs)
        success = torch.bernoulli(
            p[rec["task_id"].flatten(), rec["exploration_token"].flatten()][:, None]
            .expand(-1, group), generator=g)
        rec["reward"] = success.mean(-1, keepdim=True)  # the group's mean success
        trainer.add_records(rec)
        metrics = trainer.step(step)
    logits = selector.net(TensorDict({("observation", "state"): states,
                                      "task_id": torch.arange(n_states)[:, None]}, [4]))
    logits = logits["exploration_token_logits"]
    assert torch.equal(logits.argmax(-1), best), logits
    top2 = logits.topk(2, -1).values
    assert bool((top2[:, 0] - top2[:, 1] > 0.5).all()), logits  # a clear margin
    assert metrics["accuracy_to_best"] == 1.0
    # the baseline tracks the tasks' success under the (now sharp) selector
    assert bool((trainer.loss.baseline > 0.5).all()), trainer.loss.baseline


def test_baseline_is_a_running_mean_per_task():
    selector = _selector(3)
    loss = TokenReinforceLoss(selector, num_tasks=2, baseline_decay=0.5)
    rec = TensorDict({("observation", "state"): torch.zeros(3, S),
                      "task_id": torch.tensor([[0], [0], [1]]),
                      "exploration_token": torch.tensor([[0], [1], [2]]),
                      "reward": torch.tensor([[1.0], [0.0], [1.0]])}, [3])
    out = loss(rec)
    # first batch: each task's own mean is both the baseline used and the stored one
    assert loss.baseline.tolist() == [0.5, 1.0]
    assert float(out["mean_advantage"]) == pytest.approx(0.0)
    rec["reward"] = torch.tensor([[0.0], [0.0], [0.0]])
    out = loss(rec)
    # advantage against the stored baseline, *then* the update 0.5*b + 0.5*m
    assert float(out["mean_advantage"]) == pytest.approx(-(0.5 + 0.5 + 1.0) / 3)
    assert loss.baseline.tolist() == [0.25, 0.5]
    # a task absent from the batch keeps its baseline
    loss(rec[:1])
    assert loss.baseline.tolist() == [0.125, 0.5]


def test_trainer_updates_every_n_steps_and_resumes():
    torch.manual_seed(0)
    selector = _selector(3)
    trainer = SelectorTrainer(selector, update_every=5, lr=0.1, num_tasks=2)
    rec = selector(_obs(4)).select(("observation", "state"), "task_id", "exploration_token")
    rec["reward"] = torch.tensor([[1.0], [0.0], [0.5], [0.0]])
    ran = []
    for step in range(10):
        trainer.add_records(rec)
        ran.append(trainer.step(step) is not None)
    assert ran == [False] * 4 + [True] + [False] * 4 + [True]
    assert [m["num_records"] for m in trainer.history] == [20, 20]
    trainer.add_records(rec)
    buffer = io.BytesIO()
    torch.save(trainer.state_dict(), buffer)
    buffer.seek(0)
    state = torch.load(buffer, weights_only=True)
    twin = SelectorTrainer(_selector(3), update_every=5, lr=0.1, num_tasks=2)
    twin.load_state_dict(state)
    assert twin.num_pending == 4
    a, b = trainer.update(10), twin.update(10)
    assert a == b
    for pa, pb in zip(selector.parameters(), twin.selector.parameters()):
        torch.testing.assert_close(pa, pb)


def test_an_update_takes_epochs_gradient_steps_and_moves_the_baseline_once():
    def trained(epochs):
        torch.manual_seed(0)
        selector = _selector(3)
        trainer = SelectorTrainer(selector, update_every=1, lr=0.01, epochs=epochs, num_tasks=2)
        rec = selector(_obs(6)).select(("observation", "state"), "task_id",
                                       "exploration_token")
        rec["reward"] = torch.tensor([[1.0], [0.0], [0.5], [0.0], [1.0], [0.25]])
        trainer.add_records(rec)
        metrics = trainer.step(0)
        return selector, trainer, metrics, rec

    one, t1, m1, rec = trained(1)
    three, t3, m3, _ = trained(3)
    assert t3.optimizer.state_dict()["state"][0]["step"] == 3
    assert t1.optimizer.state_dict()["state"][0]["step"] == 1
    # the baseline is the batch's per-task mean once, not decayed three times
    torch.testing.assert_close(t3.loss.baseline, t1.loss.baseline)
    assert m3["mean_advantage"] == m1["mean_advantage"]
    # two more steps on the same records move the policy further the same way
    base = _selector(3)
    with torch.no_grad():
        lp = [s.get_dist(rec.copy()).log_prob(rec["exploration_token"]).reshape(-1)
              for s in (base, one, three)]
    adv = (rec["reward"].reshape(-1) - t1.loss.baseline[rec["task_id"].reshape(-1)])
    gain = lambda i: float((adv * (lp[i] - lp[0])).sum())  # noqa: E731
    assert gain(2) > gain(1) > 0


# ----------------------------------------------------------------------------- bad input
def _records(k=3):
    return TensorDict({("observation", "state"): torch.zeros(2, S),
                       "task_id": torch.tensor([[0], [1]]),
                       "exploration_token": torch.tensor([[0], [k - 1]]),
                       "reward": torch.tensor([[1.0], [0.0]])}, [2])


def test_mismatched_k_is_refused():
    selector = _selector(3)
    with pytest.raises(ValueError, match="K=5 exploration tokens but the selector picks among K=3"):
        TokenReinforceLoss(selector, num_tokens=5)
    with pytest.raises(ValueError, match="K=3 exploration tokens but this transform draws from K=6"):
        ExplorationTokenTransform(6, source="selector", selector=selector).check_num_tokens(selector)
    loss = TokenReinforceLoss(selector, num_tasks=2)
    with pytest.raises(ValueError, match=r"tokens at key 'exploration_token' must lie in \[0, 3\) "
                                         r"\(the selector's K\), got the value\(s\) \[4\]"):
        loss(_records(k=5))
    with pytest.raises(ValueError, match=r"task ids at key 'task_id' must lie in \[0, 2\)"):
        bad = _records()
        bad["task_id"] = torch.tensor([[0], [2]])
        loss(bad)


def test_nan_rewards_raise_and_leave_the_parameters_unchanged():
    selector = _selector(3)
    trainer = SelectorTrainer(selector, update_every=1, lr=0.1, num_tasks=2)
    before = [p.detach().clone() for p in selector.parameters()]
    for value in (float("nan"), float("inf")):
        rec = _records()
        rec["reward"] = torch.tensor([[1.0], [value]])
        with pytest.raises(ValueError, match=r"reward at key 'reward' holds NaN or infinite "
                                             r"values at batch row\(s\) \[1\]"):
            trainer.add_records(rec)
        with pytest.raises(ValueError, match="NaN or infinite"):
            trainer.loss(rec)
    assert trainer.num_pending == 0 and trainer.step(0) is None
    assert trainer.loss.baseline_initialised.sum() == 0
    for p, q in zip(before, selector.parameters()):
        assert torch.equal(p, q)


def test_empty_and_incomplete_record_sets():
    selector = _selector(3)
    loss = TokenReinforceLoss(selector, num_tasks=2)
    empty = _records()[:0]
    with pytest.raises(ValueError, match="record set is empty"):
        loss(empty)
    with pytest.raises(ValueError, match="record set is empty"):
        SelectorTrainer(selector, num_tasks=2).add_records(empty)
    with pytest.raises(MissingKeyError, match=r"reward of each record at key 'reward'.*Present"):
        loss(_records().exclude("reward"))
    loss.set_keys(reward="success_rate")
    rec = _records()
    rec.rename_key_("reward", "success_rate")
    assert "loss_reinforce" in loss(rec).keys()


# ----------------------------------------------------------------------------- in the env
def test_selector_source_in_the_exploration_token_transform():
    torch.manual_seed(0)
    num_tasks = len(get_suite("spatial").tasks)
    selector = TokenSelector(num_tokens=4, instruction="task_id", num_tasks=num_tasks, seed=0)
    _randomise(selector)
    transform = ExplorationTokenTransform(4, source="selector", selector=selector,
                                          assignment="per_group")
    transform.check_num_tokens(selector)
    env = TransformedEnv(LiberoLikeEnv("spatial", num_envs=4, group_repeats=2, max_steps=6),
                         transform)
    td = env.rollout(4, break_when_any_done=False)
    tok = td["exploration_token"]
    assert tok.shape == (4, 4, 1)
    assert bool((tok == tok[:, :1]).all())  # held for the episode
    assert torch.equal(tok[0], tok[1]) and torch.equal(tok[2], tok[3])  # one per group
    # the log-prob written at reset is the selector's, on the reset observation
    first = td[:, 0]
    torch.testing.assert_close(selector.get_dist(first.clone()).log_prob(first["exploration_token"]),
                               first["exploration_token_log_prob"])
    # deterministic rollouts use the argmax
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(1)
    logits = selector.net(td[:, 0].clone())["exploration_token_logits"]
    assert torch.equal(td["exploration_token"][:, 0], logits.argmax(-1, keepdim=True))


def test_token_records_from_a_rollout():
    num_tasks = len(get_suite("spatial").tasks)
    selector = TokenSelector(num_tokens=4, instruction="task_id", num_tasks=num_tasks, seed=0)
    env = TransformedEnv(LiberoLikeEnv("spatial", num_envs=4, group_repeats=2, max_steps=3),
                         ExplorationTokenTransform(4, source="selector", selector=selector,
                                                   assignment="per_group"))
    td = env.rollout(3, break_when_any_done=False)
    td["collector", "traj_ids"] = torch.arange(4)[:, None].expand(4, 3)
    records = token_records(td)
    assert records.batch_size == (2,)  # one per group
    assert torch.equal(records["group_size"].flatten(), torch.tensor([2, 2]))
    torch.testing.assert_close(records["observation", "state"], td["observation", "state"][::2, 0])
    loss = TokenReinforceLoss(selector, num_tasks=num_tasks)
    assert torch.isfinite(loss(records)["loss_reinforce"])


def test_records_with_instruction_strings_queue_and_checkpoint():
    from tensordict import NonTensorStack

    def records():
        return TensorDict({("observation", "state"): torch.zeros(2, S),
                           "task_id": torch.tensor([[0], [1]]),
                           "language_instruction": NonTensorStack("pick a", "open b"),
                           "exploration_token": torch.tensor([[0], [2]]),
                           "reward": torch.tensor([[1.0], [0.0]])}, [2])

    trainer = SelectorTrainer(TokenSelector(num_tokens=3, seed=0), update_every=2, num_tasks=2)
    trainer.add_records(records())
    trainer.add_records(records())
    buffer = io.BytesIO()
    torch.save(trainer.state_dict(), buffer)
    buffer.seek(0)
    twin = SelectorTrainer(TokenSelector(num_tokens=3, seed=1), update_every=2, num_tasks=2)
    twin.load_state_dict(torch.load(buffer, weights_only=True))
    assert trainer.step(1) == twin.step(1)
    assert trainer.history[0]["num_records"] == 4
