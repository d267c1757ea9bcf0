"""ExplorationTokenTransform: one exploration token per episode, drawn at reset.

This is ExToken's structured exploration: every rollout is conditioned on a discrete
behaviour token that is chosen when the episode starts and held fixed until it ends.
"""

from __future__ import annotations

import math
from collections import OrderedDict

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform

from ..validation import (
    MissingKeyError,
    allowed_tokens,
    check_index,
    check_int,
    check_one_of,
    check_token_mask,
    num_tokens_of,
)

__all__ = ["ExplorationTokenTransform", "TOKEN_SOURCES", "TOKEN_ASSIGNMENTS"]

TOKEN_SOURCES = ("uniform", "fixed", "selector")
TOKEN_ASSIGNMENTS = ("per_rollout", "per_group")


def token_observation_spec(observation_spec: Composite, num_tokens: int, token_key: NestedKey,
                           log_prob_key: NestedKey) -> Composite:
    """Adds the episode's token (``int64 [..., 1]`` in ``[0, K)``) and its log-prob
    (``float32 [..., 1]``) to an observation spec, in place; returns it."""
    shape = (*observation_spec.shape, 1)
    device = observation_spec.device
    observation_spec[token_key] = Categorical(num_tokens, shape=shape, dtype=torch.int64,
                                              device=device)
    observation_spec[log_prob_key] = Unbounded(shape=shape, dtype=torch.float32, device=device)
    return observation_spec


def carry_token(tensordict: TensorDictBase, next_tensordict: TensorDictBase, keys) -> None:
    """Copies the episode's token entries from a step's input to its output (they are
    constant within an episode); a missing one means the env was not reset through the
    token's transform."""
    for key in keys:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(
                f"{key!r} is missing from the step input: reset the env through this "
                "transform before stepping it."
            )
        next_tensordict.set(key, value)


