"""Warm-up SFT: chunk samples from demos, the token-conditioned BC loss, warmup()."""

from __future__ import annotations

import os

import pytest
import torch
from tensordict import TensorDict

from torchrl_extoken.checkpoint import load_checkpoint
from torchrl_extoken.envs import generate_demos
from torchrl_extoken.modules import ExTokenActor
from torchrl_extoken.objectives import TokenBCLoss
from torchrl_extoken.training import chunk_dataset, lr_at, warmup

S, A = 31, 4




def _demos(lengths, *, success=None, t_max: int = 12, seed: int = 0) -> TensorDict:
    """A demo TensorDict in the CONTRACTS.md layout; action t of demo d is (d, t, 0, 0)/100."""
    d = len(lengths)
    g = torch.Generator().manual_seed(seed)
    action = torch.zeros(d, t_max, A)
    action[..., 0] = torch.arange(d)[:, None] / 100
    action[..., 1] = torch.arange(t_max)[None, :] / 100
    length = torch.tensor(lengths)
    return TensorDict(
        {
            "task_id": torch.arange(d) % 2,
            "length": length,
            "success": torch.ones(d, dtype=torch.bool) if success is None else torch.tensor(success),
            "steps": TensorDict(
                {
                    ("observation", "state"): torch.randn(d, t_max, S, generator=g),
                    "action": action,
                    "mask": torch.arange(t_max)[None] <= length[:, None],
                },
                [d, t_max],
            ),
        },
        [d],
    )


# ----------------------------------------------------------------------------- chunk_dataset
class TestChunkDataset:
    def test_pairs_padding_and_tokens(self):
        demos = _demos([5, 3])
        data = chunk_dataset(demos, 4, tokens=torch.tensor([2, 0]), instructions=["a", "b"])
        assert data.batch_size == (5 + 3,)
        assert data["action"].shape == (8, 4, A) and data["action_is_pad"].shape == (8, 4)
        # demo 1 (length 3), t = 1: actions 1, 2, then the last action (2) repeated, padded
        row = ((data["demo_index"] == 1) & (data["t"] == 1)).nonzero().item()
        torch.testing.assert_close(data["action"][row, :, 1], torch.tensor([1, 2, 2, 2]) / 100)
        assert data["action_is_pad"][row].tolist() == [False, False, True, True]
        torch.testing.assert_close(
            data["observation", "state"][row], demos["steps", "observation", "state"][1, 1]
        )
        assert data["exploration_token"].squeeze(-1).tolist() == [2] * 5 + [0] * 3
        assert data["task_id"].squeeze(-1).tolist() == [0] * 5 + [1] * 3
        assert list(data["language_instruction"]) == ["a"] * 5 + ["b"] * 3
        # the first chunk of a long demo has no padding
        assert not data["action_is_pad"][0].any()

    def test_subset_success_and_baseline(self):
        demos = _demos([5, 3, 4], success=[True, False, True])
        data = chunk_dataset(demos, 2, demo_indices=[1, 2])
        assert set(data["demo_index"].tolist()) == {2}, "failed demo 1 is dropped"
        assert "exploration_token" not in data.keys()
        assert chunk_dataset(demos, 2, successful_only=False).batch_size == (12,)

    def test_token_book_like_input(self):
        class Book:  # labels of the demos it was fitted on
            labels = torch.tensor([1, 0])
            demo_index = torch.tensor([2, 0])

        data = chunk_dataset(_demos([2, 2, 2]), 2, tokens=Book(), demo_indices=[0, 2])
        assert data["exploration_token"].squeeze(-1).tolist() == [0, 0, 1, 1]
        with pytest.raises(ValueError, match=r"selected demos must be >= 0, got the value\(s\) \[-1\]"):
            chunk_dataset(_demos([2, 2, 2]), 2, tokens=Book())  # demo 1 has no token

    def test_bad_input(self):
        demos = _demos([3, 3])
        with pytest.raises(ValueError, match=r"one token per demo of the dataset \(2\), got 3"):
            chunk_dataset(demos, 2, tokens=torch.tensor([0, 1, 2]))
        with pytest.raises(TypeError, match="integer tensor, got dtype torch.float32"):
            chunk_dataset(demos, 2, tokens=torch.tensor([0.0, 1.0]))
        with pytest.raises(ValueError, match=r"demo_indices must lie in \[0, 2\).*\[5\]"):
            chunk_dataset(demos, 2, demo_indices=[0, 5])
        with pytest.raises(ValueError, match="chunk_size must be an integer >= 1, got 0"):
            chunk_dataset(demos, 0)
        del demos["length"]
        with pytest.raises(KeyError, match="no 'length' entry"):
            chunk_dataset(demos, 2)


