"""Token following: does an episode execute the mode its token stands for?

Real components: scripted-expert demos, task-frame tokens (K=3, one per mode), and expert
rollouts on *eval* init states in the real batched MuJoCo sim, packed into the
EvalResult that :func:`evaluate` returns, so :func:`token_following` reads them through
the same path as policy rollouts. An expert that executes its token's mode must score
about 1, one given another mode's token about 0.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchrl_extoken.envs import generate_demos
from torchrl_extoken.envs.suite.experts import rollout_experts
from torchrl_extoken.envs.suite.suites import get_suite, init_states
from torchrl_extoken.evaluation import (
    EvalResult,
    TokenSweep,
    evaluate,
    feasible_tokens,
    token_following,
)
from torchrl_extoken.modules import ExTokenActor
from torchrl_extoken.tokens import StatePathEncoder, cluster_modes, fit_tokens

N_INIT = 10


def _expert_result(suite: str, task: int, mode_of_init, token_of_init) -> EvalResult:
    """Expert episodes on the first eval init states, recorded like evaluate(record_paths=True)."""
    s = get_suite(suite)
    layouts, _ = init_states(suite, task, "eval", N_INIT)
    out = rollout_experts(suite, task, list(range(N_INIT)), list(mode_of_init), split="eval",
                          rng=np.random.default_rng(0))
    frames = [s.tasks[task].frame(layouts[i]) for i in range(N_INIT)]
    return EvalResult(
        suite=suite, split="eval", task_ids=[task], task_names=[s.task_names[task]],
        success=torch.as_tensor(out["success"])[None], tokens=torch.as_tensor(token_of_init)[None],
        lengths=torch.as_tensor(out["length"])[None], diverged=torch.zeros(1, N_INIT, dtype=torch.bool),
        token_source="per_episode", deterministic=True, seed=0, max_steps=s.max_steps,
        chunk_size=1, state_paths=torch.as_tensor(out["states"], dtype=torch.float32)[None],
        frame_origin=torch.tensor(np.stack([f[0] for f in frames]), dtype=torch.float32)[None],
        frame_yaw=torch.tensor([f[1] for f in frames], dtype=torch.float32)[None],
    )


@pytest.fixture(scope="module", params=[("spatial", 0), ("object", 4)])
def case(request):
    suite, task = request.param
    ds = generate_demos(suite, demos_per_task=24, seed=0, tasks=[task], progress=False)
    book = fit_tokens(ds, StatePathEncoder(), K=3, seed=0)
    meaning = cluster_modes(book, ds)[task]
    assert sorted(meaning.tolist()) == [0, 1, 2]  # one token per mode
    token_of_mode = {int(m): k for k, m in enumerate(meaning.tolist())}
    fam = get_suite(suite).tasks[task]
    layouts, variants = init_states(suite, task, "eval", N_INIT)
    feasible = [np.flatnonzero(fam.feasible_modes(layouts[i], variants[i])) for i in range(N_INIT)]
    return suite, task, ds, book, token_of_mode, feasible


def test_expert_follows_its_own_token_and_not_another(case):
    suite, task, ds, book, token_of_mode, feasible = case
    # every init state: the expert runs a feasible mode, cycling through them
    modes = [int(f[i % len(f)]) for i, f in enumerate(feasible)]
    right = [token_of_mode[m] for m in modes]
    wrong = [token_of_mode[(m + 1) % 3] for m in modes]
    matched = token_following(_expert_result(suite, task, modes, right), book, ds)
    mismatched = token_following(_expert_result(suite, task, modes, wrong), book, ds, tokens="all")
    n_multi = sum(len(f) >= 2 for f in feasible)
    assert matched.n_counted == n_multi >= 5, matched.to_dict()
    assert matched.n_skipped_single_mode == N_INIT - n_multi
    assert matched.n_skipped_infeasible == 0
    assert matched.following >= 0.9, matched.to_dict()
    assert mismatched.n_counted == n_multi and mismatched.following <= 0.1, mismatched.to_dict()
    # counting feasible token modes only: a wrong token to a blocked mode is left out
    blocked = sum(len(f) >= 2 and (m + 1) % 3 not in f for m, f in zip(modes, feasible))
    wrong_feasible = token_following(_expert_result(suite, task, modes, wrong), book, ds)
    assert wrong_feasible.n_skipped_infeasible == blocked
    assert wrong_feasible.n_counted == n_multi - blocked
    assert wrong_feasible.n_counted == 0 or wrong_feasible.following <= 0.1
    assert set(matched.per_task) == {get_suite(suite).task_names[task]}
    # the confusion table puts every counted episode on its diagonal
    diag = sum(c.get(m, 0) for m, c in next(iter(matched.per_mode.values())).items())
    assert diag == matched.n_followed
    # a sweep counts every token's episodes; successful-only counting keeps the experts'
    sweep = TokenSweep([_expert_result(suite, task, modes, right),
                        _expert_result(suite, task, modes, wrong)])
    both = token_following(sweep, book, ds, episodes="success", tokens="all")
    assert both.n_counted <= 2 * n_multi
    assert 0.4 <= both.following <= 0.6, both.to_dict()
    # an explicit encoder gives the same answer as the one rebuilt from the book
    again = token_following(_expert_result(suite, task, modes, right), book, ds,
                            encoder=StatePathEncoder())
    assert again.following == matched.following


def test_a_token_to_a_blocked_mode_is_not_counted_against_the_policy(case):
    """On a multi-mode state whose token asks for a blocked mode, even the expert can only
    take a feasible one: "feasible" counting leaves the episode out, "all" scores it 0."""
    suite, task, ds, book, token_of_mode, feasible = case
    blocked = [i for i, f in enumerate(feasible) if 2 <= len(f) < 3]
    if not blocked:
        pytest.skip("every multi-mode eval state of this task has all three modes feasible")
    modes = [int(f[0]) for f in feasible]
    tokens = [token_of_mode[int(np.setdiff1d([0, 1, 2], f)[0])] if i in blocked
              else token_of_mode[modes[i]] for i, f in enumerate(feasible)]
    result = _expert_result(suite, task, modes, tokens)
    fair = token_following(result, book, ds)
    strict = token_following(result, book, ds, tokens="all")
    assert fair.n_skipped_infeasible == len(blocked)
    assert fair.following >= 0.9 or fair.n_counted == 0, fair.to_dict()
    assert strict.n_counted == fair.n_counted + len(blocked)
    assert strict.n_followed == fair.n_followed  # the blocked ones were never followed
    assert fair.config["tokens"] == "feasible" and strict.config["tokens"] == "all"
    with pytest.raises(ValueError, match="Unknown tokens .some.; expected one of"):
        token_following(result, book, ds, tokens="some")


def test_feasible_tokens_match_the_tasks_own_feasibility(case):
    suite, task, ds, book, token_of_mode, feasible = case
    ok = feasible_tokens(book, ds, suite, [task], n_init_states=N_INIT)
    assert ok.shape == (1, N_INIT, 3)
    expected = torch.zeros(N_INIT, 3, dtype=torch.bool)
    for i, f in enumerate(feasible):
        for m in f:
            expected[i, token_of_mode[int(m)]] = True
    assert torch.equal(ok[0], expected)
    with pytest.raises(ValueError, match=r"Task ids \[9\] are not in the book"):
        feasible_tokens(book, ds, suite, [9], n_init_states=2)


def test_following_bad_inputs(case):
    suite, task, ds, book, token_of_mode, feasible = case
    actor = ExTokenActor(num_tokens=3, instruction="none", chunk_size=8, seed=0)
    r = evaluate(actor, suite, tokens=0, tasks=[task], n_init_states=2, max_steps=8,
                 progress=False)
    with pytest.raises(ValueError, match="record_paths=True"):
        token_following(r, book, ds)
    base = ExTokenActor(num_tokens=3, use_token=False, instruction="none", chunk_size=8, seed=0)
    nt = evaluate(base, suite, tokens=None, tasks=[task], n_init_states=2, max_steps=8,
                  record_paths=True, progress=False)
    with pytest.raises(ValueError, match="without a token"):
        token_following(nt, book, ds)
    rp = evaluate(actor, suite, tokens=0, tasks=[task], n_init_states=2, max_steps=8,
                  record_paths=True, progress=False)
    with pytest.raises(ValueError, match="Unknown episodes .some.; expected one of"):
        token_following(rp, book, ds, episodes="some")
    with pytest.raises(ValueError, match="another encoder configuration"):
        token_following(rp, book, ds, encoder=StatePathEncoder(frame="world"))
    other = fit_tokens(generate_demos(suite, 3, tasks=[(task + 1) % 6], progress=False), K=1)
    with pytest.raises(ValueError, match="the book does not"):
        token_following(rp, other, ds)
    with pytest.raises(TypeError, match="EvalResult or a TokenSweep"):
        token_following([rp], book, ds)
    f = token_following(rp, book, ds)
    assert math.isnan(f.following) or 0.0 <= f.following <= 1.0
