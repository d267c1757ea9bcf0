"""GRPO's training env: the env of one step, its token transforms and worker factories.

The collector side (:mod:`~torchrl_extoken.training.grpo_collection`,
:mod:`~torchrl_extoken.training.ray_collection`) builds on these; nothing here knows which
collector runs the envs.
"""

from __future__ import annotations

import dataclasses
import math

import torch
from torchrl.envs import StepCounter, TransformedEnv

from ..transforms import ExplorationTokenTransform, PlannedResets, ResetPlan, make_chunked_env
from ..validation import PolicyInterface, policy_interface
from .grpo_config import GRPOConfig

__all__ = ["GRPOTrainingEnv", "make_grpo_env", "grpo_env_factories", "GRPOEnvFactory",
           "ENV_STEPS_KEY", "as_policy_interface", "check_token_input", "with_exploration_tokens",
           "max_decisions", "env_transforms"]

ENV_STEPS_KEY = "env_steps"


class GRPOTrainingEnv(TransformedEnv):
    """The training env of a GRPO step: ``set_seed`` also seeds the process's sampling.

    ``TransformedEnv.set_seed`` seeds the base env only; TorchRL does not seed
    transforms, and the policy samples from the global torch generator of whichever
    process runs it. Seeding all three here is what makes a step reproducible in one
    process, inside ``ParallelEnv`` workers and inside ``MultiSyncCollector`` workers
    (whose seeds TorchRL derives per worker from the one given to the collector).

    Examples:
        >>> from torchrl_extoken.envs import LiberoLikeEnv
        >>> env = GRPOTrainingEnv(LiberoLikeEnv("spatial", 2))
        >>> _ = env.set_seed(3)
        >>> a = torch.rand(1); _ = env.set_seed(3)
        >>> bool(a == torch.rand(1))
        True
    """

    def set_seed(self, seed: int | None = None, static_seed: bool = False):
        """Seeds the base env, the exploration-token transforms and torch's generator."""
        out = super().set_seed(seed, static_seed=static_seed)
        if seed is not None:
            torch.manual_seed(int(seed))
            for t in env_transforms(self):
                if isinstance(t, ExplorationTokenTransform):
                    t.set_seed(int(seed))
        return out


def as_policy_interface(policy) -> PolicyInterface:
    """The :class:`~torchrl_extoken.validation.PolicyInterface` of ``policy`` (or ``policy``
    itself when it already is one: worker factories carry the interface, not the weights).

    Example:
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> as_policy_interface(ExTokenActor(instruction="none", chunk_size=4)).chunk_size
        4
    """
    return policy if isinstance(policy, PolicyInterface) else policy_interface(policy)


def make_grpo_env(config: GRPOConfig, policy, *, num_envs: int | None = None,
                  group_id_offset: int = 0, selector=None, plan: ResetPlan | None = None
                  ) -> TransformedEnv:
    """The training env of a GRPO step: train split, groups of G, chunked, with tokens.

    Per-sub-env instruction strings cost about a third of collection time, so the env
    writes none when the actor reads the task id instead (``instruction="task_id"``).

    Args:
        config (GRPOConfig): the run's config.
        policy: the policy, or its :class:`~torchrl_extoken.validation.PolicyInterface`
            (its chunk size, tokens and instruction input are read).

    Keyword Args:
        num_envs (int, optional): sub-envs; default ``config.rollouts_per_step``.
        group_id_offset (int): added to the env's group ids (workers must not collide).
        selector (TokenSelector, optional): draws each group's token at reset with
            ``config.tokens="selector"`` and ``config.token_draw="at_reset"``.
        plan (ResetPlan, optional): with ``config.token_draw="planned"`` and tokens, this
            env's rows of the step's plan (:class:`~torchrl_extoken.transforms.PlannedResets`
            applies them at each collection's reset); default: a fresh plan of its own.

    Returns:
        a :class:`~torchrl.envs.TransformedEnv`.

    Examples:
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> actor = ExTokenActor(instruction="task_id", num_tasks=10, seed=0)
        >>> env = make_grpo_env(GRPOConfig(rollouts_per_step=16), actor)
        >>> env.batch_size, env.base_env.split, env.base_env.instruction_key
        (torch.Size([16]), 'train', None)
    """
    n = config.rollouts_per_step if num_envs is None else int(num_envs)
    iface = as_policy_interface(policy)
    base = config.env.make(
        n, tasks=config.tasks, split=config.train_split, group_repeats=config.group_size,
        group_id_offset=group_id_offset, instruction_key=iface.instruction_key,
        n_init_states=config.train_init_states)
    # counts env steps, not decisions: an episode stops inside its last chunk
    env = make_chunked_env(GRPOTrainingEnv(base, StepCounter(step_count_key=ENV_STEPS_KEY)),
                           iface.chunk_size)
    check_token_input(config, iface)
    if config.plans_every_start:
        plan = ResetPlan(n) if plan is None else plan
        if plan.num_envs != n:
            raise ValueError(f"The reset plan holds {plan.num_envs} rows for an env of {n} "
                             "sub-envs.")
        # plain GRPO on a planned env: the plan forces the starts, and writes no token
        with_token = config.tokens is not None
        env.append_transform(PlannedResets(plan, token_key=iface.token_key if with_token else None,
                                           num_tokens=iface.num_tokens if with_token else None))
        return env
    return with_exploration_tokens(env, config, iface, selector)