# ----------------------------------------------------------------------------- loss
class TestTokenBCLoss:
    def _data(self):
        data = chunk_dataset(_demos([6, 2]), 4, tokens=torch.tensor([0, 1]))
        return data

    def test_outputs_and_padding_is_masked(self):
        actor = ExTokenActor(num_tokens=2, chunk_size=4, instruction="none", seed=0)
        with torch.no_grad():  # far from uniform, so that the NLL depends on the target
            actor.net.head.bias.normal_(std=3.0, generator=torch.Generator().manual_seed(0))
        loss = TokenBCLoss(actor)
        data = self._data()
        out = loss(data)
        assert set(out.keys()) == {"loss_bc", "bin_accuracy", "action_error", "entropy"}
        assert out["loss_bc"].requires_grad
        assert not any(out[k].requires_grad for k in ("bin_accuracy", "action_error", "entropy"))
        changed = data.clone()
        pad = changed["action_is_pad"]
        changed["action"][pad] = -changed["action"][pad] + 0.5
        torch.testing.assert_close(loss(changed)["loss_bc"], out["loss_bc"])
        unmasked = TokenBCLoss(actor, mask_padding=False)  # now the padded steps count
        assert (unmasked(changed)["loss_bc"] - out["loss_bc"]).abs() > 1e-2

    def test_configurable_keys_and_missing_action(self):
        actor = ExTokenActor(num_tokens=2, chunk_size=4, instruction="none", seed=0)
        loss = TokenBCLoss(actor)
        data = self._data().rename_key_("action", "expert_chunk")
        with pytest.raises(KeyError, match="chunk at key 'action'"):
            loss(data)
        loss.set_keys(action="expert_chunk")
        assert "expert_chunk" in loss.in_keys
        assert torch.isfinite(loss(data)["loss_bc"])

    def test_continuous_head_handles_gripper_at_the_bound(self):
        actor = ExTokenActor(num_tokens=2, chunk_size=4, instruction="none", action_head="continuous")
        data = self._data()
        data["action"][..., 3] = 1.0  # the gripper's "close" command is exactly +1
        out = TokenBCLoss(actor)(data)
        assert torch.isfinite(out["loss_bc"]) and torch.isnan(out["bin_accuracy"])


# ----------------------------------------------------------------------------- warmup
def _token_demos(n_per_token: int = 8, t_max: int = 10) -> tuple[TensorDict, torch.Tensor]:
    """Demos that differ only by their token: the same states, token k moves along dx = a_k."""
    targets = torch.tensor([-0.6, 0.0, 0.6])
    d = 3 * n_per_token
    tokens = torch.arange(d) % 3
    g = torch.Generator().manual_seed(0)
    states = torch.randn(1, t_max, S, generator=g).expand(d, t_max, S).clone()
    action = torch.zeros(d, t_max, A)
    action[..., 0] = targets[tokens][:, None]
    demos = TensorDict(
        {
            "task_id": torch.zeros(d, dtype=torch.long),
            "length": torch.full((d,), t_max - 1),
            "success": torch.ones(d, dtype=torch.bool),
            "steps": TensorDict(
                {("observation", "state"): states, "action": action,
                 "mask": torch.ones(d, t_max, dtype=torch.bool)},
                [d, t_max],
            ),
        },
        [d],
    )
    return demos, tokens


@pytest.mark.slow
def test_token_conditioning_is_learned_and_the_baseline_cannot():
    demos, tokens = _token_demos()
    data = chunk_dataset(demos, 4, tokens=tokens)  # one sample set for both policies
    kw = dict(chunk_size=4, instruction="none", num_tokens=3, seed=0)
    tok = ExTokenActor(**kw)
    base = ExTokenActor(use_token=False, **kw)
    r_tok = warmup(tok, data, steps=100, batch_size=32, lr=2e-3, progress=False, seed=0)
    r_base = warmup(base, data, steps=100, batch_size=32, lr=2e-3, progress=False, seed=0)
    first = [int(((data["demo_index"] == i) & (data["t"] == 0)).nonzero()) for i in range(3)]
    probe = data[first]  # tokens 0, 1, 2 on the same observation
    assert probe["exploration_token"].squeeze(-1).tolist() == [0, 1, 2]
    mode = tok.get_dist(probe.clone()).mode[:, 0, 0]
    torch.testing.assert_close(mode, torch.tensor([-0.6, 0.0, 0.6]), atol=0.05, rtol=0)
    # the baseline sees one observation with three answers: >= log(3) / 4 nats per element
    final = lambda r: sum(r.losses()[-3:]) / 3  # noqa: E731
    assert final(r_base) > 0.25
    assert final(r_tok) < final(r_base) - 0.15