class ExplorationTokenTransform(Transform):
    """Writes an exploration token at reset and holds it for the whole episode.

    At every reset, each sub-env that is reset receives a token in ``[0, K)`` under
    ``token_key`` (``int64 [..., 1]``) and its log-probability under ``log_prob_key``.
    Steps copy both forward, so the token is constant within an episode. Partial resets
    only touch the reset sub-envs.

    **Sources.**

    * ``"uniform"``: a token drawn uniformly from ``0..K-1`` (ExToken's RL exploration);
      log-prob ``-log K``. With ``token_mask``, uniformly among the tokens its task has
      (log-prob ``-log k_t``).
    * ``"fixed"``: always ``fixed_token`` (evaluation of one behaviour mode); log-prob 0.
    * ``"selector"``: a token-selector actor is called on the reset observation. The
      interface: a :class:`~tensordict.nn.TensorDictModuleBase` that reads the reset
      tensordict (batch ``[n]``, observation keys as the env writes them) and writes
      ``token_key`` (``[n]`` or ``[n, 1]``) and ``log_prob_key`` (the same shape). A
      ``ProbabilisticActor`` over a ``Categorical`` with ``return_log_prob=True`` fits.
      Put this transform on the outer env, in the main process: it sees the initial
      observation and needs no weight sync with workers.

    **Assignment.**

    * ``"per_rollout"``: each rollout draws its own token, so a GRPO group mixes tokens.
    * ``"per_group"``: rollouts sharing a ``group_key`` value share one token, so a
      group's mean success is that token's reward. Members may reset at different times:
      the first member to start draws, the later ones reuse (a bounded memory of the
      last ``group_memory`` groups is kept).

    **Per-task tokens.** A book fitted with ``K="auto"`` (or one where a fallback left a
    task fewer clusters) gives task ``t`` only ``k_t <= K`` tokens. Pass
    ``token_mask=book.token_mask()`` (bool ``[num_tasks, K]``): each reset sub-env's task
    id is read from ``task_key``, a uniform draw picks only among its task's tokens, and
    a fixed or selector token that the task does not have raises ``ValueError``. Without
    a mask every task draws from all ``K`` (unchanged behaviour).

    Transforms are not seeded by ``env.set_seed`` in TorchRL, so this one owns a
    generator: pass ``seed`` or call :meth:`set_seed`. Same seed, same tokens.

    Args:
        num_tokens: K, the number of exploration tokens: an ``int``, or a
            :class:`~torchrl_extoken.tokens.TokenBook` (its ``K`` is read).

    Keyword Args:
        source: ``"uniform"``, ``"fixed"`` or ``"selector"``.
        assignment: ``"per_rollout"`` or ``"per_group"``.
        fixed_token: the token for ``source="fixed"``.
        selector: the token-selector module for ``source="selector"``.
        seed: seed of the token generator. Defaults to 0.
        token_key: where the token is written. Defaults to ``"exploration_token"``.
        log_prob_key: where its log-prob is written. Defaults to
            ``"exploration_token_log_prob"``.
        group_key: the group id entry used by ``"per_group"``. Defaults to ``"group_id"``.
        group_memory: how many recent groups ``"per_group"`` remembers.
        token_mask: bool ``[num_tasks, K]``, the tokens each task id has (e.g.
            ``book.token_mask()``); ``None`` (default): every task has all ``K``.
        task_key: the task id entry of the reset observation, read with
            ``token_mask``. Defaults to ``"task_id"``.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_extoken.envs import LiberoLikeEnv
        >>> env = TransformedEnv(
        ...     LiberoLikeEnv("spatial", num_envs=4, group_repeats=2),
        ...     ExplorationTokenTransform(6, assignment="per_group", seed=0),
        ... )
        >>> td = env.reset()
        >>> tok = td["exploration_token"].squeeze(-1)
        >>> bool(tok[0] == tok[1]) and bool(tok[2] == tok[3])
        True
        >>> td = env.rollout(3)
        >>> bool((td["exploration_token"] == td["exploration_token"][:, :1]).all())
        True
        >>> from tensordict import TensorDict
        >>> mask = torch.tensor([[True, True, False], [True, True, True]])  # task 0: 2 tokens
        >>> t = ExplorationTokenTransform(3, token_mask=mask, seed=0)
        >>> td = t(TensorDict({"task_id": torch.zeros(100, 1, dtype=torch.long)}, [100]))
        >>> sorted(td["exploration_token"].unique().tolist())
        [0, 1]
    """

    def __init__(
        self,
        num_tokens: int,
        *,
        source: str = "uniform",
        assignment: str = "per_rollout",
        fixed_token: int | None = None,
        selector: TensorDictModuleBase | None = None,
        seed: int | None = 0,
        token_key: NestedKey = "exploration_token",
        log_prob_key: NestedKey = "exploration_token_log_prob",
        group_key: NestedKey = "group_id",
        group_memory: int = 65536,
        token_mask: torch.Tensor | None = None,
        task_key: NestedKey = "task_id",
    ):
        if not any(hasattr(num_tokens, attr) for attr in ("K", "num_tokens")):
            check_int("num_tokens", num_tokens, strict=True)
        num_tokens = check_int("num_tokens", num_tokens_of(num_tokens))
        check_int("group_memory", group_memory, strict=True)
        if seed is not None:
            check_int("seed", seed, None, strict=True)
        check_one_of("token source", source, TOKEN_SOURCES)
        check_one_of("assignment", assignment, TOKEN_ASSIGNMENTS)
        if source == "fixed":
            if fixed_token is None:
                raise ValueError(f"source='fixed' needs a fixed_token in [0, {num_tokens}), got None.")
            if not isinstance(fixed_token, torch.Tensor):
                check_int("fixed_token", fixed_token, None, strict=True)
            check_index(fixed_token, num_tokens, what="fixed_token", hint=" for source='fixed'")
        if source == "selector" and selector is None:
            raise ValueError("source='selector' needs a selector module (got selector=None).")
        super().__init__(in_keys=[], out_keys=[token_key, log_prob_key])
        self.num_tokens = int(num_tokens)
        self.source = source
        self.assignment = assignment
        self.fixed_token = None if fixed_token is None else int(fixed_token)
        self.selector = selector
        self.token_key = token_key
        self.log_prob_key = log_prob_key
        self.group_key = group_key
        self.group_memory = int(group_memory)
        self.token_mask = None if token_mask is None else check_token_mask(token_mask, num_tokens)
        self.task_key = task_key
        self._generator = torch.Generator()
        self.set_seed(0 if seed is None else seed)

    # ------------------------------------------------------------------ state
    def set_seed(self, seed: int) -> None:
        """Reseeds the token generator and forgets remembered groups and tokens."""
        self._generator.manual_seed(int(seed))
        self._groups: OrderedDict[int, tuple[int, float]] = OrderedDict()
        self._tokens: torch.Tensor | None = None
        self._log_probs: torch.Tensor | None = None

    def check_num_tokens(self, source) -> None:
        """Raises if ``source`` (an int, a TokenBook or a policy) declares another ``K``.

        Example:
            >>> ExplorationTokenTransform(6).check_num_tokens(4)
            Traceback (most recent call last):
            ...
            ValueError: The token source has K=4 exploration tokens but this transform draws from K=6.
        """
        k = num_tokens_of(source)
        if k != self.num_tokens:
            raise ValueError(
                f"The token source has K={k} exploration tokens but this transform draws "
                f"from K={self.num_tokens}."
            )

    def set_fixed_token(self, token: int) -> None:
        """Switches to ``source="fixed"`` with ``token`` (e.g. to evaluate one mode)."""
        check_index(token, self.num_tokens, what="token")
        self.source, self.fixed_token = "fixed", int(token)

    # ------------------------------------------------------------------ drawing
    def _allowed(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``(bool [n, K] tokens of each row's task, task ids [n])``, ``None`` without a mask."""
        if self.token_mask is None:
            return None
        task = td.get(self.task_key, None)
        if task is None:
            raise MissingKeyError(
                f"token_mask needs each reset sub-env's task id at {self.task_key!r}; the reset "
                f"observation has {sorted(map(str, td.keys(True, True)))}."
            )
        task = task.reshape(td.batch_size[0]).cpu()
        return allowed_tokens(self.token_mask, task, what=f"The task ids at {self.task_key!r}"), task

    @staticmethod
    def _check_allowed(tokens: torch.Tensor, allowed, what: str) -> None:
        if allowed is None:
            return
        rows, task = allowed
        bad = ~rows.gather(-1, tokens.reshape(-1, 1)).squeeze(-1)
        if bad.any():
            i = int(torch.nonzero(bad)[0])
            raise ValueError(
                f"{what} {int(tokens[i])} does not exist for task {int(task[i])}, which has the "
                f"tokens {torch.nonzero(rows[i]).flatten().tolist()} (token_mask)."
            )

    def _draw(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Tokens and log-probs ``[n]`` for a flat batch of reset observations."""
        n = td.batch_size[0]
        allowed = self._allowed(td)
        if self.source == "uniform":
            if allowed is None:
                tokens = torch.randint(self.num_tokens, (n,), generator=self._generator)
                return tokens, torch.full((n,), -math.log(self.num_tokens))
            # uniform among each task's own tokens
            rows = allowed[0].float()
            tokens = torch.multinomial(rows, 1, generator=self._generator).reshape(n)
            return tokens, -rows.sum(-1).log()
        if self.source == "fixed":
            tokens = torch.full((n,), self.fixed_token)
            self._check_allowed(tokens, allowed, "The fixed token")
            return tokens, torch.zeros(n)
        out = self.selector(td.clone(False))
        if self.token_key not in out.keys(True) or self.log_prob_key not in out.keys(True):
            raise KeyError(
                f"The selector must write {self.token_key!r} and {self.log_prob_key!r}; "
                f"it wrote {sorted(map(str, out.keys(True, True)))}."
            )
        tokens = check_index(out.get(self.token_key).reshape(n), self.num_tokens,
                             what=f"The selector's tokens at {self.token_key!r}")
        self._check_allowed(tokens, allowed, "The selector's tokens")
        log_probs = out.get(self.log_prob_key).reshape(n).to(torch.float32)
        return tokens.detach(), log_probs.detach()

    def _assign(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        if self.assignment == "per_rollout":
            return self._draw(td)
        if self.group_key not in td.keys(True):
            raise KeyError(
                f"assignment='per_group' needs the group id {self.group_key!r} in the reset "
                "observation (e.g. LiberoLikeEnv(group_repeats=G)); it is missing."
            )
        groups = td.get(self.group_key).reshape(-1).tolist()
        tokens = torch.empty(len(groups), dtype=torch.int64)
        log_probs = torch.empty(len(groups))
        new = [i for i, g in enumerate(groups) if g not in self._groups]
        # one draw per new group, from its first member's observation
        first = {}
        for i in new:
            first.setdefault(groups[i], i)
        if first:
            rows = torch.tensor(list(first.values()))
            drawn_t, drawn_lp = self._draw(td[rows])
            for g, t, lp in zip(first, drawn_t.tolist(), drawn_lp.tolist()):
                self._groups[g] = (t, lp)
                if len(self._groups) > self.group_memory:
                    self._groups.popitem(last=False)
        for i, g in enumerate(groups):
            tokens[i], log_probs[i] = self._groups[g]
        return tokens, log_probs

    # ------------------------------------------------------------------ transform API
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        batch = tensordict_reset.batch_size
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        fresh = self._tokens is None or self._tokens.shape != batch
        if fresh:
            self._tokens = torch.zeros(batch, dtype=torch.int64)
            self._log_probs = torch.zeros(batch)
        if reset is None or fresh:
            mask = torch.ones(batch, dtype=torch.bool)
        else:
            mask = reset.reshape(*batch, -1).any(-1).cpu()
        if mask.any():
            flat = tensordict_reset.cpu()[mask] if mask.ndim else tensordict_reset.cpu()
            tokens, log_probs = self._assign(flat.reshape(-1))
            self._tokens = self._tokens.clone()
            self._log_probs = self._log_probs.clone()
            self._tokens[mask] = tokens
            self._log_probs[mask] = log_probs
        device = tensordict_reset.device
        tensordict_reset.set(self.token_key, self._tokens.unsqueeze(-1).to(device))
        tensordict_reset.set(self.log_prob_key, self._log_probs.unsqueeze(-1).to(device))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase):
        carry_token(tensordict, next_tensordict, (self.token_key, self.log_prob_key))
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        return token_observation_spec(observation_spec, self.num_tokens, self.token_key,
                                      self.log_prob_key)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Assigns tokens to a batch of initial observations, outside an env.

        Example:
            >>> from tensordict import TensorDict
            >>> t = ExplorationTokenTransform(4, source="fixed", fixed_token=2)
            >>> td = t(TensorDict({}, batch_size=[3]))
            >>> td["exploration_token"].squeeze(-1).tolist()
            [2, 2, 2]
        """
        flat = tensordict.reshape(-1)
        tokens, log_probs = self._assign(flat)
        shape = (*tensordict.batch_size, 1)
        tensordict.set(self.token_key, tokens.reshape(shape))
        tensordict.set(self.log_prob_key, log_probs.reshape(shape))
        return tensordict

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(num_tokens={self.num_tokens}, source={self.source!r}, "
            f"assignment={self.assignment!r})"
        )

