"""Exploration tokens for a real, ``transformers``-based VLA.

ExToken adds ``K`` special tokens to a VLA's vocabulary and appends one of them to the
input sequence; the rest of the model is unchanged. :func:`add_exploration_tokens` does
the vocabulary and embedding part; :func:`append_exploration_token` (token ids) and
:func:`append_exploration_embedding` (``inputs_embeds``, for VLAs that splice image
features into the embedded prompt, e.g. OpenVLA) do the appending.

For RECAP (advantage-conditioned policy improvement, as in pi*0.6) the prompt can also
carry a binary advantage indicator ``I`` (``0``: advantage negative, ``1``: positive), or
none (the indicator is dropped: the unconditioned policy). The indicator has its own two
vocabulary entries (:data:`ADVANTAGE_TOKENS`) and its own functions,
:func:`add_advantage_tokens`, :func:`advantage_token_ids`, :func:`append_advantage_token`
and :func:`append_advantage_embedding`, independent of the exploration tokens. A caller
that uses both appends the exploration token first, then the indicator, so that the two
take separate positions::

    seq, mask = append_exploration_token(prompt, token, extoken_ids, mask)
    seq, mask = append_advantage_token(seq, indicator, advantage_ids, mask)

``transformers`` is an optional dependency (``pip install torchrl-extoken[hf]``); nothing
here imports it: the functions only call methods of the objects they are given.
"""

from __future__ import annotations

import re

import torch

from ..validation import check_index, check_integer

__all__ = [
    "ADVANTAGE_TOKENS",
    "add_advantage_tokens",
    "add_exploration_tokens",
    "advantage_token_ids",
    "append_advantage_embedding",
    "append_advantage_token",
    "append_exploration_embedding",
    "append_exploration_token",
    "exploration_token_ids",
    "exploration_token_strings",
]

_TEMPLATE = "<extoken_{}>"

ADVANTAGE_TOKENS = ("<advantage_negative>", "<advantage_positive>")
"""The advantage-indicator tokens; entry ``I`` stands for ``I`` (0: negative, 1: positive)."""


def exploration_token_strings(num_tokens: int, template: str = _TEMPLATE) -> list[str]:
    """The special-token strings ``<extoken_0>`` ... ``<extoken_{K-1}>``.

    Args:
        num_tokens (int): ``K``.
        template (str): a ``str.format`` template with one field. Defaults to
            ``"<extoken_{}>"``.

    Example:
        >>> exploration_token_strings(2)
        ['<extoken_0>', '<extoken_1>']
    """
    if num_tokens < 1:
        raise ValueError(f"num_tokens must be >= 1, got {num_tokens}.")
    return [template.format(i) for i in range(num_tokens)]


def _present(tokenizer, template: str) -> list[str]:
    pattern = re.compile("^" + re.escape(template).replace(r"\{\}", r"\d+") + "$")
    return sorted(t for t in tokenizer.get_vocab() if pattern.match(t))


def exploration_token_ids(tokenizer, num_tokens: int, template: str = _TEMPLATE) -> torch.Tensor:
    """Vocabulary ids of the ``K`` exploration tokens already in ``tokenizer``.

    Args:
        tokenizer: a ``transformers`` tokenizer that went through
            :func:`add_exploration_tokens`.
        num_tokens (int): the ``K`` the caller expects.
        template (str): see :func:`exploration_token_strings`.

    Returns:
        a ``LongTensor`` ``[K]``: entry ``k`` is the id of ``<extoken_k>``.

    Raises:
        ValueError: if the tokenizer holds another number of exploration tokens.

    Example:
        >>> ids = exploration_token_ids(tokenizer, 4)  # doctest: +SKIP
    """
    present = _present(tokenizer, template)
    expected = exploration_token_strings(num_tokens, template)
    if sorted(expected) != present:
        raise ValueError(
            f"Expected the tokenizer to hold K={num_tokens} exploration tokens "
            f"({expected[0]} ... {expected[-1]}), but it holds {len(present)}: {present}. "
            f"Call add_exploration_tokens(model, tokenizer, {num_tokens}) on a fresh tokenizer, "
            "or pass the K it was built with."
        )
    return torch.tensor(tokenizer.convert_tokens_to_ids(expected), dtype=torch.long)