@pytest.mark.slow
def test_early_stopping_keeps_the_best_held_out_weights():
    demos, tokens = _token_demos()
    data = chunk_dataset(demos, 4, tokens=tokens)
    val = data[::3].clone()
    actor = ExTokenActor(chunk_size=4, instruction="none", num_tokens=3, seed=0)
    r = warmup(actor, data, steps=400, batch_size=32, lr=2e-3, seed=0, progress=False,
               val_data=val, val_every=20, patience=2)
    losses = [v["val_loss_bc"] for v in r.val_history]
    best = min(losses)
    assert r.best_step == r.val_history[losses.index(best)]["step"]
    # the weights kept are those of the best validation
    with torch.no_grad():
        assert float(TokenBCLoss(actor)(val.clone())["loss_bc"]) == pytest.approx(best, abs=1e-5)
    if r.stopped_early:
        assert r.steps < 400 and len(losses) - 1 - losses.index(best) >= 2
    else:
        assert r.steps == 400
    with pytest.raises(ValueError, match="patience=2 needs val_data"):
        warmup(actor, data, steps=1, patience=2, progress=False)
    with pytest.raises(ValueError, match="does not resume from a checkpoint"):
        warmup(actor, data, steps=1, val_data=val, checkpoint="x.pt", progress=False)


@pytest.fixture(scope="module")
def real_demos():
    return generate_demos("spatial", demos_per_task=6, seed=0, progress=False)


@pytest.mark.slow
def test_warmup_on_real_demos_decreases_the_loss(real_demos, tmp_path):
    ds = real_demos
    tokens = ds.td["mode"]  # ground-truth expert modes stand in for a TokenBook's labels
    data = chunk_dataset(ds, 8, tokens=tokens)
    assert data.batch_size[0] == int(ds.td["length"][ds.td["success"]].sum())
    assert len(set(data["language_instruction"])) == len(ds.meta["instructions"])
    k = int(tokens.max()) + 1
    for use_token in (True, False):  # the baseline's SFT runs on the very same samples
        actor = ExTokenActor(num_tokens=k, use_token=use_token, chunk_size=8, seed=0)
        if use_token:
            actor.check_num_tokens(k)
        result = warmup(
            actor, data, steps=60, batch_size=128, lr=2e-3, seed=0, progress=False,
            checkpoint=tmp_path / f"warmup_{use_token}.pt", checkpoint_every=30,
        )
        losses = result.losses()
        first, last = losses[0], sum(losses[-3:]) / 3
        assert first > 5.0  # ~log(256) = 5.55 at the near-uniform start
        assert last < first - 1.5, (use_token, losses)
        assert result.history[-1]["bin_accuracy"] > result.history[0]["bin_accuracy"] + 0.1
        ckpt = load_checkpoint(tmp_path / f"warmup_{use_token}.pt", modules={"policy": actor})
        assert ckpt.step == 60 and len(ckpt.extra["history"]) == len(result.history)


def test_same_seed_same_weights_and_resume_is_exact(tmp_path):
    demos, tokens = _token_demos(n_per_token=2)
    data = chunk_dataset(demos, 4, tokens=tokens)
    kw = dict(chunk_size=4, instruction="none", num_tokens=3, d_model=32, num_layers=1)
    common = dict(batch_size=16, lr=1e-3, progress=False)

    a = ExTokenActor(seed=0, **kw)
    warmup(a, data, steps=12, seed=3, **common)
    b = ExTokenActor(seed=0, **kw)
    warmup(b, data, steps=12, seed=3, **common)
    c = ExTokenActor(seed=0, **kw)
    warmup(c, data, steps=12, seed=4, **common)
    for (name, p), q in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(p, q), name
    assert any(not torch.equal(p, r) for p, r in zip(a.parameters(), c.parameters()))

    # interrupted after 6 steps, then resumed to 12: the weights of the uninterrupted run
    ckpt = tmp_path / "sub" / "warmup.pt"
    d = ExTokenActor(seed=0, **kw)
    warmup(d, data, steps=6, seed=3, checkpoint=ckpt, **common)
    assert load_checkpoint(ckpt, modules={"policy": ExTokenActor(seed=1, **kw)}).step == 6
    e = ExTokenActor(seed=1, **kw)  # other initial weights: the checkpoint overrides them
    result = warmup(e, data, steps=12, seed=3, checkpoint=ckpt, **common)
    assert result.steps == 12 and result.history[-1]["step"] == 11
    for (name, p), q in zip(a.state_dict().items(), e.state_dict().values()):
        assert torch.equal(p, q), name
    assert os.listdir(ckpt.parent) == ["warmup.pt"], "no temp file is left behind"
    with pytest.raises(ValueError, match="made with seed=3.*this call has seed=5"):
        warmup(ExTokenActor(seed=0, **kw), data, steps=14, seed=5, checkpoint=ckpt, **common)


