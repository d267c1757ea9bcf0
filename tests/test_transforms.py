"""ExplorationTokenTransform: constancy, variety, per-group sharing, specs, sources, errors."""

import functools

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import ParallelEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules import ProbabilisticActor

from torchrl_extoken.envs import LiberoLikeEnv
from torchrl_extoken.transforms import ExplorationTokenTransform

K = 6


def _env(num_envs=8, group_repeats=None, max_steps=10, **kw):
    base = LiberoLikeEnv("spatial", num_envs=num_envs, group_repeats=group_repeats,
                         max_steps=max_steps, instruction_key=None)
    env = TransformedEnv(base, ExplorationTokenTransform(K, **kw))
    env.set_seed(0)
    return env


def _selector(num_tokens=K, seed=0):
    torch.manual_seed(seed)
    net = TensorDictModule(nn.Linear(31, num_tokens), in_keys=[("observation", "state")],
                           out_keys=["logits"])
    return ProbabilisticActor(
        net, in_keys=["logits"], out_keys=["exploration_token"],
        distribution_class=torch.distributions.Categorical, return_log_prob=True,
        log_prob_key="exploration_token_log_prob",
        default_interaction_type="random",
    )


def _episode_segments(td):
    """(env, start, end) of each episode in a [N, T] rollout."""
    done = td["next", "done"].squeeze(-1)
    for i in range(td.batch_size[0]):
        start = 0
        for t in range(td.batch_size[1]):
            if done[i, t] or t == td.batch_size[1] - 1:
                yield i, start, t + 1
                start = t + 1


def test_token_constant_within_episode_and_changes_across():
    env = _env(num_envs=8, max_steps=10)
    td = env.rollout(40, break_when_any_done=False)
    tokens = td["exploration_token"].squeeze(-1)
    first_tokens = []
    for i, start, end in _episode_segments(td):
        seg = tokens[i, start:end]
        assert (seg == seg[0]).all(), "token changed within an episode"
        assert (td["next", "exploration_token"].squeeze(-1)[i, start:end] == seg[0]).all()
        first_tokens.append(int(seg[0]))
    # 32 episodes with 6 tokens: uniform draws cover most of them
    assert len(set(first_tokens)) >= 4
    assert td["exploration_token"].min() >= 0 and td["exploration_token"].max() < K


def test_per_rollout_mixes_tokens_inside_a_group():
    env = _env(num_envs=16, group_repeats=8, assignment="per_rollout")
    td = env.reset()
    tok = td["exploration_token"].squeeze(-1)
    assert len(tok[:8].unique()) > 1 and len(tok[8:].unique()) > 1


def test_per_group_shares_tokens_even_across_asynchronous_resets():
    env = _env(num_envs=8, group_repeats=4, assignment="per_group")
    td = env.reset()
    tok = td["exploration_token"].squeeze(-1)
    assert (tok[:4] == tok[0]).all() and (tok[4:] == tok[4]).all()
    # reset member 0 of each group alone, then the others: same new token per group
    r0 = torch.zeros(8, 1, dtype=torch.bool)
    r0[[0, 4]] = True
    a = env.reset(td.clone().set("_reset", r0))
    b = env.reset(a.clone().set("_reset", ~r0))
    tok_b = b["exploration_token"].squeeze(-1)
    assert (tok_b[:4] == tok_b[0]).all() and (tok_b[4:] == tok_b[4]).all()
    assert (b["group_id"][:4] == b["group_id"][0]).all()
    # tokens of many groups are not all the same
    env = _env(num_envs=48, group_repeats=2, assignment="per_group")
    tok = env.reset()["exploration_token"].squeeze(-1)
    assert (tok[0::2] == tok[1::2]).all()
    assert len(tok.unique()) >= 4


def test_partial_reset_only_changes_reset_tokens():
    env = _env(num_envs=8)
    td = env.reset()
    before = td["exploration_token"].clone()
    mask = torch.zeros(8, 1, dtype=torch.bool)
    mask[3] = True
    changed = 0
    for _ in range(10):  # a redraw may repeat the token; over 10 redraws it must move
        td = env.reset(td.set("_reset", mask))
        after = td["exploration_token"]
        assert torch.equal(after[~mask.squeeze(-1)], before[~mask.squeeze(-1)])
        changed += int(after[3] != before[3])
    assert changed > 0


def test_fixed_token_is_honoured():
    env = _env(num_envs=4, source="fixed", fixed_token=4)
    td = env.rollout(25, break_when_any_done=False)
    assert (td["exploration_token"] == 4).all()
    assert (td["exploration_token_log_prob"] == 0).all()
    env.transform.set_fixed_token(1)
    assert (env.reset()["exploration_token"] == 1).all()


