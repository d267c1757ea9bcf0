"""One RL step's starts and tokens, drawn in the main process before the collection.

:class:`StepPlanner` decides, from ``(seed, step)`` alone, which (task, train init
state) each GRPO group starts from and which exploration token each rollout is
conditioned on; :class:`~torchrl_extoken.transforms.ResetPlan` carries the result to
the envs, in this process or in collector workers. The token selector is therefore
called here, on initial observations rebuilt from the fixed init states, and never in a
worker: ``extoken`` runs on :class:`~torchrl.collectors.MultiSyncCollector` like
``grpo``, and the plan is the same whichever collector runs it.

Token assignment (``GRPOConfig.token_assignment``):

* ``"per_group"``: one token per group, shared by its ``G`` rollouts (the group's mean
  success is that token's reward);
* ``"per_rollout"``: each of the ``G`` rollouts draws its own token from the same
  initial state (the paper's "each rollout conditioned on a uniformly sampled token"),
  so a group spreads over tokens, GRPO's advantage sees token-to-token differences, and
  the selector compares tokens *at the same state*.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from ..validation import allowed_tokens, check_token_mask
from .grpo_config import GRPOConfig

__all__ = ["StepPlanner", "StepDraw", "PLAN_STREAM"]

#: mixed into the step's seed, so the plan's draws are independent of the envs' own
PLAN_STREAM = 0x504C414E


@dataclass
class StepDraw:
    """What :meth:`StepPlanner.draw` decided for one RL step.

    Attributes:
        task (torch.Tensor): int64 ``[B]``, suite-local task id per rollout.
        init (torch.Tensor): int64 ``[B]``, train init-state id per rollout.
        token (torch.Tensor, optional): int64 ``[B]``, token per rollout (``None``:
            plain GRPO).
        log_prob (torch.Tensor, optional): ``[B]``, the token's log-probability under
            the distribution it was drawn from.
        entropy (float, optional): mean entropy (nats) of that distribution over groups.
        observation (TensorDict, optional): ``[groups]``, each group's initial
            observation (what the selector read).
    """

    task: torch.Tensor
    init: torch.Tensor
    token: torch.Tensor | None = None
    log_prob: torch.Tensor | None = None
    entropy: float | None = None
    observation: TensorDict | None = None


class StepPlanner:
    """Draws the (task, init state, token) of every rollout of an RL step.

    Groups are consecutive blocks of ``G`` rollouts (the sub-env order of
    :class:`~torchrl_extoken.envs.LiberoLikeEnv` with ``group_repeats=G``, worker after
    worker). Each group's task and init state are uniform over the run's tasks and its
    first ``train_init_states`` train states, from a generator seeded by ``(seed, step)``
    only; so is every token draw. A selector's tokens are sampled (with that generator,
    not torch's global one) from its tempered, epsilon-mixed distribution at the group's
    initial observation, which the planner rebuilds on an env of its own
    (``config.env.make``, one sub-env per group).

    **Per-task tokens.** With ``token_mask`` (bool ``[num_tasks, K]``, e.g.
    ``book.token_mask()`` of a book fitted with ``K="auto"``), a uniform draw picks only
    among the tokens of the group's task (log-prob ``-log k_t``), and a selector must give
    the tokens its task lacks probability 0 (build it with the same ``token_mask``):
    otherwise :meth:`draw` raises ``ValueError``. Without it every task draws from all
    ``K`` (unchanged behaviour).

    Args:
        config (GRPOConfig): ``suite``, ``tasks``, ``train_init_states``, ``group_size``,
            ``rollouts_per_step``, ``tokens``, ``token_assignment``, ``seed``.

    Keyword Args:
        num_tokens (int, optional): ``K`` (needed with ``config.tokens``).
        selector (TokenSelector, optional): with ``config.tokens="selector"``.
        instruction_key (NestedKey, optional): the instruction entry the selector
            reads, if any (default: none; the recipe's selector reads the task id).
        token_mask (torch.Tensor, optional): bool ``[num_tasks, K]``, the tokens each task
            id has (rows indexed by the suite's task ids).

    Examples:
        >>> cfg = GRPOConfig(rollouts_per_step=8, group_size=4, tokens="uniform",
        ...                  token_assignment="per_rollout", tasks=[0, 1])
        >>> draw = StepPlanner(cfg, num_tokens=3).draw(step=0)
        >>> draw.task.shape, bool((draw.task[:4] == draw.task[0]).all())
        (torch.Size([8]), True)
        >>> draw = StepPlanner(cfg, num_tokens=3).draw(step=0)
        >>> bool(torch.equal(draw.token, StepPlanner(cfg, num_tokens=3).draw(0).token))
        True
        >>> mask = torch.tensor([[True, False, False], [True, True, True]])  # task 0: 1 token
        >>> draw = StepPlanner(cfg, num_tokens=3, token_mask=mask).draw(step=0)
        >>> bool((draw.token[draw.task == 0] == 0).all())
        True
    """

    def __init__(self, config: GRPOConfig, *, num_tokens: int | None = None, selector=None,
                 instruction_key=None, token_mask: torch.Tensor | None = None) -> None:
        self.config = config
        if config.tokens is not None and num_tokens is None:
            raise ValueError(f"tokens={config.tokens!r} needs num_tokens (K) to plan tokens.")
        if config.tokens == "selector" and selector is None:
            raise ValueError("tokens='selector' needs the token selector to plan tokens "
                             "(selector=...).")
        self.num_tokens = None if num_tokens is None else int(num_tokens)
        if token_mask is not None and num_tokens is None:
            raise ValueError("token_mask needs num_tokens (K), the mask's width.")
        self.token_mask = None if token_mask is None else check_token_mask(token_mask,
                                                                            self.num_tokens)
        self.selector = selector
        self.groups = config.groups_per_step
        self.G = int(config.group_size)
        spec = config.env
        self.task_ids = torch.as_tensor(spec.task_ids(config.tasks), dtype=torch.int64)
        self.n_init_states = int(config.train_init_states or spec.n_init_states)
        # one sub-env per group: the initial observations the selector reads (only it)
        self.env = None if config.tokens != "selector" else spec.make(
            self.groups, tasks=config.tasks, split=config.train_split,
            instruction_key=instruction_key,
            n_init_states=config.train_init_states)

        #: skip_solved: (task, init) -> times passed over since it was marked solved
        self.solved: dict[tuple[int, int], int] = {}

    def _draw_starts(self, rng) -> tuple[torch.Tensor, torch.Tensor]:
        """Each group's (task, init state): uniform, or uniform over the unsolved ones."""
        skip = int(getattr(self.config, "skip_solved", 0))
        if not skip:
            task_g = self.task_ids[torch.as_tensor(rng.integers(len(self.task_ids),
                                                                size=self.groups))]
            return task_g, torch.as_tensor(rng.integers(self.n_init_states, size=self.groups))
        picks = []
        while len(picks) < self.groups:
            # RIPT-VLA's rule: a solved state is passed over `skip` times, then re-admitted;
            # every pass-over counts, so the loop ends even when every state is solved
            key = (int(self.task_ids[rng.integers(len(self.task_ids))]),
                   int(rng.integers(self.n_init_states)))
            if key in self.solved and self.solved[key] < skip:
                self.solved[key] += 1
                continue
            self.solved.pop(key, None)
            picks.append(key)
        task_g, init_g = zip(*picks)
        return torch.tensor(task_g, dtype=torch.int64), torch.tensor(init_g, dtype=torch.int64)

    def record(self, task: torch.Tensor, init: torch.Tensor, success: torch.Tensor) -> int:
        """Marks the starts whose rollouts this step all succeeded as solved (``skip_solved``).

        Args:
            task, init (torch.Tensor): int64 ``[n]``, each trajectory's task and init state.
            success (torch.Tensor): ``[n]``, each trajectory's success.

        Returns:
            the number of starts marked solved now.

        Example:
            >>> cfg = GRPOConfig(rollouts_per_step=8, group_size=4, tasks=[0], skip_solved=3)
            >>> p = StepPlanner(cfg)
            >>> p.record(torch.tensor([0, 0, 0, 0]), torch.tensor([5, 5, 7, 7]),
            ...          torch.tensor([1., 1., 1., 0.]))
            1
            >>> p.solved
            {(0, 5): 0}
        """
        keys = torch.stack([task.reshape(-1), init.reshape(-1)], -1).tolist()
        ok = success.reshape(-1).bool().tolist()
        all_ok: dict[tuple[int, int], bool] = {}
        for key, s in zip(map(tuple, keys), ok):
            all_ok[key] = all_ok.get(key, True) and s
        for key, solved in all_ok.items():
            if solved:
                self.solved[key] = 0
            else:
                self.solved.pop(key, None)
        return sum(all_ok.values())

    def state_dict(self) -> dict:
        """The planner's state across steps (``skip_solved``'s marks), for checkpoints."""
        return {"solved": [[t, i, n] for (t, i), n in sorted(self.solved.items())]}

    def load_state_dict(self, state: dict) -> None:
        """Restores :meth:`state_dict`."""
        self.solved = {(int(t), int(i)): int(n) for t, i, n in state.get("solved", [])}

    def _generators(self, step: int):
        seq = np.random.SeedSequence([int(self.config.seed), int(step), PLAN_STREAM])
        rng = np.random.default_rng(seq)
        gen = torch.Generator().manual_seed(int(seq.generate_state(1)[0]))
        return rng, gen

    def draw(self, step: int) -> StepDraw:
        """The plan of RL step ``step`` (a pure function of the seed, the step and the
        selector's weights)."""
        rng, gen = self._generators(step)
        task_g, init_g = self._draw_starts(rng)
        out = StepDraw(task=task_g.repeat_interleave(self.G),
                       init=init_g.repeat_interleave(self.G))
        if self.config.tokens is None:
            return out
        per_rollout = self.config.token_assignment == "per_rollout"
        draws = self.G if per_rollout else 1
        K = self.num_tokens
        allowed = None if self.token_mask is None else allowed_tokens(
            self.token_mask, task_g, what="The planned task ids")
        if self.config.tokens == "uniform" and allowed is None:
            token = torch.randint(K, (self.groups, draws), generator=gen)
            log_prob = torch.full((self.groups, draws), -math.log(K))
            out.entropy = math.log(K)
        elif self.config.tokens == "uniform":
            # uniform among each group's task's own tokens
            count = allowed.sum(-1, keepdim=True).float()
            token = torch.multinomial(allowed.float(), draws, replacement=True, generator=gen)
            log_prob = (-count.log()).expand(self.groups, draws)
            out.entropy = float(count.log().mean())
        else:
            self.env.set_reset_targets(task_g, init_g)
            obs = self.env.reset()
            with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
                dist = self.selector.get_dist(obs.clone())
            probs = dist.probs.reshape(self.groups, -1)
            if probs.shape[-1] != K:
                raise ValueError(f"The selector picks among {probs.shape[-1]} tokens; the plan "
                                 f"needs K={K}.")
            if allowed is not None and bool((probs[~allowed] > 0).any()):
                g = int(torch.nonzero(((probs > 0) & ~allowed).any(-1))[0])
                raise ValueError(
                    f"The selector gives task {int(task_g[g])} tokens it does not have by the "
                    f"token mask (probabilities {probs[g].tolist()}, tokens "
                    f"{torch.nonzero(allowed[g]).flatten().tolist()} allowed): build the "
                    "selector with the same token_mask."
                )
            token = torch.multinomial(probs, draws, replacement=True, generator=gen)
            log_prob = dist.logits.reshape(self.groups, -1).gather(-1, token)
            out.entropy = float(dist.entropy().mean())
            out.observation = obs
        expand = 1 if per_rollout else self.G
        out.token = token.reshape(self.groups, draws).repeat_interleave(expand, -1).reshape(-1)
        out.log_prob = log_prob.reshape(self.groups, draws).repeat_interleave(expand, -1).reshape(-1)
        return out

    def close(self) -> None:
        """Closes the planner's env."""
        if self.env is not None:
            self.env.close(raise_if_closed=False)