def test_cosine_schedule_decays_and_resumes_exactly(tmp_path):
    rates = [lr_at(t, 10, 1e-3, "cosine") for t in range(11)]
    assert rates[0] == 1e-3 and rates[-1] == pytest.approx(0.0, abs=1e-18)
    assert all(a > b for a, b in zip(rates, rates[1:])), rates
    assert lr_at(7, 10, 1e-3) == 1e-3
    with pytest.raises(ValueError, match="'linear'.*'constant', 'cosine'"):
        lr_at(0, 10, 1e-3, "linear")

    demos, tokens = _token_demos(n_per_token=2)
    data = chunk_dataset(demos, 4, tokens=tokens)
    kw = dict(chunk_size=4, instruction="none", num_tokens=3, d_model=32, num_layers=1)
    common = dict(batch_size=16, lr=1e-3, seed=3, progress=False)
    a = ExTokenActor(seed=0, **kw)
    warmup(a, data, steps=12, lr_schedule="cosine", **common)
    flat = ExTokenActor(seed=0, **kw)
    warmup(flat, data, steps=12, **common)
    assert any(not torch.equal(p, q) for p, q in zip(a.parameters(), flat.parameters()))

    # a cosine run checkpointed at step 6 of 12 and resumed: the uninterrupted weights
    ckpt = tmp_path / "warmup.pt"
    class Interrupt(Exception):
        pass

    def stop_after_6(grad):  # a parameter's gradient hook fires once per step
        stop_after_6.calls += 1
        if stop_after_6.calls > 6:
            raise Interrupt
        return grad

    stop_after_6.calls = 0
    b = ExTokenActor(seed=0, **kw)
    next(p for p in b.parameters() if p.requires_grad).register_hook(stop_after_6)
    with pytest.raises(Interrupt):
        warmup(b, data, steps=12, lr_schedule="cosine", checkpoint=ckpt, checkpoint_every=3,
               **common)
    assert load_checkpoint(ckpt, modules={"policy": ExTokenActor(seed=1, **kw)}).step == 6
    c = ExTokenActor(seed=1, **kw)
    warmup(c, data, steps=12, lr_schedule="cosine", checkpoint=ckpt, **common)
    for (name, p), q in zip(a.state_dict().items(), c.state_dict().values()):
        assert torch.equal(p, q), name
    # the schedule depends on the run's length: resuming to other steps, or at a
    # constant rate, would not be the run the checkpoint started
    with pytest.raises(ValueError, match="schedule_steps=12.*schedule_steps=20.*change schedule_steps"):
        warmup(ExTokenActor(seed=0, **kw), data, steps=20, lr_schedule="cosine",
               checkpoint=ckpt, **common)
    with pytest.raises(ValueError, match="change lr_schedule, schedule_steps"):
        warmup(ExTokenActor(seed=0, **kw), data, steps=12, checkpoint=ckpt, **common)
    with pytest.raises(ValueError, match="Unknown lr_schedule 'step'; expected one of"):
        warmup(ExTokenActor(seed=0, **kw), data, steps=1, lr_schedule="step", progress=False)


def test_warmup_bad_input():
    demos, tokens = _token_demos(n_per_token=1)
    kw = dict(chunk_size=4, instruction="none", d_model=32, num_layers=1)
    with pytest.raises(KeyError, match="token-conditioned .* no 'exploration_token' entry"):
        warmup(ExTokenActor(num_tokens=3, **kw), chunk_dataset(demos, 4), steps=1, progress=False)
    data = chunk_dataset(demos, 4, tokens=tokens)
    with pytest.raises(ValueError, match=r"\[0, 2\) .*num_tokens.*\[2\]"):
        warmup(ExTokenActor(num_tokens=2, **kw), data, steps=1, progress=False)
