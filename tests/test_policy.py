"""The token-conditioned policy: distribution, actor, bad inputs, chunked env, collector."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import NonTensorStack, TensorDict
from torchrl.collectors import Collector
from torchrl.data import Categorical
from torchrl.envs import StepCounter, TensorDictPrimer, TransformedEnv
from torchrl.envs.custom import ToyVLAEnv
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type
from torchrl.objectives import ClipPPOLoss

from torchrl_extoken.envs import LiberoLikeEnv, generate_demos
from torchrl_extoken.modules import (
    BinnedChunkDistribution,
    ExTokenActor,
    ExTokenPolicyNet,
    HashedInstructionEmbedding,
)
from torchrl_extoken.transforms import ChunkedAction, make_chunked_env
from torchrl_extoken.validation import TokenPolicy, num_tokens_of, policy_interface

S, A, H, K = 31, 4, 4, 3
INSTRUCTIONS = ["pick up the red cube and place it on the plate", "push the blue cube to the zone"]




def _obs(n: int = 6, *, k: int = K, seed: int = 0, image: bool = False) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    td = TensorDict(
        {
            ("observation", "state"): torch.randn(n, S, generator=g),
            "exploration_token": torch.randint(0, k, (n, 1), generator=g),
            "task_id": torch.randint(0, 2, (n, 1), generator=g),
            "language_instruction": NonTensorStack(*[INSTRUCTIONS[i % 2] for i in range(n)]),
        },
        batch_size=[n],
    )
    if image:
        td["observation", "image"] = torch.randint(0, 256, (n, 3, 64, 64), generator=g).to(torch.uint8)
    return td


def _manual_log_prob(logits: torch.Tensor, action: torch.Tensor, n_bins: int) -> torch.Tensor:
    # an independent recomputation: floor binning of [-1, 1], log-softmax, gather, sum
    bins = ((action + 1) / 2 * n_bins).floor().long().clamp(0, n_bins - 1)
    lp = logits.log_softmax(-1).gather(-1, bins.unsqueeze(-1)).squeeze(-1)
    return lp.sum((-2, -1))


# ----------------------------------------------------------------------------- distribution
class TestBinnedChunkDistribution:
    def test_uniform_logits(self):
        dist = BinnedChunkDistribution(torch.zeros(5, H, A, 256))
        chunk = dist.sample()
        assert chunk.shape == (5, H, A)
        assert chunk.abs().max() < 1
        expected = torch.full((5,), -H * A * math.log(256))
        torch.testing.assert_close(dist.log_prob(chunk), expected)
        torch.testing.assert_close(dist.entropy(), -expected)

    def test_bin_centres_map_back_to_their_bins(self):
        logits = torch.randn(3, H, A, 256, generator=torch.Generator().manual_seed(0))
        dist = BinnedChunkDistribution(logits)
        all_bins = torch.arange(256).expand(3, H, A, 256).movedim(-1, 0)  # every bin
        assert torch.equal(dist.bins(dist.decode(all_bins)), all_bins)

    def test_log_prob_is_exact_and_summed(self):
        logits = torch.randn(7, H, A, 16, generator=torch.Generator().manual_seed(1))
        dist = BinnedChunkDistribution(logits)
        chunk = dist.sample()
        lp = dist.log_prob(chunk)
        assert lp.shape == (7,)
        torch.testing.assert_close(lp, _manual_log_prob(logits, chunk, 16))
        torch.testing.assert_close(dist.log_prob_elements(chunk).sum((-2, -1)), lp)

    def test_sample_shape_and_mode(self):
        logits = torch.full((2, H, A, 8), -10.0)
        logits[..., 5] = 10.0
        dist = BinnedChunkDistribution(logits)
        samples = dist.sample((11,))
        assert samples.shape == (11, 2, H, A)
        centre = -1 + (5 + 0.5) * 2 / 8
        torch.testing.assert_close(dist.mode, torch.full((2, H, A), centre))
        assert dist.log_prob(samples).shape == (11, 2)

    def test_temperature_enters_the_log_prob(self):
        logits = torch.randn(4, H, A, 8, generator=torch.Generator().manual_seed(2))
        dist = BinnedChunkDistribution(logits, temperature=0.5)
        chunk = dist.sample()
        torch.testing.assert_close(dist.log_prob(chunk), _manual_log_prob(logits / 0.5, chunk, 8))

    def test_gaussian_sampling_is_centred_on_the_mean_decoding(self):
        logits = torch.randn(3, H, A, 8, generator=torch.Generator().manual_seed(3))
        dist = BinnedChunkDistribution(logits, sampling="gaussian", noise_std=0.05,
                                       decoding="mean", log_prob_level="element")
        torch.manual_seed(0)
        draws = dist.sample((4000,))
        assert draws.shape == (4000, 3, H, A)
        # continuous draws, not bin centres, spread by noise_std around the mean
        torch.testing.assert_close(draws.mean(0), dist.mean, atol=5e-3, rtol=0)
        torch.testing.assert_close(draws.std(0), torch.full((3, H, A), 0.05), atol=5e-3, rtol=0)
        assert torch.equal(dist.deterministic_sample, dist.mean)
        one = dist.sample()
        expected = torch.distributions.Normal(dist.mean, 0.05).log_prob(one)
        torch.testing.assert_close(dist.log_prob(one), expected)
        # the log-prob's gradient reaches the logits through the expected bin value
        logits.requires_grad_(True)
        lp = BinnedChunkDistribution(logits, sampling="gaussian").log_prob(one).sum()
        lp.backward()
        assert logits.grad.abs().sum() > 0
        with pytest.raises(ValueError, match="noise_std must be > 0, got 0"):
            BinnedChunkDistribution(logits, sampling="gaussian", noise_std=0)
        with pytest.raises(ValueError, match="sampling must be one of"):
            BinnedChunkDistribution(logits, sampling="beta")

    def test_bad_logits(self):
        with pytest.raises(ValueError, match=r"\[\*batch, H, action_dim, n_bins\]"):
            BinnedChunkDistribution(torch.zeros(4, 8))
        with pytest.raises(ValueError, match="temperature must be > 0, got 0"):
            BinnedChunkDistribution(torch.zeros(1, H, A, 8), temperature=0)


# ----------------------------------------------------------------------------- actor
class TestExTokenActor:
    @pytest.mark.parametrize("trunk", ["transformer", "mlp"])
    @pytest.mark.parametrize("use_token", [True, False])
    def test_sampled_log_probs_match_recomputation(self, trunk, use_token):
        actor = ExTokenActor(
            num_tokens=K, use_token=use_token, chunk_size=H, trunk=trunk, seed=0,
            return_dist_params=True,
        )
        td = actor(_obs(8))
        key = actor.log_prob_keys[0]
        assert td["action"].shape == (8, H, A)
        assert td[key].shape == (8,)
        # the actor's own recomputation (what ClipPPOLoss calls) ...
        fresh = td.exclude(("vla_action", "logits"))
        recomputed = actor.get_dist(fresh).log_prob(td["action"])
        torch.testing.assert_close(recomputed, td[key], atol=1e-5, rtol=0)
        # ... and one that shares no code with the distribution
        manual = _manual_log_prob(td["vla_action", "logits"], td["action"], 256)
        torch.testing.assert_close(manual, td[key], atol=1e-4, rtol=0)

    def test_continuous_head_log_probs_match_recomputation(self):
        actor = ExTokenActor(num_tokens=K, chunk_size=H, action_head="continuous", seed=0)
        td = actor(_obs(8))
        assert td["action"].shape == (8, H, A) and td["action"].abs().max() <= 1
        recomputed = actor.get_dist(td.copy()).log_prob(td["action"])
        torch.testing.assert_close(recomputed, td["action_log_prob"], atol=1e-4, rtol=1e-5)

    def test_default_samples_and_deterministic_is_the_mode(self):
        actor = ExTokenActor(num_tokens=K, chunk_size=H, seed=0)
        td = _obs(4)
        a1, a2 = actor(td.clone())["action"], actor(td.clone())["action"]
        assert not torch.equal(a1, a2), "the default interaction type must sample"
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            d1 = actor(td.clone())
            d2 = actor(td.clone())
        assert torch.equal(d1["action"], d2["action"])
        torch.testing.assert_close(d1["action"], actor.get_dist(td.clone()).mode)

    def test_extra_batch_dims(self):
        actor = ExTokenActor(num_tokens=K, chunk_size=H, seed=0)
        td = actor(_obs(6).reshape(2, 3))
        assert td["action"].shape == (2, 3, H, A) and td["action_log_prob"].shape == (2, 3)

    def test_token_changes_the_output_and_baseline_ignores_it(self):
        actor = ExTokenActor(num_tokens=K, chunk_size=H, seed=0)
        td = _obs(2)
        td["exploration_token"] = torch.tensor([[0], [0]])
        l0 = actor.get_dist(td.clone()).logits
        td["exploration_token"] = torch.tensor([[1], [2]])
        l1 = actor.get_dist(td.clone()).logits
        assert (l0 - l1).abs().max() > 1e-4
        base = ExTokenActor(num_tokens=K, use_token=False, chunk_size=H, seed=0)
        assert "exploration_token" not in base.in_keys
        b1 = base.get_dist(td.clone()).logits
        td["exploration_token"] = torch.tensor([[0], [0]])
        torch.testing.assert_close(b1, base.get_dist(td.clone()).logits)
        del td["exploration_token"]  # the baseline does not need the key at all
        base(td)

    def test_baseline_is_the_same_class_minus_the_token(self):
        tok = ExTokenPolicyNet(num_tokens=K, chunk_size=H, seed=0)
        base = ExTokenPolicyNet(num_tokens=K, use_token=False, chunk_size=H, seed=0)
        assert type(tok) is type(base) and base.num_tokens == 0 and not base.use_token
        t_keys, b_keys = set(tok.state_dict()), set(base.state_dict())
        assert t_keys - b_keys == {"token_embedding.weight"} and b_keys <= t_keys
        n_tok = sum(p.numel() for p in tok.parameters())
        n_base = sum(p.numel() for p in base.parameters())
        assert n_tok - n_base == K * tok.d_model + tok.d_model  # embeddings + one slot

    def test_seed_reproducible_and_global_rng_untouched(self):
        state = torch.random.get_rng_state()
        a = ExTokenActor(num_tokens=K, chunk_size=H, seed=7)
        assert torch.equal(state, torch.random.get_rng_state())
        b = ExTokenActor(num_tokens=K, chunk_size=H, seed=7)
        c = ExTokenActor(num_tokens=K, chunk_size=H, seed=8)
        for (n, p), q in zip(a.named_parameters(), b.parameters()):
            assert torch.equal(p, q), n
        assert any(not torch.equal(p, r) for p, r in zip(a.parameters(), c.parameters()))

    def test_inputs_image_instruction_task_id(self):
        actor = ExTokenActor(num_tokens=K, chunk_size=H, image_shape=(3, 64, 64), seed=0)
        td = _obs(4, image=True)
        assert ("observation", "image") in actor.in_keys
        assert actor(td)["action"].shape == (4, H, A)
        logits = actor.get_dist(td.clone()).logits
        td2 = td.clone()
        td2["language_instruction"] = NonTensorStack(*["open the top drawer"] * 4)
        assert (actor.get_dist(td2).logits - logits).abs().max() > 1e-4
        by_task = ExTokenActor(num_tokens=K, chunk_size=H, instruction="task_id", num_tasks=2, seed=0)
        assert "task_id" in by_task.in_keys and "language_instruction" not in by_task.in_keys
        assert by_task(_obs(4))["action"].shape == (4, H, A)

    def test_hashed_instructions_keep_word_order(self):
        emb = HashedInstructionEmbedding(16)
        out = emb(["put red on blue", "put blue on red", "put red on blue"])
        assert (out[0] - out[1]).abs().max() > 1e-4
        torch.testing.assert_close(out[0], out[2])

    def test_configurable_keys(self):
        net = ExTokenPolicyNet(
            num_tokens=K, chunk_size=H, instruction="none", state_key=("obs", "s"),
            token_key="z", logits_key="my_logits",
        )
        actor = ExTokenActor(net, action_key="chunk")
        td = TensorDict(
            {("obs", "s"): torch.zeros(2, S), "z": torch.tensor([[0], [2]])}, batch_size=[2]
        )
        td = actor(td)
        assert td["chunk"].shape == (2, H, A) and "my_logits" not in td.keys()
        assert "my_logits" in ExTokenActor(net, action_key="c", return_dist_params=True)(td).keys()
        assert actor.log_prob_keys[0] == "chunk_log_prob"

    def test_num_tokens_of(self):
        class Book:  # the TokenBook shape: K attribute, num_tokens(task) method
            K = 5

            def num_tokens(self, task):
                return 5

        assert num_tokens_of(Book()) == 5
        assert num_tokens_of(ExTokenActor(num_tokens=K, chunk_size=H).net) == K

    def test_declared_interface(self):
        # what the rollout and the warm-up read, instead of reaching into actor.net
        actor = ExTokenActor(num_tokens=K, chunk_size=H, instruction="task_id", num_tasks=3,
                             token_key="z")
        assert isinstance(actor, TokenPolicy)
        spec = policy_interface(actor)
        assert (spec.chunk_size, spec.use_token, spec.num_tokens) == (H, True, K)
        assert spec.token_key == "z" and spec.instruction_key is None and spec.task_table_size == 3
        base = policy_interface(ExTokenActor(use_token=False, chunk_size=H))
        assert not base.use_token and base.num_tokens == 0
        assert base.instruction_key == "language_instruction" and base.task_table_size is None
        with pytest.raises(TypeError, match="Linear is not a chunk policy: it must declare chunk_size"):
            policy_interface(torch.nn.Linear(2, 2))


# ----------------------------------------------------------------------------- bad input
class TestBadInput:
    @pytest.mark.parametrize("bad", [K, -1, 10])
    def test_token_out_of_range(self, bad):
        actor = ExTokenActor(num_tokens=K, chunk_size=H)
        td = _obs(3)
        td["exploration_token"][1] = bad
        with pytest.raises(ValueError, match=rf"exploration_token.*\[0, {K}\).*\[{bad}\]"):
            actor(td)

    def test_token_dtype_and_shape(self):
        actor = ExTokenActor(num_tokens=K, chunk_size=H)
        td = _obs(3)
        td["exploration_token"] = td["exploration_token"].float()
        with pytest.raises(TypeError, match="integer tensor, got dtype torch.float32"):
            actor(td)
        td["exploration_token"] = torch.zeros(3, 2, dtype=torch.long)
        with pytest.raises(ValueError, match=r"\[\*batch, 1\] = \[3, 1\], got \[3, 2\]"):
            actor(td)

    def test_num_tokens_mismatch(self):
        actor = ExTokenActor(num_tokens=K, chunk_size=H)

        class Book:
            K = 5

        with pytest.raises(ValueError, match=rf"K=5 .* num_tokens={K}; rebuild .*num_tokens=5"):
            actor.check_num_tokens(Book())
        actor.check_num_tokens(K)
        base = ExTokenActor(use_token=False, chunk_size=H)
        with pytest.raises(ValueError, match="baseline .* K=3"):
            base.check_num_tokens(K)
        with pytest.raises(ValueError, match="use_token=True needs num_tokens >= 1"):
            ExTokenPolicyNet(num_tokens=0, use_token=True)
        with pytest.raises(TypeError, match="integer 'K' or 'num_tokens'"):
            num_tokens_of("three")

    @pytest.mark.parametrize(
        "key, match",
        [
            ("exploration_token", "exploration token at key 'exploration_token'.*use_token=False"),
            (("observation", "state"), r"the state at key \('observation', 'state'\)"),
            ("language_instruction", "language instruction at key 'language_instruction'"),
        ],
    )
    def test_missing_keys(self, key, match):
        actor = ExTokenActor(num_tokens=K, chunk_size=H)
        td = _obs(2)
        del td[key]
        with pytest.raises(KeyError, match=match):
            actor(td)

    def test_wrong_state_dim_and_task_id(self):
        actor = ExTokenActor(num_tokens=K, chunk_size=H)
        td = _obs(2)
        td["observation", "state"] = torch.zeros(2, 30)
        with pytest.raises(ValueError, match=r"\[\*batch, 31\], got \[2, 30\]"):
            actor(td)
        by_task = ExTokenActor(num_tokens=K, chunk_size=H, instruction="task_id", num_tasks=2)
        td = _obs(2)
        td["task_id"][0] = 2
        with pytest.raises(ValueError, match=r"task id at key 'task_id' must lie in \[0, 2\).*\[2\]"):
            by_task(td)

    def test_non_finite_inputs_name_their_key(self):
        # a NaN state used to reach torch.multinomial ("probability tensor contains inf, nan")
        actor = ExTokenActor(num_tokens=K, chunk_size=H, image_shape=(3, 64, 64))
        td = _obs(3, image=True)
        td["observation", "state"][1, 4] = float("nan")
        with pytest.raises(ValueError, match=r"state at key \('observation', 'state'\) holds NaN "
                                             r"or infinite values at batch row\(s\) \[1\] \(of 3\)"):
            actor(td)
        td = _obs(3, image=True)
        td["observation", "image"] = td["observation", "image"].float()
        td["observation", "image"][2, 0, 5, 5] = float("inf")
        with pytest.raises(ValueError, match=r"image at key \('observation', 'image'\) .*row\(s\) \[2\]"):
            actor(td)

    def test_bad_config(self):
        with pytest.raises(ValueError, match="action_head must be 'bins' or 'continuous', got 'x'"):
            ExTokenPolicyNet(action_head="x")
        with pytest.raises(ValueError, match="num_tasks >= 1"):
            ExTokenPolicyNet(instruction="task_id")
        with pytest.raises(ValueError, match=r"d_model \(30\) must be divisible by num_heads \(4\)"):
            ExTokenPolicyNet(d_model=30)
        with pytest.raises(ValueError, match="token_input must be one of \\('slot', 'queries', "
                                             "'film'\\), got 'films'"):
            ExTokenPolicyNet(num_tokens=K, token_input="films")

    @pytest.mark.parametrize("trunk", ["transformer", "mlp"])
    def test_token_input_queries(self, trunk):
        """The token also enters every action query: one more embedding, the same interface."""
        slot = ExTokenPolicyNet(num_tokens=K, chunk_size=H, trunk=trunk, seed=0)
        queries = ExTokenPolicyNet(num_tokens=K, chunk_size=H, trunk=trunk, seed=0,
                                   token_input="queries")
        assert set(queries.state_dict()) - set(slot.state_dict()) == {"token_query_embedding.weight"}
        # the baseline has no token, so nothing to add anywhere
        base = ExTokenPolicyNet(num_tokens=K, use_token=False, chunk_size=H, token_input="queries")
        assert base.token_query_embedding is None
        actor = ExTokenActor(net=queries)
        td = _obs(2)
        td["exploration_token"] = torch.tensor([[0], [0]])
        l0 = actor.get_dist(td.clone()).logits
        td["exploration_token"] = torch.tensor([[1], [2]])
        l1 = actor.get_dist(td.clone()).logits
        assert (l0 - l1).abs().max() > 1e-4
        out = actor(_obs(8))
        recomputed = actor.get_dist(out.exclude(("vla_action", "logits"))).log_prob(out["action"])
        torch.testing.assert_close(recomputed, out["action_log_prob"], atol=1e-5, rtol=0)

    @pytest.mark.parametrize("trunk", ["transformer", "mlp"])
    def test_token_input_film(self, trunk):
        """FiLM starts as the slot network, then a token can scale and shift the features."""
        slot = ExTokenPolicyNet(num_tokens=K, chunk_size=H, trunk=trunk, seed=0)
        film = ExTokenPolicyNet(num_tokens=K, chunk_size=H, trunk=trunk, seed=0, token_input="film")
        assert set(film.state_dict()) - set(slot.state_dict()) == {"token_film.weight"}
        film.load_state_dict({**slot.state_dict(), "token_film.weight": film.token_film.weight},
                             strict=True)
        td = _obs(3)
        td["exploration_token"] = torch.tensor([[0], [1], [2]])
        # zero FiLM tables: exactly the slot network's output
        torch.testing.assert_close(film(td.clone())["vla_action", "logits"],
                                   slot(td.clone())["vla_action", "logits"], atol=0, rtol=0)
        # a sign flip of the features, for one token only: only its rows change
        with torch.no_grad():
            layers, _, width = film._film_shape
            table = film.token_film.weight.view(K, layers, 2, width)
            table[1, -1, 0] = -2.0  # gamma = -2: h * (1 - 2) = -h on the last layer
        out = film(td.clone())["vla_action", "logits"]
        ref = slot(td.clone())["vla_action", "logits"]
        assert (out[1] - ref[1]).abs().max() > 1e-3
        torch.testing.assert_close(out[[0, 2]], ref[[0, 2]], atol=0, rtol=0)
        # the gradient reaches the table, and the log-prob is recomputed exactly
        actor = ExTokenActor(net=film)
        sample = actor(_obs(8))
        actor.get_dist(sample.exclude(("vla_action", "logits"))).log_prob(sample["action"]).sum().backward()
        assert film.token_film.weight.grad.abs().sum() > 0
        base = ExTokenPolicyNet(num_tokens=K, use_token=False, chunk_size=H, token_input="film")
        assert base.token_film is None

# ----------------------------------------------------------------------------- chunked env
class TestChunkedEnv:
    def test_specs_and_one_decision_is_h_steps(self):
        env = make_chunked_env(TransformedEnv(ToyVLAEnv(batch_size=[2]), StepCounter()), H)
        check_env_specs(env)
        assert env.full_action_spec["action"].shape == (2, H, A)
        assert env.rand_action()["action"].shape == (2, H, A)
        td = env.reset()
        chunk = torch.linspace(-0.9, 0.9, 2 * H * A).reshape(2, H, A)
        td["action"] = chunk
        out = env.step(td)
        assert out["next", "step_count"].squeeze(-1).tolist() == [H, H]
        # ToyVLAEnv echoes the last executed action in its state
        torch.testing.assert_close(out["next", "observation", "state"][:, :A], chunk[:, -1])
        assert out["action"].shape == (2, H, A), "the rollout keeps the whole chunk"

    def test_chunk_length_mismatch(self):
        env = make_chunked_env(ToyVLAEnv(batch_size=[2]), H)
        td = env.reset()
        td["action"] = torch.zeros(2, H + 1, A)
        with pytest.raises(ValueError, match=rf"chunks of {H} actions.*\[2, {H + 1}, 4\]"):
            env.step(td)

    def test_vla_chunk_key_and_reward_reduction(self):
        env = make_chunked_env(
            ToyVLAEnv(batch_size=[2]), H, chunk_key=("vla_action", "chunk"), reward_reduction="stack"
        )
        check_env_specs(env)
        assert env.full_reward_spec["reward"].shape == (2, -1, 1)  # MultiAction: dynamic
        with pytest.raises(ValueError, match="reward_reduction must be"):
            ChunkedAction(H, reward_reduction="mean")

    def test_sum_reduction_is_the_sum_of_step_rewards(self):
        # ToyVLAEnv's echo-mode reward is -||action||: the decision reward sums H of them
        env = make_chunked_env(ToyVLAEnv(batch_size=[2]), H)
        td = env.reset()
        chunk = torch.rand(2, H, A, generator=torch.Generator().manual_seed(0)) * 2 - 1
        td["action"] = chunk
        reward = env.step(td)["next", "reward"]
        assert reward.shape == (2, 1)
        torch.testing.assert_close(reward.squeeze(-1), -chunk.norm(dim=-1).sum(-1))


# ----------------------------------------------------------------------------- real env
@pytest.mark.parametrize("use_token", [True, False])
def test_collector_on_libero_like_env_and_clip_ppo(use_token):
    """The policy inside a real Collector on the batched suite with chunks, then ClipPPOLoss."""
    torch.manual_seed(0)
    n_envs, chunk, k = 4, 8, 3
    env = LiberoLikeEnv("spatial", num_envs=n_envs, max_steps=3 * chunk)
    if use_token:
        # a token drawn at every reset and carried through the episode (TorchRL's primer;
        # the ExplorationTokenTransform does the same with a selector)
        token_spec = Categorical(k, shape=(1,), dtype=torch.int64)
        env = TransformedEnv(
            env, TensorDictPrimer(exploration_token=token_spec, random=True, expand_specs=True)
        )
    env = make_chunked_env(env, chunk)
    actor = ExTokenActor(num_tokens=k, use_token=use_token, chunk_size=chunk, seed=0)
    collector = Collector(
        env, actor, frames_per_batch=n_envs * 6, total_frames=n_envs * 6,
        auto_register_policy_transforms=False,
    )
    data = next(iter(collector))
    collector.shutdown()
    key = actor.log_prob_keys[0]
    assert data["action"].shape == (n_envs, 6, chunk, A)
    assert data[key].shape == (n_envs, 6)
    assert "vla_action" not in data.keys(), "the logits stay out of the rollout"
    # 3 decisions of 8 steps reach max_steps=24: every episode ends on its 3rd decision
    done = data["next", "done"].squeeze(-1)
    assert done[:, 2].all() and done[:, 5].all() and done.sum() == 2 * n_envs
    if use_token:
        token = data["exploration_token"].squeeze(-1)
        assert (token[:, :3] == token[:, :1]).all() and (token[:, 3:] == token[:, 3:4]).all()
    recomputed = actor.get_dist(data).log_prob(data["action"])
    torch.testing.assert_close(recomputed, data[key], atol=1e-5, rtol=0)

    data["advantage"] = torch.randn(*data.batch_size, 1, generator=torch.Generator().manual_seed(0))
    loss = ClipPPOLoss(actor, critic_network=None, clip_epsilon=(0.2, 0.28), entropy_bonus=False)
    out = loss(data)
    assert out["kl_approx"].abs() < 1e-5  # same weights: every ratio is 1
    out["loss_objective"].backward()
    assert actor.net.head.weight.grad.abs().sum() > 0
    if use_token:
        grad = actor.net.token_embedding.weight.grad
        for t in data["exploration_token"].unique().tolist():
            assert grad[t].abs().sum() > 0, f"token {t} gets a policy gradient"


def test_success_mid_chunk_is_rewarded_once():
    """Replaying a successful demo open loop: success inside a chunk is credited once."""
    chunk = 8
    demos = generate_demos("spatial", demos_per_task=2, seed=0, tasks=[0], progress=False)
    env = make_chunked_env(
        LiberoLikeEnv("spatial", num_envs=2, tasks=[0], init_state_mode="cycle"), chunk
    )
    td = env.reset()
    assert td["init_id"].squeeze(-1).tolist() == demos.td["init_id"].tolist()
    actions, length = demos.td["steps", "action"], demos.td["length"]
    total, finished = torch.zeros(2), torch.zeros(2, dtype=torch.bool)
    success = torch.zeros(2, dtype=torch.bool)
    for d in range(int(length.max()) // chunk + 1):
        t = (d * chunk + torch.arange(chunk)).clamp(max=actions.shape[1] - 1)
        td["action"] = actions[:, t]
        td = env.step(td)
        live = ~finished
        total += td["next", "reward"].squeeze(-1) * live
        ended = td["next", "done"].squeeze(-1) & live
        success |= td["next", "success"].squeeze(-1) & ended
        finished |= ended
        if finished.all():
            break
        td = env.step_mdp(td)
    assert success.all(), "the replayed demos succeed"
    assert total.tolist() == [1.0, 1.0]