def test_same_seed_same_tokens():
    def tokens(seed):
        env = _env(num_envs=8, seed=seed)
        return env.rollout(30, break_when_any_done=False)["exploration_token"]

    assert torch.equal(tokens(3), tokens(3))
    assert not torch.equal(tokens(3), tokens(4))


@pytest.mark.slow
def test_specs_with_transform_outside_and_inside_parallel_env():
    make = functools.partial(LiberoLikeEnv, "spatial", num_envs=2, max_steps=8,
                             group_repeats=2, instruction_key=None)
    outer = TransformedEnv(ParallelEnv(2, make),
                           ExplorationTokenTransform(K, assignment="per_group"))
    try:
        check_env_specs(outer, seed=0)
        td = outer.rollout(12, break_when_any_done=False)
        tok = td["exploration_token"]
        assert tok.shape == (2, 2, 12, 1)
        assert (tok[:, 0] == tok[:, 1]).all()  # one group per worker
    finally:
        outer.close()

    def make_inner():
        return TransformedEnv(make(), ExplorationTokenTransform(K))

    inner = ParallelEnv(2, make_inner)
    try:
        check_env_specs(inner, seed=0)
    finally:
        inner.close()


def test_selector_source_writes_matching_log_probs():
    selector = _selector()
    env = _env(num_envs=64, source="selector", selector=selector)
    td = env.reset()
    tokens = td["exploration_token"].squeeze(-1)
    with torch.no_grad():
        dist = selector.get_dist(td.clone())
        expected = dist.log_prob(tokens)
    torch.testing.assert_close(td["exploration_token_log_prob"].squeeze(-1), expected)
    # sampled, not argmax: with near-uniform logits several tokens appear
    assert len(tokens.unique()) >= 3
    # the log-probs are carried through the episode
    roll = env.rollout(5)
    assert (roll["exploration_token_log_prob"] == roll["exploration_token_log_prob"][:, :1]).all()


def test_selector_distribution_is_sampled_faithfully():
    selector = _selector()
    with torch.no_grad():
        selector.module[0].module.weight.zero_()
        selector.module[0].module.bias.copy_(torch.tensor([2.0, 0.0, 0.0, 0.0, 0.0, -2.0]))
    env = _env(num_envs=512, source="selector", selector=selector)
    tokens = env.reset()["exploration_token"].squeeze(-1)
    probs = torch.softmax(torch.tensor([2.0, 0.0, 0.0, 0.0, 0.0, -2.0]), 0)
    freq = torch.bincount(tokens, minlength=K).float() / len(tokens)
    assert (freq - probs).abs().max() < 0.06


def test_bad_input():
    with pytest.raises(ValueError, match=r"fixed_token must lie in \[0, 6\) for source='fixed', got the value\(s\) \[6\]"):
        ExplorationTokenTransform(K, source="fixed", fixed_token=6)
    with pytest.raises(ValueError, match=r"fixed_token must lie in \[0, 6\).*got the value\(s\) \[-1\]"):
        ExplorationTokenTransform(K, source="fixed", fixed_token=-1)
    with pytest.raises(ValueError, match="needs a fixed_token in \\[0, 6\\), got None"):
        ExplorationTokenTransform(K, source="fixed")
    with pytest.raises(ValueError, match="Unknown token source 'gaussian'"):
        ExplorationTokenTransform(K, source="gaussian")
    with pytest.raises(ValueError, match="Unknown assignment 'per_batch'"):
        ExplorationTokenTransform(K, assignment="per_batch")
    with pytest.raises(ValueError, match="needs a selector module"):
        ExplorationTokenTransform(K, source="selector")
    with pytest.raises(ValueError, match="num_tokens"):
        ExplorationTokenTransform(0)
    t = ExplorationTokenTransform(K)
    with pytest.raises(ValueError, match=r"token must lie in \[0, 6\), got the value\(s\) \[9\]"):
        t.set_fixed_token(9)
    # a selector over more tokens than the transform expects
    env = _env(num_envs=64, source="selector", selector=_selector(num_tokens=12))
    with pytest.raises(ValueError, match=r"selector's tokens at 'exploration_token' must lie in \[0, 6\)"):
        env.reset()
    # per_group needs a group id
    from tensordict import TensorDict

    with pytest.raises(KeyError, match="group_id"):
        ExplorationTokenTransform(K, assignment="per_group")(TensorDict({}, batch_size=[2]))


def test_token_book_sets_and_checks_k():
    from torchrl_extoken.envs import generate_demos
    from torchrl_extoken.tokens import fit_tokens

    book = fit_tokens(generate_demos("spatial", 8, tasks=[0], progress=False), K=4, seed=0)
    assert ExplorationTokenTransform(book).num_tokens == 4
    ExplorationTokenTransform(4).check_num_tokens(book)
    with pytest.raises(ValueError, match="K=4 exploration tokens but this transform draws from K=6"):
        ExplorationTokenTransform(6).check_num_tokens(book)
