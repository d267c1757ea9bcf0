"""Batched evaluation: every (task, init) pair once, success bookkeeping, tokens, errors."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_extoken.envs import generate_demos
from torchrl_extoken.evaluation import (
    EvalResult,
    TokenSweep,
    evaluate,
    evaluate_tokens,
    path_distance,
    token_distinctness,
)
from torchrl_extoken.modules import ExTokenActor
from torchrl_extoken.tokens import StatePathEncoder, fit_tokens

H, K = 8, 3
SMALL = dict(tasks=[0, 1], n_init_states=3, max_steps=16, progress=False)




@pytest.fixture(scope="module")
def actor():
    return ExTokenActor(num_tokens=K, instruction="none", chunk_size=H, seed=0, d_model=32,
                        num_layers=1)


@pytest.fixture(scope="module")
def demos():
    # demo j of a task starts from train init state j (generate_demos' contract)
    return generate_demos("spatial", demos_per_task=5, seed=0, tasks=[0, 1], progress=False)


class DemoReplay(TensorDictModuleBase):
    """A policy that replays each (task, init) pair's demo actions open loop, chunk by chunk.

    It is a real policy (a TensorDict module with a ``chunk_size``), not a stand-in for one
    of ours: the suite is deterministic, so replaying a successful demo succeeds, which
    checks evaluate()'s success, length and path bookkeeping against the demos.
    """

    def __init__(self, demos, chunk_size: int):
        super().__init__()
        self.in_keys, self.out_keys = ["task_id", "init_id"], ["action"]
        self.chunk_size = chunk_size
        td = demos.td
        self.actions = {
            (int(t), int(i)): a
            for t, i, a in zip(td["task_id"], td["init_id"], td["steps", "action"])
        }
        self.cursor: dict[tuple[int, int], int] = {}
        self.first_seen: list[tuple[int, int]] = []

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        pairs = list(zip(td["task_id"].reshape(-1).tolist(), td["init_id"].reshape(-1).tolist()))
        for p in dict.fromkeys(pairs):  # one advance per pair and call (pads share a pair)
            if p not in self.cursor:
                self.first_seen.append(p)
                self.cursor[p] = 0
        chunks = []
        for p in pairs:
            a = self.actions[p]
            t = (self.cursor[p] + torch.arange(self.chunk_size)).clamp(max=a.shape[0] - 1)
            chunks.append(a[t])
        for p in dict.fromkeys(pairs):
            self.cursor[p] += self.chunk_size
        td.set("action", torch.stack(chunks))
        return td


# ----------------------------------------------------------------------------- bookkeeping
@pytest.mark.parametrize(
    "tasks, n_init, num_envs",
    [([0, 1], 3, None), ([0, 1], 3, 4), ([1, 0], 5, 3), ([0], 5, 2)],
    ids=["one-batch", "two-batches", "reordered", "padded-last-batch"],
)
def test_replayed_demos_every_pair_once_success_lengths_paths(demos, tasks, n_init, num_envs):
    policy = DemoReplay(demos, H)
    r = evaluate(policy, "spatial", tokens=None, split="train", tasks=tasks, n_init_states=n_init,
                 record_paths=True, progress=False, num_envs=num_envs)
    pairs = sorted((t, i) for t in tasks for i in range(n_init))
    assert sorted(policy.first_seen) == pairs, "every (task, init) pair is forced exactly once"
    names = ["red_cube_to_plate", "blue_cube_to_plate"]
    assert r.task_ids == tasks and r.task_names == [names[t] for t in tasks]
    assert bool(demos.td["success"].all())
    assert r.success.all() and r.mean == 1.0 and r.per_task() == dict.fromkeys(r.task_names, 1.0)
    assert (r.tokens == -1).all() and r.token_source == "none" and not r.diverged.any()
    td = demos.td
    for d in range(len(demos)):
        t, i, n = int(td["task_id"][d]), int(td["init_id"][d]), int(td["length"][d])
        if t not in tasks or i >= n_init:
            continue
        row = tasks.index(t)
        assert r.lengths[row, i] == n, "length: env steps executed until success"
        # the open-loop replay retraces the demo (float32 actions: tiny physics drift)
        torch.testing.assert_close(r.ee_paths[row, i, : n + 1],
                                   td["steps", "ee_pos"][d, : n + 1], atol=2e-3, rtol=0)
        assert (r.ee_paths[row, i, n:] == r.ee_paths[row, i, n]).all(), "frozen after its end"


def test_trajectories_embed_like_the_demos(demos):
    r = evaluate(DemoReplay(demos, H), "spatial", tokens=None, split="train", tasks=[0, 1],
                 n_init_states=5, record_paths=True, progress=False)
    enc = StatePathEncoder(num_points=16)
    book = fit_tokens(demos, enc, K=2, seed=0)
    traj = r.trajectories()
    assert traj.batch_size == (10,) and traj["steps"].batch_size == (10, r.max_steps + 1)
    emb = enc(traj)
    order = [int(((demos.td["task_id"] == t) & (demos.td["init_id"] == i)).nonzero())
             for t, i in zip(traj["task_id"].tolist(), traj["init_id"].tolist())]
    # the replayed episodes get the tokens of the demos they replay
    assert book.assign(emb, traj["task_id"]).tolist() == book.labels[order].tolist()
    frame = r.task_frame_paths(16)
    assert frame.shape == (2, 5, 16, 3)
    # the task frame's origin is the object's start: the path starts off that origin
    assert frame[..., 0, :2].abs().max() < 0.5


def test_untrained_actor_fails_for_the_full_horizon_and_repeats(actor):
    r = evaluate(actor, "spatial", record_paths=True, **SMALL)
    assert isinstance(r, EvalResult) and repr(r).startswith("EvalResult(suite='spatial'")
    assert r.success.shape == r.tokens.shape == r.lengths.shape == (2, 3)
    assert not r.success.any() and (r.lengths == 16).all()
    assert r.split == "eval" and r.token_source == "uniform" and r.deterministic
    assert ((r.tokens >= 0) & (r.tokens < K)).all()
    again = evaluate(actor, "spatial", record_paths=True, **SMALL)
    split = evaluate(actor, "spatial", record_paths=True, num_envs=4, **SMALL)
    for other in (again, split):  # deterministic, and independent of the batching
        assert torch.equal(other.tokens, r.tokens)
        torch.testing.assert_close(other.state_paths, r.state_paths, atol=1e-5, rtol=0)
    assert not torch.equal(evaluate(actor, "spatial", seed=3, **SMALL).tokens, r.tokens)
    d = r.to_dict(episodes=True)
    json.dumps(d)
    assert d["success_rate"] == 0.0 and d["n_episodes"] == 6 and "success at any time" in d["metric"]
    assert d["episodes"]["lengths"] == [[16] * 3] * 2


def test_eval_states_are_not_train_states(actor):
    train = evaluate(actor, "spatial", tokens=0, split="train", record_paths=True, **SMALL)
    evals = evaluate(actor, "spatial", tokens=0, split="eval", record_paths=True, **SMALL)
    assert not torch.allclose(train.state_paths[:, :, 0], evals.state_paths[:, :, 0])


def test_sampled_actions_are_seeded(actor):
    kw = dict(deterministic=False, record_paths=True, tokens=1, **SMALL)
    a, b = evaluate(actor, "spatial", seed=0, **kw), evaluate(actor, "spatial", seed=0, **kw)
    c = evaluate(actor, "spatial", seed=1, **kw)
    torch.testing.assert_close(a.state_paths, b.state_paths)
    assert path_distance(a.task_frame_paths(), c.task_frame_paths()).min() > 0
    assert torch.get_rng_state().shape[0] > 0  # the global generator is left alone
    state = torch.get_rng_state()
    evaluate(actor, "spatial", seed=5, **kw)
    assert torch.equal(torch.get_rng_state(), state)


# ----------------------------------------------------------------------------- tokens
def test_token_shapes(actor):
    r = evaluate(actor, "spatial", tokens=2, **SMALL)
    assert (r.tokens == 2).all() and r.token_source == "fixed"
    assert r.to_dict()["token_per_task"] == {"red_cube_to_plate": 2, "blue_cube_to_plate": 2}
    r = evaluate(actor, "spatial", tokens=torch.tensor([0, 2]), **SMALL)
    assert r.tokens.tolist() == [[0, 0, 0], [2, 2, 2]] and r.token_source == "per_task"
    table = torch.tensor([[0, 1, 2], [2, 1, 0]])
    r = evaluate(actor, "spatial", tokens=table, **SMALL)
    assert torch.equal(r.tokens, table) and r.token_source == "per_episode"
    # task order follows `tasks`, also by name
    r = evaluate(actor, "spatial", tokens=torch.tensor([1, 0]), tasks=["blue_cube_to_plate", 0],
                 n_init_states=2, max_steps=8, progress=False)
    assert r.task_ids == [1, 0] and r.tokens[:, 0].tolist() == [1, 0]


@pytest.mark.parametrize("instruction", ["hash", "task_id"])
def test_instruction_modes(instruction):
    a = ExTokenActor(num_tokens=2, instruction=instruction, num_tasks=6, chunk_size=H, seed=0,
                     d_model=32, num_layers=1)
    r = evaluate(a, "spatial", **SMALL)
    assert r.success.shape == (2, 3)
    if instruction == "task_id":
        small = ExTokenActor(num_tokens=2, instruction="task_id", num_tasks=1, chunk_size=H)
        with pytest.raises(ValueError, match="num_tasks=1, but suite 'spatial' task id 1"):
            evaluate(small, "spatial", **SMALL)


def test_baseline_and_errors(actor):
    base = ExTokenActor(use_token=False, instruction="none", chunk_size=H, seed=0, d_model=32,
                        num_layers=1)
    assert evaluate(base, "spatial", tokens=None, **SMALL).token_source == "none"
    with pytest.raises(ValueError, match="takes no exploration token .* tokens=None for the baseline"):
        evaluate(base, "spatial", **SMALL)  # the default is 'uniform'
    with pytest.raises(ValueError, match=r"token-conditioned \(K=3\) but tokens=None"):
        evaluate(actor, "spatial", tokens=None, **SMALL)
    with pytest.raises(ValueError, match="Unknown suite 'spacial'"):
        evaluate(actor, "spacial", **SMALL)
    with pytest.raises(ValueError, match="Unknown split 'test'"):
        evaluate(actor, "spatial", split="test", **SMALL)
    with pytest.raises(ValueError, match=r"lie in \[0, 3\) .*got the value\(s\) \[5\]"):
        evaluate(actor, "spatial", tokens=5, **SMALL)
    with pytest.raises(ValueError, match=r"got the value\(s\) \[-1, 3\]"):
        evaluate(actor, "spatial", tokens=torch.tensor([3, -1]), **SMALL)
    with pytest.raises(ValueError, match=r"shape \[n_tasks\] = \[2\] .* \[2, 3\] .*got \[3\]"):
        evaluate(actor, "spatial", tokens=torch.tensor([0, 1, 2]), **SMALL)
    with pytest.raises(TypeError, match="Exploration tokens must be an integer tensor, got dtype torch.float32"):
        evaluate(actor, "spatial", tokens=torch.tensor([0.0, 1.0]), **SMALL)
    with pytest.raises(ValueError, match="Unknown tokens 'argmax'"):
        evaluate(actor, "spatial", tokens="argmax", **SMALL)
    with pytest.raises(ValueError, match="n_init_states=51 exceeds the 50"):
        evaluate(actor, "spatial", n_init_states=51, tasks=[0], progress=False)
    with pytest.raises(ValueError, match=r"Task id 99 out of range for suite 'spatial'"):
        evaluate(actor, "spatial", tasks=[99], progress=False)
    with pytest.raises(ValueError, match="Unknown task 'nope'"):
        evaluate(actor, "spatial", tasks=["nope"], progress=False)
    with pytest.raises(ValueError, match="num_envs must be an integer >= 1, got 0"):
        evaluate(actor, "spatial", num_envs=0, **SMALL)
    with pytest.raises(ValueError, match="K=4 exceeds the policy's num_tokens=3"):
        evaluate_tokens(actor, "spatial", 4, **SMALL)
    with pytest.raises(ValueError, match="needs a token-conditioned policy"):
        evaluate_tokens(base, "spatial", **SMALL)
    with pytest.raises(ValueError, match="needs K >= 2"):
        token_distinctness(actor, "spatial", 1, **SMALL)


# ----------------------------------------------------------------------------- sweeps
def test_token_sweep_select_equals_direct_evaluation(actor):
    sweep = evaluate_tokens(actor, "spatial", record_paths=True, **SMALL)
    assert isinstance(sweep, TokenSweep) and sweep.K == K
    assert sweep.success.shape == (K, 2, 3) and sweep.rates().shape == (K, 2)
    for k, r in enumerate(sweep.results):
        assert (r.tokens == k).all()
    table = torch.tensor([[0, 1, 2], [2, 2, 1]])
    picked = sweep.select(table)
    direct = evaluate(actor, "spatial", tokens=table, record_paths=True, **SMALL)
    assert torch.equal(picked.tokens, direct.tokens) and torch.equal(picked.lengths, direct.lengths)
    torch.testing.assert_close(picked.state_paths, direct.state_paths, atol=1e-5, rtol=0)
    json.dumps(sweep.to_dict())


def test_best_token_and_oracle_bookkeeping(actor):
    sweep = evaluate_tokens(actor, "spatial", **SMALL)
    # set known outcomes on the real results: [K=3, 2 tasks, 3 init states]
    success = torch.tensor([
        [[1, 0, 0], [0, 0, 0]],
        [[0, 1, 1], [0, 0, 0]],
        [[0, 0, 0], [1, 0, 0]],
    ], dtype=torch.bool)
    sweep = TokenSweep([dataclasses.replace(r, success=success[k])
                        for k, r in enumerate(sweep.results)])
    assert sweep.best_token_per_task().tolist() == [1, 2]
    assert sweep.best_token_per_task(on=[0]).tolist() == [0, 2]  # ties go to the lowest id
    other = TokenSweep([dataclasses.replace(r, success=success[(k + 1) % K])
                        for k, r in enumerate(sweep.results)])
    assert sweep.best_token_per_task(on=other).tolist() == [0, 1]
    oracle = sweep.oracle()
    assert oracle.success.tolist() == [[True, True, True], [True, False, False]]
    assert oracle.tokens.tolist() == [[0, 1, 1], [2, 0, 0]]
    assert oracle.mean == pytest.approx(4 / 6) and "upper bound" in oracle.to_dict()["note"]
    best = sweep.select(sweep.best_token_per_task())
    assert best.per_task() == {"red_cube_to_plate": pytest.approx(2 / 3),
                               "blue_cube_to_plate": pytest.approx(1 / 3)}
    with pytest.raises(ValueError, match=r"in \[0, 3\), got \[7\]"):
        sweep.best_token_per_task(on=[7])


def test_path_distance_and_distinctness_shapes(actor):
    a, b = torch.zeros(4, 3), torch.zeros(4, 3)
    b[:, 0] = 0.1
    assert path_distance(a, b).item() == pytest.approx(0.1)
    with pytest.raises(ValueError, match="same shape"):
        path_distance(a, b[:2])
    d = token_distinctness(actor, "spatial", K, **SMALL)
    assert d.within > 0 and d.between > 0 and d.ratio == pytest.approx(d.between / d.within)
    assert set(d.per_task) == {"red_cube_to_plate", "blue_cube_to_plate"}
    json.dumps(d.to_dict())
