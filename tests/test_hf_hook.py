"""The HF hook on tiny, randomly initialised causal LMs with a locally built tokenizer."""

from __future__ import annotations

import pytest
import torch

transformers = pytest.importorskip("transformers")
tokenizers = pytest.importorskip("tokenizers")

from torchrl_extoken.modules.hf import (  # noqa: E402
    ADVANTAGE_TOKENS,
    add_advantage_tokens,
    add_exploration_tokens,
    advantage_token_ids,
    append_advantage_embedding,
    append_advantage_token,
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


# --- the RECAP advantage indicator -------------------------------------------------------

PAD = WORDS.index("[PAD]")


def _hf_position_ids(mask: torch.Tensor) -> torch.Tensor:
    """Position ids from the mask, as ``generate`` builds them (cumsum - 1, pads at 0)."""
    return (mask.long().cumsum(-1) - 1).masked_fill(mask == 0, 0)


@pytest.fixture(params=["llama", "gpt2"])
def recap(request):
    model, tok = _model(request.param), _tokenizer()
    ex_ids = add_exploration_tokens(model, tok, K)
    adv_ids = add_advantage_tokens(model, tok)
    return model, tok, ex_ids, adv_ids


@pytest.mark.parametrize("kind", ["llama", "gpt2"])
@pytest.mark.parametrize("exploration_first", [True, False])
def test_advantage_tokens_are_added_and_compose(kind, exploration_first):
    model, tok = _model(kind), _tokenizer()
    if exploration_first:
        ex_ids = add_exploration_tokens(model, tok, K)
        adv_ids = add_advantage_tokens(model, tok)
    else:
        adv_ids = add_advantage_tokens(model, tok)
        ex_ids = add_exploration_tokens(model, tok, K)
    assert len(tok) == len(WORDS) + K + 2
    assert tok.convert_ids_to_tokens(adv_ids.tolist()) == list(ADVANTAGE_TOKENS)
    assert not set(adv_ids.tolist()) & set(ex_ids.tolist())
    assert len(set(adv_ids.tolist()) | set(ex_ids.tolist())) == K + 2
    assert model.get_input_embeddings().weight.shape[0] >= len(tok)
    assert model.get_output_embeddings().weight.shape[0] >= len(tok)
    # both lookups still work, whichever was added first
    torch.testing.assert_close(advantage_token_ids(tok), adv_ids)
    torch.testing.assert_close(exploration_token_ids(tok, K), ex_ids)
    rows = model.get_input_embeddings().weight[torch.cat([ex_ids, adv_ids])]
    assert torch.pdist(rows).min() > 1e-3, "all K + 2 new rows differ at init"
    assert tok("pick <advantage_positive> <extoken_1>")["input_ids"][1:] == [
        int(adv_ids[1]), int(ex_ids[1])
    ]


def test_refactor_keeps_exploration_init_bit_identical():
    # the shared helper must not change add_exploration_tokens: same rows as the formula
    model, tok = _model("llama"), _tokenizer()
    old = model.get_input_embeddings().weight.detach().clone()
    ids = add_exploration_tokens(model, tok, K, init_noise=0.5, seed=7)
    noise = torch.randn(K, old.shape[1], generator=torch.Generator().manual_seed(7))
    expected = old.mean(0) + 0.5 * old.std(0) * noise
    assert torch.equal(model.get_input_embeddings().weight[ids], expected)


def test_the_indicator_changes_the_output(recap):
    model, tok, ex_ids, adv_ids = recap
    prompt = torch.tensor([tok(PROMPT)["input_ids"]] * 2)
    seq, mask = append_exploration_token(prompt, torch.tensor([1, 1]), ex_ids)
    seq, mask = append_advantage_token(seq, torch.tensor([0, 1]), adv_ids, mask, pad_token_id=PAD)
    assert seq[:, -2].tolist() == [int(ex_ids[1])] * 2, "exploration token, then indicator"
    assert seq[:, -1].tolist() == adv_ids.tolist()
    with torch.no_grad():
        logits = model(input_ids=seq, attention_mask=mask).logits[:, -1]
    assert (logits[0] - logits[1]).abs().max() > 1e-3


@pytest.mark.parametrize("kind", ["llama", "gpt2"])
def test_a_dropped_indicator_is_the_unconditioned_prompt(kind):
    model, tok = _model(kind), _tokenizer()
    ex_ids, adv_ids = add_exploration_tokens(model, tok, K), add_advantage_tokens(model, tok)
    tok.padding_side = "left"
    short = "pick up the red cube"
    enc = tok([PROMPT, short], padding=True, return_tensors="pt")
    token = torch.tensor([2, 0])
    base, base_mask = append_exploration_token(enc["input_ids"], token, ex_ids,
                                               enc["attention_mask"])
    seq, mask = append_advantage_token(base, torch.tensor([-1, -1]), adv_ids, base_mask,
                                       pad_token_id=PAD)
    # the pad goes on the padding side: the batch stays left padded, ends with real tokens
    assert seq[:, 0].tolist() == [PAD, PAD] and mask[:, 0].tolist() == [0, 0]
    assert torch.equal(seq[:, 1:], base) and torch.equal(mask[:, 1:], base_mask)
    with torch.no_grad():
        ref = model(input_ids=base, attention_mask=base_mask,
                    position_ids=_hf_position_ids(base_mask)).logits[:, -1]
        out = model(input_ids=seq, attention_mask=mask,
                    position_ids=_hf_position_ids(mask)).logits[:, -1]
        torch.testing.assert_close(out, ref, atol=1e-5, rtol=0)
        if kind == "llama":
            # RoPE is relative: the shift by the front pad cancels even with HF's default
            # position ids (0..L). GPT-2's learned absolute positions do not; it needs the
            # mask-derived position ids above (as generate builds them).
            out_default = model(input_ids=seq, attention_mask=mask).logits[:, -1]
            ref_default = model(input_ids=base, attention_mask=base_mask).logits[:, -1]
            torch.testing.assert_close(out_default, ref_default, atol=1e-5, rtol=0)
        # all rows dropped, mixed with kept rows in one batch: the dropped one is unchanged
        mixed, mixed_mask = append_advantage_token(base, torch.tensor([[1], [-1]]), adv_ids,
                                                   base_mask, pad_token_id=PAD)
        out_mixed = model(input_ids=mixed, attention_mask=mixed_mask,
                          position_ids=_hf_position_ids(mixed_mask)).logits[:, -1]
        torch.testing.assert_close(out_mixed[1], ref[1], atol=1e-5, rtol=0)
        assert (out_mixed[0] - ref[0]).abs().max() > 1e-3
        # and through generate (which builds the position ids itself), greedy; no EOS (the
        # tiny Llama's default eos id 2 is a word here) so both batches run all steps
        model.generation_config.eos_token_id = None
        gen_kw = dict(max_new_tokens=3, do_sample=False, pad_token_id=PAD,
                      output_logits=True, return_dict_in_generate=True)
        g_mixed = model.generate(input_ids=mixed, attention_mask=mixed_mask, **gen_kw)
        g_ref = model.generate(input_ids=base, attention_mask=base_mask, **gen_kw)
    assert g_mixed.sequences[1, mixed.shape[1]:].tolist() == \
        g_ref.sequences[1, base.shape[1]:].tolist()
    for step_mixed, step_ref in zip(g_mixed.logits, g_ref.logits):
        torch.testing.assert_close(step_mixed[1], step_ref[1], atol=1e-5, rtol=0)


def test_a_dropped_indicator_in_training_layout_leaves_the_continuation_unchanged(recap):
    # right-padded prompts, then action tokens appended after the indicator (teacher forcing)
    model, tok, ex_ids, adv_ids = recap
    tok.padding_side = "right"
    enc = tok([PROMPT, "pick up the red cube"], padding=True, return_tensors="pt")
    base, base_mask = append_exploration_token(enc["input_ids"], torch.tensor([0, 1]), ex_ids,
                                               enc["attention_mask"])
    seq, mask = append_advantage_token(base, torch.tensor([-1, -1]), adv_ids, base_mask,
                                       pad_token_id=PAD)
    # right padding: the pad joins each row's padding, right after its last real token
    # (for the full-length row: at the end), so the batch stays right padded
    assert torch.equal(seq[:, :-1], base) and seq[:, -1].tolist() == [PAD, PAD]
    assert mask.sum(-1).tolist() == base_mask.sum(-1).tolist()
    actions = torch.tensor([tok("place it on the plate")["input_ids"]] * 2)
    ones = torch.ones_like(actions)

    def run(ids, m):
        # gather the action positions of each row (they follow its real tokens)
        full, full_mask = torch.cat([ids, actions], 1), torch.cat([m, ones], 1)
        logits = model(input_ids=full, attention_mask=full_mask,
                       position_ids=_hf_position_ids(full_mask)).logits
        return logits[:, -actions.shape[1]:]

    with torch.no_grad():
        torch.testing.assert_close(run(seq, mask), run(base, base_mask), atol=1e-5, rtol=0)


def test_indicator_none_returns_the_inputs_unchanged(recap):
    model, tok, _, adv_ids = recap
    prompt = torch.tensor([tok(PROMPT)["input_ids"]] * 2)
    seq, mask = append_advantage_token(prompt, None, adv_ids)
    assert seq is prompt and torch.equal(mask, torch.ones_like(prompt))
    given = torch.ones_like(prompt)
    assert append_advantage_token(prompt, None, adv_ids, given)[1] is given
    embeds = model.get_input_embeddings()(prompt)
    e, m = append_advantage_embedding(model, embeds, None, adv_ids)
    assert e is embeds and m.shape == prompt.shape


def test_the_gradient_reaches_the_advantage_row(recap):
    model, tok, ex_ids, adv_ids = recap
    prompt = torch.tensor([tok(PROMPT)["input_ids"]] * 2)
    seq, mask = append_exploration_token(prompt, torch.tensor([0, 0]), ex_ids)
    seq, mask = append_advantage_token(seq, torch.tensor([1, -1]), adv_ids, mask,
                                       pad_token_id=PAD)
    model.zero_grad()
    model(input_ids=seq, attention_mask=mask, position_ids=_hf_position_ids(mask)
          ).logits[:, -1].logsumexp(-1).sum().backward()
    grad = model.get_input_embeddings().weight.grad
    assert grad[adv_ids[1]].abs().sum() > 0, "the used indicator's row gets a gradient"
    assert grad[ex_ids[0]].abs().sum() > 0
    if model.get_output_embeddings().weight is not model.get_input_embeddings().weight:
        assert grad[adv_ids[0]].abs().sum() == 0, "the unused indicator's row gets none"


def test_advantage_inputs_embeds_path_matches_the_ids_path(recap):
    model, tok, ex_ids, adv_ids = recap
    tok.padding_side = "left"
    enc = tok([PROMPT, "pick up the red cube", PROMPT], padding=True, return_tensors="pt")
    token, indicator = torch.tensor([0, 2, 1]), torch.tensor([1, -1, 0])
    seq, mask = append_exploration_token(enc["input_ids"], token, ex_ids, enc["attention_mask"])
    seq, mask = append_advantage_token(seq, indicator, adv_ids, mask, pad_token_id=PAD)
    embeds, emask = append_exploration_embedding(
        model, model.get_input_embeddings()(enc["input_ids"]), token, ex_ids,
        enc["attention_mask"],
    )
    embeds, emask = append_advantage_embedding(model, embeds, indicator, adv_ids, emask)
    assert torch.equal(mask, emask)
    assert torch.equal(embeds[1, 0], torch.zeros(embeds.shape[-1])), "dropped: a zero vector"
    pos = _hf_position_ids(mask)
    out_ids = model(input_ids=seq, attention_mask=mask, position_ids=pos).logits
    out_emb = model(inputs_embeds=embeds, attention_mask=emask, position_ids=pos).logits
    real = mask.bool()  # a pad position's output depends on its input: compare real ones
    torch.testing.assert_close(out_emb[real], out_ids[real])
    model.zero_grad()
    out_emb[:, -1].sum().backward()
    grad = model.get_input_embeddings().weight.grad
    assert grad[adv_ids[0]].abs().sum() > 0 and grad[adv_ids[1]].abs().sum() > 0


def test_advantage_padding_layouts():
    adv = torch.tensor([200, 201])
    pad = 0
    # left padding: kept rows at the end, a dropped row gets one more pad in front
    ids = torch.tensor([[5, 6, 7], [pad, 8, 9], [pad, pad, 10], [13, 14, 15]])
    mask = torch.tensor([[1, 1, 1], [0, 1, 1], [0, 0, 1], [1, 1, 1]])
    out, out_mask = append_advantage_token(ids, torch.tensor([1, 0, -1, -1]), adv, mask,
                                           pad_token_id=pad)
    assert out.tolist() == [[5, 6, 7, 201], [pad, 8, 9, 200], [pad, pad, pad, 10],
                            [pad, 13, 14, 15]]
    assert out_mask.tolist() == [[1, 1, 1, 1], [0, 1, 1, 1], [0, 0, 0, 1], [0, 1, 1, 1]]
    # right padding: every row right after its last real token, a dropped one as a pad
    ids = torch.tensor([[5, 6, 7], [10, pad, pad], [11, 12, pad], [13, 14, 15]])
    mask = torch.tensor([[1, 1, 1], [1, 0, 0], [1, 1, 0], [1, 1, 1]])
    out, out_mask = append_advantage_token(ids, torch.tensor([1, 1, -1, -1]), adv, mask,
                                           pad_token_id=pad)
    assert out.tolist() == [[5, 6, 7, 201], [10, 201, pad, pad], [11, 12, pad, pad],
                            [13, 14, 15, pad]]
    assert out_mask.tolist() == [[1, 1, 1, 1], [1, 1, 0, 0], [1, 1, 0, 0], [1, 1, 1, 0]]
    # no mask: no padding, one column each; a scalar indicator applies to every row
    out, out_mask = append_advantage_token(ids[:2], torch.tensor(1), adv, pad_token_id=pad)
    assert out[:, -1].tolist() == [201, 201] and out_mask.tolist() == [[1] * 4] * 2


def test_advantage_bad_input():
    model, tok = _model("llama"), _tokenizer()
    prompt = torch.tensor([[2, 3, 4]])
    with pytest.raises(ValueError, match=r"lacks \['<advantage_negative>', '<advantage_posi"):
        advantage_token_ids(tok)
    adv_ids = add_advantage_tokens(model, tok)
    with pytest.raises(ValueError, match=r"already holds the advantage tokens \['<advantage_neg"):
        add_advantage_tokens(model, tok)
    with pytest.raises(ValueError, match=r"-1 \(dropped\), 0 .* or 1 .*got the value\(s\) \[2\]"):
        append_advantage_token(prompt, torch.tensor([2]), adv_ids)
    with pytest.raises(ValueError, match=r"got the value\(s\) \[-3, 5\]"):
        append_advantage_embedding(model, torch.zeros(2, 3, 32), torch.tensor([5, -3]), adv_ids)
    with pytest.raises(ValueError, match=r"one advantage indicator per sequence \(1\), got 2"):
        append_advantage_token(prompt, torch.tensor([0, 1]), adv_ids)
    with pytest.raises(ValueError, match=r"one advantage indicator per sequence \(3\), got 1"):
        append_advantage_embedding(model, torch.zeros(3, 3, 32), torch.tensor([[1]]), adv_ids)
    with pytest.raises(ValueError, match=r"shape \[2\].*got shape \[3\]"):
        append_advantage_token(prompt, torch.tensor([0]), torch.tensor([7, 8, 9]))
    with pytest.raises(TypeError, match="integer tensor"):
        append_advantage_token(prompt, torch.tensor([1.0]), adv_ids)