def add_exploration_tokens(
    model,
    tokenizer,
    num_tokens: int,
    *,
    template: str = _TEMPLATE,
    init_noise: float = 1.0,
    seed: int = 0,
) -> torch.Tensor:
    """Adds ``K`` exploration tokens to a tokenizer and resizes the model's embeddings.

    The new input-embedding rows start at the mean of the existing rows plus Gaussian
    noise of ``init_noise`` times their per-dimension standard deviation (seeded), so
    that the ``K`` tokens differ from the start. (HF's default mean resizing can give
    ``K`` identical rows when the embedding covariance is singular, and identical tokens
    would carry no signal until training separates them.) New output-embedding rows of
    an untied LM head start at the mean: the model never has to emit these tokens.

    Args:
        model: a ``transformers`` ``PreTrainedModel`` (anything with
            ``resize_token_embeddings`` and ``get_input_embeddings``).
        tokenizer: its ``transformers`` tokenizer.
        num_tokens (int): ``K``.

    Keyword Args:
        template (str): see :func:`exploration_token_strings`.
        init_noise (float): noise scale of the new rows, in units of the per-dimension
            std of the old rows. Defaults to ``1.0``.
        seed (int): seeds the noise. Defaults to ``0``.

    Returns:
        a ``LongTensor`` ``[K]`` of the new token ids (see :func:`exploration_token_ids`).

    Raises:
        ValueError: if the tokenizer already holds exploration tokens.

    Examples:
        >>> ids = add_exploration_tokens(model, tokenizer, 4)  # doctest: +SKIP
        >>> tokenizer.convert_ids_to_tokens(ids.tolist())  # doctest: +SKIP
        ['<extoken_0>', '<extoken_1>', '<extoken_2>', '<extoken_3>']
    """
    strings = exploration_token_strings(num_tokens, template)
    present = _present(tokenizer, template)
    if present:
        raise ValueError(
            f"The tokenizer already holds exploration tokens {present}; use "
            "exploration_token_ids(tokenizer, K) to look them up instead of adding more."
        )
    return _add_special_tokens(model, tokenizer, strings, init_noise=init_noise, seed=seed)


def _add_special_tokens(model, tokenizer, strings, *, init_noise: float, seed: int) -> torch.Tensor:
    """Adds ``strings`` as special tokens, resizes the embeddings and initialises the rows.

    New input rows: mean of the old rows plus seeded noise of ``init_noise`` times their
    per-dimension std. New rows of an untied output embedding: the mean of its old rows.
    """
    old_rows = model.get_input_embeddings().weight.shape[0]
    tokenizer.add_tokens(strings, special_tokens=True)
    ids = torch.tensor(tokenizer.convert_tokens_to_ids(strings), dtype=torch.long)
    new_rows = max(len(tokenizer), int(ids.max()) + 1)
    if new_rows > old_rows:
        try:
            model.resize_token_embeddings(new_rows, mean_resizing=False)
        except TypeError:  # transformers < 4.46 has no mean_resizing (and never did it)
            model.resize_token_embeddings(new_rows)
    emb = model.get_input_embeddings().weight
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        old = emb[:old_rows].float()
        mean, std = old.mean(0), old.std(0)
        noise = torch.randn(len(strings), emb.shape[1], generator=gen)
        emb[ids] = (mean + init_noise * std * noise).to(emb.dtype)
        out = model.get_output_embeddings() if hasattr(model, "get_output_embeddings") else None
        if out is not None and out.weight is not emb and out.weight.shape[0] >= new_rows:
            out.weight[ids] = out.weight[:old_rows].mean(0).to(out.weight.dtype)
    return ids


