"""HFActor: a tiny, randomly initialised transformers causal LM as the chunk policy."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor

transformers = pytest.importorskip("transformers")

from torchrl_extoken.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from torchrl_extoken.envs import get_suite  # noqa: E402
from torchrl_extoken.modules import HFActor, HFPolicyNet, word_tokenizer  # noqa: E402
from torchrl_extoken.objectives.grpo import make_grpo_loss  # noqa: E402
from torchrl_extoken.training import (  # noqa: E402
    GRPOConfig,
    chunk_dataset,
    make_grpo_collector,
    train_grpo,
    warmup,
)
from torchrl_extoken.validation import (  # noqa: E402
    MissingKeyError,
    TokenPolicy,
    policy_interface,
)

K, H = 3, 4
TEXTS = get_suite("spatial").instructions


def _config(kind: str, vocab: int):
    if kind == "llama":
        return transformers.LlamaConfig(
            vocab_size=vocab, hidden_size=32, intermediate_size=64, num_hidden_layers=2,
            num_attention_heads=2, num_key_value_heads=2, max_position_embeddings=64)
    # GPT-2's defaults keep dropout 0.1 everywhere: the network switches it off
    return transformers.GPT2Config(vocab_size=vocab, n_embd=32, n_layer=2, n_head=2,
                                   n_positions=64, bos_token_id=0, eos_token_id=0)


def _actor(kind: str = "llama", seed: int = 0, **kw) -> HFActor:
    tok = word_tokenizer(TEXTS)
    kw = {"num_tokens": K, "instructions": TEXTS, "chunk_size": H, **kw}
    return HFActor.from_config(_config(kind, len(tok)), tok, seed=seed, **kw)


def _td(n: int = 3, token=(0, 1, 2), task=(0, 1, 2)) -> TensorDict:
    gen = torch.Generator().manual_seed(1)
    return TensorDict({("observation", "state"): torch.randn(n, 31, generator=gen),
                       "exploration_token": torch.tensor(token)[:, None],
                       "task_id": torch.tensor(task)[:, None]}, [n])


@pytest.mark.parametrize("kind", ["llama", "gpt2"])
def test_shapes_and_the_actor_contract(kind):
    actor = _actor(kind)
    assert isinstance(actor, ProbabilisticActor) and isinstance(actor, TokenPolicy)
    iface = policy_interface(actor)
    assert (iface.chunk_size, iface.use_token, iface.num_tokens) == (H, True, K)
    assert iface.task_table_size == len(TEXTS) and iface.instruction_key is None
    assert iface.action_range == (-1.0, 1.0)
    out = actor(_td())
    assert out["action"].shape == (3, H, 4) and out["action_log_prob"].shape == (3,)
    assert ("vla_action", "logits") not in out.keys(True)
    lp = actor.get_dist(out.copy()).log_prob(out["action"])
    assert torch.equal(lp, out["action_log_prob"])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a, b = actor(_td())["action"], actor(_td())["action"]
    assert torch.equal(a, b)
    actor.set_distribution(sampling="gaussian", decoding="mean", log_prob_level="element")
    assert actor(_td())["action_log_prob"].shape == (3, H, 4)
    assert actor.net.backbone.get_input_embeddings().weight.shape[0] >= len(TEXTS) and \
        all(not m.p for m in actor.modules() if isinstance(m, torch.nn.Dropout))


def test_continuous_head_and_baseline():
    actor = _actor(action_head="continuous")
    assert actor(_td())["action"].shape == (3, H, 4)
    base = _actor(num_tokens=0)
    assert not base.use_token and "exploration_token" not in base.in_keys
    assert base(_td().exclude("exploration_token"))["action"].shape == (3, H, 4)


def test_the_exploration_token_sits_in_the_prompt():
    actor = _actor()
    tok = actor.net.text_tokenizer
    ids = actor.net.token_ids
    assert tok.convert_ids_to_tokens(ids.tolist()) == [f"<extoken_{i}>" for i in range(K)]
    td = _td(2, token=(0, 1), task=(0, 0))
    before = actor.get_dist(td.copy()).logits
    assert not torch.equal(before[0], before[1]), "the token changes the output"
    with torch.no_grad():  # the output of token 1 reads exactly that vocabulary row
        actor.net.backbone.get_input_embeddings().weight[ids[1]] += 1.0
    after = actor.get_dist(td.copy()).logits
    assert torch.equal(after[0], before[0]) and not torch.equal(after[1], before[1])


def test_text_prompt_equals_the_task_id_prompt():
    by_id = _actor()
    by_text = _actor(instruction="text", instructions=None,
                     max_prompt_tokens=by_id.net.max_prompt_tokens)
    assert policy_interface(by_text).instruction_key == "language_instruction"
    td = _td()
    td["language_instruction"] = [TEXTS[i] for i in (0, 1, 2)]
    torch.testing.assert_close(by_text.get_dist(td.copy()).logits,
                               by_id.get_dist(td.copy()).logits, rtol=0, atol=0)


def test_checkpoint_round_trip_is_bit_identical(tmp_path):
    actor = _actor(seed=0)
    actor.set_distribution(sampling="gaussian", decoding="mean")
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.01 * torch.randn_like(p))  # weights no fresh build has
    save_checkpoint(tmp_path / "ckpt.pt", step=1, modules={"policy": actor})
    fresh = _actor(seed=5)
    fresh.set_distribution(sampling="gaussian", decoding="mean")
    load_checkpoint(tmp_path / "ckpt.pt", modules={"policy": fresh}, restore_rng=False)
    for (name, a), b in zip(actor.state_dict().items(), fresh.state_dict().values()):
        assert torch.equal(a, b), name
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert torch.equal(actor(_td())["action"], fresh(_td())["action"])


def test_from_pretrained_reads_a_local_directory(tmp_path):
    tok = word_tokenizer(TEXTS)
    model = transformers.AutoModelForCausalLM.from_config(_config("llama", len(tok)))
    model.save_pretrained(tmp_path / "tiny")
    tok.save_pretrained(tmp_path / "tiny")
    actor = HFActor.from_pretrained(tmp_path / "tiny", num_tokens=K, instructions=TEXTS,
                                    chunk_size=H, seed=0)
    assert actor(_td())["action"].shape == (3, H, 4)
    with pytest.raises(FileNotFoundError, match="no_such_model"):
        HFActor.from_pretrained(tmp_path / "no_such_model", instructions=TEXTS)


def test_recap_copy_acts_identically_and_warmup_trains():
    actor = _actor()
    recap = actor.with_advantage_input().set_advantage(1)
    assert isinstance(recap, HFActor) and recap.advantage_input
    torch.testing.assert_close(recap.get_dist(_td()).logits, actor.get_dist(_td()).logits,
                               rtol=0, atol=0)
    from torchrl_extoken.recipes import make_book, make_demos

    demos = make_demos("spatial", 3, tasks=[0], progress=False)
    data = chunk_dataset(demos, H, tokens=make_book(demos, K=K))
    result = warmup(actor, data, steps=3, batch_size=16, progress=False)
    assert result.steps == 3 and all(math.isfinite(r["loss_bc"]) for r in result.history)


@pytest.mark.parametrize("kind,level,sampling", [("llama", "element", "bins"),
                                                 ("gpt2", "chunk", "gaussian")])
def test_ratio_is_exactly_one_at_the_first_minibatch(kind, level, sampling):
    actor = _actor(kind)
    actor.set_distribution(temperature=0.7 if sampling == "bins" else 1.0,
                           log_prob_level=level, sampling=sampling, noise_std=0.1)
    config = GRPOConfig(rollouts_per_step=4, group_size=4, tasks=[0], collector="single",
                        tokens="uniform", token_draw="at_reset")
    collector, env = make_grpo_collector(config, actor)
    env.base_env.max_steps = 24
    collector.set_seed(0)
    with set_exploration_type(ExplorationType.RANDOM):
        batch = next(iter(collector)).reshape(-1)
    collector.shutdown()
    loss = make_grpo_loss(actor)
    batch.set("advantage", torch.randn(batch.shape[0], 1))
    out = loss(batch[: batch.shape[0] // 2])  # a minibatch: another batch size, same log-probs
    assert float(out["clip_fraction"]) == 0.0 and float(out["kl_approx"]) == 0.0
    lp = actor.get_dist(batch.copy()).log_prob(batch["action"])
    assert torch.equal(lp, batch["action_log_prob"])


@pytest.mark.parametrize("instruction", ["task_id", "text"])
def test_evaluate_takes_it_unchanged(instruction):
    from torchrl_extoken.evaluation import evaluate

    actor = _actor(instruction=instruction,
                   instructions=TEXTS if instruction == "task_id" else None)
    result = evaluate(actor, "spatial", tokens="uniform", tasks=[0, 1], n_init_states=1,
                      progress=False)
    assert len(result.per_task()) == 2 and 0.0 <= result.mean <= 1.0


@pytest.mark.slow
def test_multisync_workers_run_it():
    actor = _actor()
    config = GRPOConfig(rollouts_per_step=8, group_size=4, tasks=[0, 1], collector="multisync",
                        num_workers=2, tokens="uniform", token_draw="at_reset")
    collector, _ = make_grpo_collector(config, actor)
    try:
        collector.set_seed(0)
        with set_exploration_type(ExplorationType.RANDOM):
            batch = next(iter(collector)).reshape(-1)
    finally:
        collector.shutdown()
    assert int(batch["next", "done"].sum()) == 8 and batch["action"].shape[-2:] == (H, 4)


@pytest.mark.slow
def test_train_recap_takes_it_unchanged(tmp_path):
    from torchrl_extoken.recipes import make_book, make_demos
    from torchrl_extoken.training import RecapConfig, train_recap

    demos = make_demos("spatial", 3, tasks=[0], progress=False)
    book = make_book(demos, K=K)
    config = RecapConfig(suite="spatial", tasks=[0], steps=1, rollouts_per_step=4, group_size=4,
                         eval_init_states=1, tokens="uniform", sft_steps=3, sft_batch_size=16,
                         value_steps=3, collector="single", progress=False,
                         sampling="gaussian", eval_decoding="mean", out=str(tmp_path))
    actor = _actor().with_advantage_input()
    result = train_recap(config, actor, demos=demos, demo_tokens=book)
    assert len(result.history) == 1 and actor.fixed_advantage == 1
    assert (tmp_path / "checkpoint.pt").is_file()


@pytest.mark.slow
def test_train_grpo_takes_it_unchanged_and_checkpoints_it(tmp_path):
    actor = _actor()
    config = GRPOConfig(rollouts_per_step=4, group_size=4, tasks=[0], collector="single",
                        tokens="uniform", steps=1, eval_every=0, progress=False,
                        keep_return_bounds=None, lr=1e-3, sampling="gaussian",
                        out=str(tmp_path))
    result = train_grpo(config, actor)
    assert result.history[0]["losses/ratio_first"] == pytest.approx(1.0, abs=1e-6)
    fresh = _actor(seed=3)
    load_checkpoint(tmp_path / "checkpoint.pt", modules={"policy": fresh}, restore_rng=False)
    for (name, a), b in zip(actor.state_dict().items(), fresh.state_dict().values()):
        assert torch.equal(a, b), name


@pytest.mark.parametrize("change,match", [
    ({"state_dim": 0}, "state_dim must be an integer >= 1, got 0"),
    ({"chunk_size": 2.5}, "chunk_size must be an integer >= 1, got 2.5"),
    ({"action_head": "tokens"}, "action_head must be one of .*'tokens'"),
    ({"instruction": "hash"}, "instruction must be one of .*'hash'"),
    ({"instructions": None}, "instruction='task_id' needs instructions"),
    ({"instructions": "pick"}, "instructions must be a non-empty list of strings.*'pick'"),
    ({"max_prompt_tokens": 3}, r"is \d+ tokens long, more than max_prompt_tokens=3"),
    ({"num_tokens": -1}, "num_tokens must be an integer >= 0, got -1"),
    ({"low": 1.0}, "low must be < high .*low=1.0"),
])
def test_bad_arguments_name_the_value(change, match):
    with pytest.raises(ValueError, match=match):
        _actor(**change)


def test_bad_objects_and_inputs():
    tok = word_tokenizer(TEXTS)
    with pytest.raises(ValueError, match=r"vocab_size must cover the tokenizer's \d+ tokens, got vocab_size=4"):
        HFPolicyNet.from_config(_config("llama", 4), tok, instructions=TEXTS)
    with pytest.raises(TypeError, match="backbone must be a transformers causal LM .*got Linear"):
        HFPolicyNet(torch.nn.Linear(2, 2), tok, instructions=TEXTS)
    with pytest.raises(TypeError, match="texts must be a sequence of strings"):
        word_tokenizer("pick up")
    with pytest.raises(TypeError, match="either a net or network keyword arguments"):
        HFActor(_actor().net, chunk_size=2)
    actor = _actor()
    with pytest.raises(ValueError, match=r"exploration token at key 'exploration_token' must lie in \[0, 3\).*\[7\]"):
        actor(_td(1, token=(7,), task=(0,)))
    with pytest.raises(ValueError, match="task id"):
        actor(_td(1, token=(0,), task=(len(TEXTS),)))
    with pytest.raises(MissingKeyError, match="task_id"):
        actor(_td().exclude("task_id"))
    with pytest.raises(ValueError, match="holds 3"):  # a tokenizer saved with K=3, read as 2
        HFPolicyNet(actor.net.backbone, actor.net.text_tokenizer, num_tokens=2,
                    instructions=TEXTS)


def _example():
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / "hf_policy_grpo.py"
    spec = importlib.util.spec_from_file_location("hf_policy_grpo", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["hf_policy_grpo"] = module  # dataclasses resolve the Args annotations there
    spec.loader.exec_module(module)
    return module


def test_the_example_refuses_bad_arguments_before_any_work(tmp_path):
    example = _example()
    out = tmp_path / "run"
    gpus = torch.cuda.device_count()
    with pytest.raises(ValueError, match=f"device='cuda:{gpus}'"):
        example.main(["--device", f"cuda:{gpus}", "--out", str(out), "--no-progress"])
    with pytest.raises(FileNotFoundError, match="no_such_model"):
        example.main(["--model", str(tmp_path / "no_such_model"), "--out", str(out),
                      "--no-progress"])
    with pytest.raises(ValueError, match="no_such_task"):
        example.main(["--tasks", "0,no_such_task", "--out", str(out), "--no-progress"])
    assert not out.exists(), "nothing is written before the arguments are checked"


@pytest.mark.slow
def test_the_example_runs_on_cpu_in_under_a_minute(tmp_path):
    import json
    import subprocess
    import sys
    import time
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, str(root / "examples" / "hf_policy_grpo.py"), "--demos-per-task", "3",
           "--warmup-steps", "5", "--rl-steps", "1", "--budget", "8", "--eval-init-states", "1",
           "--hidden-size", "32", "--device", "cpu", "--out", str(tmp_path), "--no-progress"]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    seconds = time.perf_counter() - t0
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "## greedy success on 1 eval init states per task" in proc.stdout
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert set(summary["success"]) == {"warm-up", "after RL"}
    assert len(summary["tasks"]) == 2 and len(summary["grpo"]["history"]) == 1
    row = summary["grpo"]["history"][0]  # a step whose groups all failed alike is skipped
    assert row.get("losses/ratio_first", 1.0) == pytest.approx(1.0, abs=1e-6)
    assert summary["parameters"] < 2_000_000  # a few MB
    assert seconds < 60, f"the example took {seconds:.0f} s"
