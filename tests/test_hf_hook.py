"""The HF hook on tiny, randomly initialised causal LMs with a locally built tokenizer."""

from __future__ import annotations

import pytest
import torch

transformers = pytest.importorskip("transformers")
tokenizers = pytest.importorskip("tokenizers")

from torchrl_extoken.modules.hf import (  # noqa: E402
    add_exploration_tokens,
    append_exploration_embedding,
    append_exploration_token,
    exploration_token_ids,
)

K = 3
WORDS = ["[UNK]", "[PAD]", "in", "what", "action", "should", "the", "robot", "take", "to",
         "pick", "up", "red", "blue", "cube", "and", "place", "it", "on", "plate", "out"]




def _tokenizer():
    from tokenizers import Tokenizer
    from tokenizers.models import WordLevel
    from tokenizers.pre_tokenizers import Whitespace

    core = Tokenizer(WordLevel({w: i for i, w in enumerate(WORDS)}, unk_token="[UNK]"))
    core.pre_tokenizer = Whitespace()
    return transformers.PreTrainedTokenizerFast(
        tokenizer_object=core, unk_token="[UNK]", pad_token="[PAD]"
    )


def _model(kind: str):
    torch.manual_seed(0)
    if kind == "llama":
        cfg = transformers.LlamaConfig(
            vocab_size=len(WORDS), hidden_size=32, intermediate_size=64, num_hidden_layers=2,
            num_attention_heads=2, num_key_value_heads=2, max_position_embeddings=64,
        )
        return transformers.LlamaForCausalLM(cfg).eval()
    cfg = transformers.GPT2Config(  # tied input/output embeddings
        vocab_size=len(WORDS), n_embd=32, n_layer=2, n_head=2, n_positions=64
    )
    return transformers.GPT2LMHeadModel(cfg).eval()


PROMPT = "what action should the robot take to pick up the red cube"


@pytest.fixture(params=["llama", "gpt2"])
def hooked(request):
    model, tok = _model(request.param), _tokenizer()
    ids = add_exploration_tokens(model, tok, K)
    return model, tok, ids


def test_tokens_are_added_and_embeddings_resized(hooked):
    model, tok, ids = hooked
    assert len(tok) == len(WORDS) + K
    assert tok.convert_ids_to_tokens(ids.tolist()) == [f"<extoken_{i}>" for i in range(K)]
    assert model.get_input_embeddings().weight.shape[0] >= len(tok)
    assert model.get_output_embeddings().weight.shape[0] >= len(tok)
    rows = model.get_input_embeddings().weight[ids]
    assert torch.pdist(rows).min() > 1e-3, "the K rows differ at init"
    torch.testing.assert_close(exploration_token_ids(tok, K), ids)
    # the tokenizer keeps a special token whole
    assert tok("pick <extoken_1> cube")["input_ids"][1] == int(ids[1])


def test_the_token_changes_the_output(hooked):
    model, tok, ids = hooked
    prompt = torch.tensor([tok(PROMPT)["input_ids"]] * K)
    with torch.no_grad():
        seq, mask = append_exploration_token(prompt, torch.arange(K), ids)
        logits = model(input_ids=seq, attention_mask=mask).logits[:, -1]
        plain = model(input_ids=prompt).logits[:, -1]
    # every pair of tokens gives another next-token distribution, and none is the plain one
    for i in range(K):
        assert (logits[i] - plain[0]).abs().max() > 1e-3
        for j in range(i + 1, K):
            assert (logits[i] - logits[j]).abs().max() > 1e-3, (i, j)


def test_the_gradient_reaches_the_token_row(hooked):
    model, tok, ids = hooked
    prompt = torch.tensor([tok(PROMPT)["input_ids"]])
    seq, mask = append_exploration_token(prompt, torch.tensor([2]), ids)
    model.zero_grad()
    model(input_ids=seq, attention_mask=mask).logits[:, -1].logsumexp(-1).sum().backward()
    grad = model.get_input_embeddings().weight.grad
    assert grad[ids[2]].abs().sum() > 0, "the used token's row gets a gradient"
    if model.get_output_embeddings().weight is not model.get_input_embeddings().weight:
        # untied head: the unused tokens' input rows get none
        assert grad[ids[0]].abs().sum() == 0 and grad[ids[1]].abs().sum() == 0


def test_inputs_embeds_path_matches_the_ids_path(hooked):
    model, tok, ids = hooked
    prompt = torch.tensor([tok(PROMPT)["input_ids"]] * 2)
    token = torch.tensor([[0], [2]])
    seq, mask = append_exploration_token(prompt, token, ids)
    embeds, emask = append_exploration_embedding(
        model, model.get_input_embeddings()(prompt), token, ids
    )
    assert torch.equal(mask, emask)
    out_ids = model(input_ids=seq, attention_mask=mask).logits
    out_emb = model(inputs_embeds=embeds, attention_mask=emask).logits
    torch.testing.assert_close(out_emb, out_ids)
    model.zero_grad()
    out_emb[:, -1].sum().backward()
    assert model.get_input_embeddings().weight.grad[ids[2]].abs().sum() > 0


def test_padding_layouts():
    token_ids = torch.tensor([100, 101, 102])
    pad = 0
    ids = torch.tensor([[5, 6, 7], [pad, 8, 9], [10, pad, pad]])
    left_or_none = torch.tensor([[1, 1, 1], [0, 1, 1], [1, 0, 0]])
    out, mask = append_exploration_token(ids, torch.tensor([0, 1, 2]), token_ids, left_or_none)
    # the token goes right after each row's last real token
    assert out.tolist() == [[5, 6, 7, 100], [pad, 8, 9, 101], [10, 102, pad, pad]]
    assert mask.tolist() == [[1, 1, 1, 1], [0, 1, 1, 1], [1, 1, 0, 0]]


def test_bad_input():
    model, tok = _model("llama"), _tokenizer()
    ids = add_exploration_tokens(model, tok, K)
    prompt = torch.tensor([[2, 3, 4]])
    with pytest.raises(ValueError, match=rf"must lie in \[0, {K}\), got the value\(s\) \[{K}\]"):
        append_exploration_token(prompt, torch.tensor([K]), ids)
    with pytest.raises(ValueError, match=r"must lie in \[0, 3\).*\[-1\]"):
        append_exploration_embedding(model, torch.zeros(1, 3, 32), torch.tensor([-1]), ids)
    with pytest.raises(TypeError, match="integer tensor"):
        append_exploration_token(prompt, torch.tensor([0.0]), ids)
    with pytest.raises(ValueError, match=r"one exploration token per sequence \(1\), got 2"):
        append_exploration_token(prompt, torch.tensor([0, 1]), ids)
    with pytest.raises(ValueError, match="Expected the tokenizer to hold K=4 .* holds 3"):
        exploration_token_ids(tok, 4)
    with pytest.raises(ValueError, match="already holds exploration tokens"):
        add_exploration_tokens(model, tok, K)
    with pytest.raises(ValueError, match="num_tokens must be >= 1, got 0"):
        add_exploration_tokens(_model("llama"), _tokenizer(), 0)