def check_token_input(config: GRPOConfig, iface) -> None:
    """Refuses a policy whose token input does not match ``config.tokens``.

    Example:
        >>> check_token_input(GRPOConfig(), policyas_policy_interface(actor))  # doctest: +SKIP
    """
    if config.tokens is not None:
        if not iface.use_token:
            raise ValueError(
                f"tokens={config.tokens!r} needs a token-conditioned actor (use_token=True); "
                "use tokens=None for the plain GRPO baseline."
            )
    elif iface.use_token:
        raise ValueError(
            "The actor reads an exploration token, but tokens=None: set tokens='uniform' "
            "(structured exploration) or train the use_token=False baseline."
        )


def max_decisions(config: GRPOConfig, chunk_size: int) -> int:
    """The most policy decisions one episode of ``config.env`` takes with chunks of ``chunk_size``.

    Example:
        >>> max_decisions(GRPOConfig(), 8)
        14
    """
    return math.ceil(config.env.max_steps / chunk_size)


def with_exploration_tokens(env, config: GRPOConfig, actor, selector=None):
    """``env`` with the exploration-token transform that draws at reset (``token_draw="at_reset"``).

    With ``config.tokens=None`` the env is returned as is.

    Example:
        >>> env = with_exploration_tokens(env, config, actor)  # doctest: +SKIP
    """
    if config.tokens is not None:
        iface = as_policy_interface(actor)
        if config.tokens == "selector" and selector is None:
            raise ValueError("tokens='selector' needs the token selector: pass selector= "
                             "(a TokenSelector).")
        env.append_transform(ExplorationTokenTransform(
            iface.num_tokens, source=config.tokens, assignment=config.token_assignment,
            seed=config.seed, token_key=iface.token_key,
            selector=selector if config.tokens == "selector" else None,
            token_mask=config.token_mask))
    return env


def grpo_env_factories(config: GRPOConfig, actor, *, num_workers: int | None = None,
                       tokens: bool = True, plan: ResetPlan | None = None,
                       own_plans: bool = False) -> list[GRPOEnvFactory]:
    """One picklable env constructor per worker, each holding whole GRPO groups.

    The step's ``groups_per_step`` groups are split evenly over the workers, and every
    worker's group ids get their own offset, so groups never collide. The list feeds
    :class:`~torchrl.collectors.MultiSyncCollector`, :class:`~torchrl.envs.ParallelEnv`
    or TorchRL's distributed collectors (e.g. ``RayCollector``) unchanged.

    Args:
        config (GRPOConfig): the run's config.
        actor: the policy (only its chunk size, token count and instruction input are
            read: the factories carry no weights).

    Keyword Args:
        num_workers (int, optional): default ``config.num_workers``.
        tokens (bool): put the exploration-token transform in the workers' envs
            (``False`` when it goes on the outer env). Defaults to ``True``.
        plan (ResetPlan, optional): the step's plan (``token_draw="planned"``), in
            shared memory: worker ``w`` gets its rows, ``plan.view(w * n, n)``.
        own_plans (bool): without ``plan``, each worker's env keeps a plan of its own,
            which the trainer writes remotely (Ray, whose workers share no memory).
            Defaults to ``False``.

    Returns:
        a list of :class:`GRPOEnvFactory`.

    Examples:
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> actor = ExTokenActor(instruction="task_id", num_tasks=10, seed=0)
        >>> fns = grpo_env_factories(GRPOConfig(rollouts_per_step=32), actor, num_workers=2)
        >>> [fn().batch_size[0] for fn in fns]
        [16, 16]
    """
    W = config.num_workers if num_workers is None else int(num_workers)
    if config.groups_per_step % W:
        raise ValueError(f"{config.groups_per_step} groups per step do not split evenly over "
                         f"{W} workers.")
    n = config.rollouts_per_step // W
    if tokens and config.plans_every_start and plan is None and not own_plans:
        raise ValueError("token_draw='planned' workers need the step's ResetPlan (plan=...), "
                         "in shared memory.")
    return [GRPOEnvFactory(config, actor, n, (w + 1) << 36, tokens=tokens,
                           plan=None if plan is None or not tokens else plan.view(w * n, n))
            for w in range(W)]


class GRPOEnvFactory:
    """A picklable constructor of one worker's training env (see :func:`grpo_env_factories`).

    Args:
        config (GRPOConfig): the run's config.
        actor: the policy (its shape only).
        num_envs (int): sub-envs of this worker (a multiple of the group size).
        offset (int): added to this worker's group ids.

    Keyword Args:
        tokens (bool): include the exploration-token transform. Defaults to ``True``.
        plan (ResetPlan, optional): this worker's rows of the step's plan.

    Example:
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> actor = ExTokenActor(instruction="task_id", num_tasks=10, seed=0)
        >>> GRPOEnvFactory(GRPOConfig(), actor, 8, 0)().batch_size
        torch.Size([8])
    """

    def __init__(self, config, actor, num_envs, offset, tokens=True, plan=None):
        self.config = dataclasses.replace(config, tokens=config.tokens if tokens else None)
        iface = as_policy_interface(actor)
        # the workers need the policy's shape only, never its weights
        self.interface = dataclasses.replace(iface, use_token=iface.use_token and tokens)
        self.num_envs, self.offset = int(num_envs), int(offset)
        self.plan = plan

    def __call__(self):
        return make_grpo_env(self.config, self.interface, num_envs=self.num_envs,
                             group_id_offset=self.offset, plan=self.plan)


def env_transforms(env):
    """Every transform of a (nested) ``TransformedEnv``, outermost first.

    Example:
        >>> [type(t).__name__ for t in env_transforms(env)]  # doctest: +SKIP
    """
    from torchrl.envs.transforms import Compose

    while isinstance(env, TransformedEnv):
        t = env.transform
        yield from (t if isinstance(t, Compose) else [t])
        env = env.base_env