def advantage_token_ids(tokenizer) -> torch.Tensor:
    """Vocabulary ids of the two advantage-indicator tokens already in ``tokenizer``.

    Args:
        tokenizer: a ``transformers`` tokenizer that went through
            :func:`add_advantage_tokens`.

    Returns:
        a ``LongTensor`` ``[2]``: entry ``I`` is the id of ``ADVANTAGE_TOKENS[I]``
        (``0``: ``<advantage_negative>``, ``1``: ``<advantage_positive>``).

    Raises:
        ValueError: naming the advantage tokens the tokenizer lacks.

    Example:
        >>> advantage_ids = advantage_token_ids(tokenizer)  # doctest: +SKIP
    """
    vocab = tokenizer.get_vocab()
    missing = [t for t in ADVANTAGE_TOKENS if t not in vocab]
    if missing:
        raise ValueError(
            f"Expected the tokenizer to hold the advantage tokens {list(ADVANTAGE_TOKENS)}, "
            f"but it lacks {missing}. Call add_advantage_tokens(model, tokenizer) first."
        )
    return torch.tensor([vocab[t] for t in ADVANTAGE_TOKENS], dtype=torch.long)


def add_advantage_tokens(
    model, tokenizer, *, init_noise: float = 1.0, seed: int = 0
) -> torch.Tensor:
    """Adds the two advantage-indicator tokens and resizes the model's embeddings.

    The new rows are initialised as in :func:`add_exploration_tokens` (input rows: mean of
    the existing rows plus seeded noise, so that the two indicators differ from the start;
    rows of an untied LM head: the mean). Works before or after
    :func:`add_exploration_tokens`; the two sets of tokens are separate vocabulary entries.

    Args:
        model: a ``transformers`` ``PreTrainedModel`` (anything with
            ``resize_token_embeddings`` and ``get_input_embeddings``).
        tokenizer: its ``transformers`` tokenizer.

    Keyword Args:
        init_noise (float): noise scale of the new rows, in units of the per-dimension
            std of the old rows. Defaults to ``1.0``.
        seed (int): seeds the noise. Defaults to ``0``.

    Returns:
        a ``LongTensor`` ``[2]`` of the new token ids, indexed by ``I`` (see
        :func:`advantage_token_ids`).

    Raises:
        ValueError: if the tokenizer already holds an advantage token.

    Example:
        >>> advantage_ids = add_advantage_tokens(model, tokenizer)  # doctest: +SKIP
        >>> tokenizer.convert_ids_to_tokens(advantage_ids.tolist())  # doctest: +SKIP
        ['<advantage_negative>', '<advantage_positive>']
    """
    vocab = tokenizer.get_vocab()
    present = [t for t in ADVANTAGE_TOKENS if t in vocab]
    if present:
        raise ValueError(
            f"The tokenizer already holds the advantage tokens {present}; use "
            "advantage_token_ids(tokenizer) to look them up instead of adding them again."
        )
    return _add_special_tokens(
        model, tokenizer, list(ADVANTAGE_TOKENS), init_noise=init_noise, seed=seed
    )


def _token_ids_for(token: torch.Tensor, token_ids: torch.Tensor, batch: int) -> torch.Tensor:
    token = check_index(token, token_ids.shape[0], what="exploration tokens")
    token = token.reshape(-1) if token.ndim else token.expand(batch)
    if token.shape[0] != batch:
        raise ValueError(
            f"Expected one exploration token per sequence ({batch}), got {token.shape[0]}."
        )
    return token_ids.to(token.device)[token]


def _insert_at(x: torch.Tensor, value: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """Inserts ``value[b]`` at position ``pos[b]`` of row ``b`` of ``x`` ``[B, L, ...]``."""
    b, length = x.shape[:2]
    cols = torch.arange(length + 1, device=x.device).expand(b, -1)
    src = torch.where(cols < pos[:, None], cols, cols - 1).clamp(min=0)
    index = src.reshape(b, length + 1, *([1] * (x.ndim - 2))).expand(b, length + 1, *x.shape[2:])
    out = x.gather(1, index)
    at = (cols == pos[:, None]).reshape(b, length + 1, *([1] * (x.ndim - 2)))
    return torch.where(at, value.unsqueeze(1), out)


def _positions(attention_mask: torch.Tensor | None, b: int, length: int, device) -> torch.Tensor:
    if attention_mask is None:
        return torch.full((b,), length, dtype=torch.long, device=device)
    # just after each row's last real token: the end for left padding, before the pads
    # for right padding
    cols = torch.arange(1, length + 1, device=device)
    return (attention_mask.to(torch.long) * cols).amax(-1)


def append_exploration_token(
    input_ids: torch.Tensor,
    token: torch.Tensor,
    token_ids: torch.Tensor,
    attention_mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Appends each sequence's exploration token to its prompt ids.

    The token goes right after the last real token of each row: at the end with left
    padding (the usual layout for generation), before the padding with right padding.

    Args:
        input_ids (torch.Tensor): prompt ids ``[B, L]``.
        token (torch.Tensor): token indices in ``[0, K)``, ``[B]`` or ``[B, 1]``.
        token_ids (torch.Tensor): vocabulary ids of the ``K`` tokens (from
            :func:`add_exploration_tokens`).
        attention_mask (torch.Tensor, optional): ``[B, L]``; ``None`` means no padding.

    Returns:
        ``(input_ids, attention_mask)``, both ``[B, L + 1]``.

    Examples:
        >>> ids = torch.tensor([[5, 6, 7]])
        >>> append_exploration_token(ids, torch.tensor([1]), torch.tensor([100, 101]))[0]
        tensor([[  5,   6,   7, 101]])
    """
    b, length = input_ids.shape
    new = _token_ids_for(token, token_ids, b).to(input_ids.dtype)
    pos = _positions(attention_mask, b, length, input_ids.device)
    out_ids = _insert_at(input_ids, new, pos)
    mask = torch.ones_like(input_ids) if attention_mask is None else attention_mask
    out_mask = _insert_at(mask, torch.ones_like(new, dtype=mask.dtype), pos)
    return out_ids, out_mask


def append_exploration_embedding(
    model,
    inputs_embeds: torch.Tensor,
    token: torch.Tensor,
    token_ids: torch.Tensor,
    attention_mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Appends each sequence's exploration-token embedding to ``inputs_embeds``.

    For VLAs that build ``inputs_embeds`` themselves (image patches spliced into the
    embedded prompt). The embedding is looked up in ``model.get_input_embeddings()``, so
    the gradient reaches the token's row.

    Args:
        model: the ``transformers`` model that owns the embeddings.
        inputs_embeds (torch.Tensor): ``[B, L, D]``.
        token (torch.Tensor): token indices in ``[0, K)``, ``[B]`` or ``[B, 1]``.
        token_ids (torch.Tensor): vocabulary ids of the ``K`` tokens.
        attention_mask (torch.Tensor, optional): ``[B, L]``; ``None`` means no padding.

    Returns:
        ``(inputs_embeds, attention_mask)``: ``[B, L + 1, D]`` and ``[B, L + 1]``.

    Examples:
        >>> embeds, mask = append_exploration_embedding(  # doctest: +SKIP
        ...     model, model.get_input_embeddings()(ids), torch.tensor([2]), token_ids)
    """
    b, length = inputs_embeds.shape[:2]
    ids = _token_ids_for(token, token_ids, b).to(inputs_embeds.device)
    new = model.get_input_embeddings()(ids).to(inputs_embeds.dtype)
    pos = _positions(attention_mask, b, length, inputs_embeds.device)
    out = _insert_at(inputs_embeds, new, pos)
    mask = (
        torch.ones(b, length, dtype=torch.long, device=inputs_embeds.device)
        if attention_mask is None
        else attention_mask
    )
    out_mask = _insert_at(mask, torch.ones(b, dtype=mask.dtype, device=mask.device), pos)
    return out, out_mask


def _check_indicator(indicator, batch: int, advantage_ids: torch.Tensor) -> torch.Tensor:
    """``indicator`` as int64 ``[batch]`` with values in ``{-1, 0, 1}``, or raises."""
    if tuple(advantage_ids.shape) != (len(ADVANTAGE_TOKENS),):
        raise ValueError(
            f"advantage_ids must hold the {len(ADVANTAGE_TOKENS)} ids of the advantage tokens "
            f"(shape [2], from add_advantage_tokens), got shape {list(advantage_ids.shape)}."
        )
    ind = check_integer(indicator, what="The advantage indicator")
    bad = (ind < -1) | (ind > 1)
    if bad.any():
        raise ValueError(
            "The advantage indicator must be -1 (dropped), 0 (negative) or 1 (positive), "
            f"got the value(s) {ind[bad].unique().tolist()}."
        )
    ind = ind.reshape(-1) if ind.ndim else ind.expand(batch)
    if ind.shape[0] != batch:
        raise ValueError(
            f"Expected one advantage indicator per sequence ({batch}), got {ind.shape[0]} "
            f"(indicator of shape {list(torch.as_tensor(indicator).shape)})."
        )
    return ind


def _indicator_positions(
    attention_mask: torch.Tensor | None, dropped: torch.Tensor, b: int, length: int, device
) -> torch.Tensor:
    # kept rows: right after the last real token. Dropped rows: one more padding column on
    # the batch's padding side, so the layout is kept: right padding (some row ends with a
    # pad) puts it right after the row's last real token, among its padding; left or no
    # padding puts it in front, so every row still ends with its last token
    pos = _positions(attention_mask, b, length, device)
    right = attention_mask is not None and length > 0 and bool((attention_mask[:, -1] == 0).any())
    if right:
        return pos
    return torch.where(dropped.to(device), torch.zeros_like(pos), pos)


def append_advantage_token(
    input_ids: torch.Tensor,
    indicator: torch.Tensor | None,
    advantage_ids: torch.Tensor,
    attention_mask: torch.Tensor | None = None,
    *,
    pad_token_id: int = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Appends each sequence's advantage-indicator token to its prompt ids.

    A row with ``I`` in ``{0, 1}`` gets ``advantage_ids[I]`` right after its last real
    token, as :func:`append_exploration_token` does. A row with ``I = -1`` (indicator
    dropped: indicator dropout in training, or an unconditioned query at deployment) gets
    one ``pad_token_id`` with attention mask ``0`` instead, on the batch's padding side:
    right after its last real token (among its padding) if the batch is right padded
    (some row of ``attention_mask`` ends with a ``0``), else (left padding, or none) in
    front. Every row keeps the length ``L + 1``, the padding layout is kept (a
    left-padded batch still ends with each row's last token, as ``generate`` needs), and
    a dropped row attends to exactly what it would without the indicator. With position ids computed from the mask (``cumsum - 1``, as HF's
    ``generate`` does) its outputs equal those of the prompt without the indicator.

    Append the exploration token first, then the indicator (see the example).

    Args:
        input_ids (torch.Tensor): prompt ids ``[B, L]``.
        indicator (torch.Tensor or None): integer ``[B]`` or ``[B, 1]`` with values in
            ``{-1, 0, 1}``; ``-1`` drops the indicator of that row. ``None`` drops it for
            all rows and returns the inputs unchanged (no column is added).
        advantage_ids (torch.Tensor): the ids of the two advantage tokens ``[2]`` (from
            :func:`add_advantage_tokens`).
        attention_mask (torch.Tensor, optional): ``[B, L]``; ``None`` means no padding.

    Keyword Args:
        pad_token_id (int): the id put in a dropped row's extra column. Defaults to ``0``.

    Returns:
        ``(input_ids, attention_mask)``, both ``[B, L + 1]`` (``[B, L]`` for
        ``indicator=None``; the mask is all ones where ``attention_mask`` is ``None``).

    Raises:
        ValueError: for indicator values outside ``{-1, 0, 1}`` (naming them), or not one
            indicator per sequence.

    Examples:
        >>> ids = torch.tensor([[5, 6, 7], [5, 6, 7]])
        >>> seq, mask = append_exploration_token(ids, torch.tensor([1, 0]), torch.tensor([100, 101]))
        >>> seq, mask = append_advantage_token(seq, torch.tensor([1, -1]), torch.tensor([200, 201]),
        ...                                    mask)
        >>> seq
        tensor([[  5,   6,   7, 101, 201],
                [  0,   5,   6,   7, 100]])
        >>> mask
        tensor([[1, 1, 1, 1, 1],
                [0, 1, 1, 1, 1]])
    """
    b, length = input_ids.shape
    mask = torch.ones_like(input_ids) if attention_mask is None else attention_mask
    if indicator is None:
        return input_ids, mask
    ind = _check_indicator(indicator, b, advantage_ids).to(input_ids.device)
    dropped = ind < 0
    chosen = advantage_ids.to(input_ids.device)[ind.clamp(min=0)].to(input_ids.dtype)
    new = torch.where(dropped, torch.full_like(chosen, pad_token_id), chosen)
    pos = _indicator_positions(attention_mask, dropped, b, length, input_ids.device)
    out_ids = _insert_at(input_ids, new, pos)
    out_mask = _insert_at(mask, (~dropped).to(mask.dtype), pos)
    return out_ids, out_mask


def append_advantage_embedding(
    model,
    inputs_embeds: torch.Tensor,
    indicator: torch.Tensor | None,
    advantage_ids: torch.Tensor,
    attention_mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Appends each sequence's advantage-indicator embedding to ``inputs_embeds``.

    The ``inputs_embeds`` analogue of :func:`append_advantage_token`: a row with ``I`` in
    ``{0, 1}`` gets the embedding of ``advantage_ids[I]`` (looked up in
    ``model.get_input_embeddings()``, so the gradient reaches its row) right after its
    last real token; a dropped row (``I = -1``) gets a zero vector with attention mask
    ``0``, placed as :func:`append_advantage_token` places the pad.

    Args:
        model: the ``transformers`` model that owns the embeddings.
        inputs_embeds (torch.Tensor): ``[B, L, D]``.
        indicator (torch.Tensor or None): integer ``[B]`` or ``[B, 1]`` in ``{-1, 0, 1}``;
            ``None`` drops it for all rows and returns the inputs unchanged.
        advantage_ids (torch.Tensor): the ids of the two advantage tokens ``[2]``.
        attention_mask (torch.Tensor, optional): ``[B, L]``; ``None`` means no padding.

    Returns:
        ``(inputs_embeds, attention_mask)``: ``[B, L + 1, D]`` and ``[B, L + 1]``
        (``[B, L, D]`` and ``[B, L]`` for ``indicator=None``).

    Raises:
        ValueError: as :func:`append_advantage_token`.

    Example:
        >>> embeds, mask = append_exploration_embedding(  # doctest: +SKIP
        ...     model, model.get_input_embeddings()(ids), token, extoken_ids)
        >>> embeds, mask = append_advantage_embedding(  # doctest: +SKIP
        ...     model, embeds, torch.tensor([1]), advantage_ids, mask)
    """
    b, length = inputs_embeds.shape[:2]
    device = inputs_embeds.device
    mask = (
        torch.ones(b, length, dtype=torch.long, device=device)
        if attention_mask is None
        else attention_mask
    )
    if indicator is None:
        return inputs_embeds, mask
    ind = _check_indicator(indicator, b, advantage_ids).to(device)
    dropped = ind < 0
    looked_up = model.get_input_embeddings()(advantage_ids.to(device)[ind.clamp(min=0)])
    new = torch.where(dropped[:, None], torch.zeros_like(looked_up), looked_up)
    pos = _indicator_positions(attention_mask, dropped, b, length, device)
    out = _insert_at(inputs_embeds, new.to(inputs_embeds.dtype), pos)
    out_mask = _insert_at(mask, (~dropped).to(mask.dtype).to(mask.device), pos)
    return out, out_mask
