"""GRPO's collection: the training env, the collector of whole fresh episodes, worker
factories for multi-process and distributed collectors, and per-trajectory summaries."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import ParallelEnv, StepCounter, TransformedEnv

from ..transforms import ExplorationTokenTransform, PlannedResets, ResetPlan, make_chunked_env
from ..validation import PolicyInterface, policy_interface
from .grpo_config import GRPOConfig

__all__ = ["GRPOTrainingEnv", "make_grpo_env", "make_grpo_collector", "grpo_env_factories",
           "GRPOEnvFactory", "trajectory_summary", "ENV_STEPS_KEY"]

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
            for t in _transforms(self):
                if isinstance(t, ExplorationTokenTransform):
                    t.set_seed(int(seed))
        return out


def _interface(policy) -> PolicyInterface:
    return policy if isinstance(policy, PolicyInterface) else policy_interface(policy)


def _planned(config: GRPOConfig) -> bool:
    return config.plans_every_start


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
    iface = _interface(policy)
    base = config.env.make(
        n, tasks=config.tasks, split=config.train_split, group_repeats=config.group_size,
        group_id_offset=group_id_offset, instruction_key=iface.instruction_key,
        n_init_states=config.train_init_states)
    # counts env steps, not decisions: an episode stops inside its last chunk
    env = make_chunked_env(GRPOTrainingEnv(base, StepCounter(step_count_key=ENV_STEPS_KEY)),
                           iface.chunk_size)
    _check_token_input(config, iface)
    if _planned(config):
        plan = ResetPlan(n) if plan is None else plan
        if plan.num_envs != n:
            raise ValueError(f"The reset plan holds {plan.num_envs} rows for an env of {n} "
                             "sub-envs.")
        # plain GRPO on a planned env: the plan forces the starts, and writes no token
        with_token = config.tokens is not None
        env.append_transform(PlannedResets(plan, token_key=iface.token_key if with_token else None,
                                           num_tokens=iface.num_tokens if with_token else None))
        return env
    return _with_tokens(env, config, iface, selector)


def _check_token_input(config: GRPOConfig, iface) -> None:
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


def _max_decisions(config: GRPOConfig, chunk_size: int) -> int:
    return math.ceil(config.env.max_steps / chunk_size)


def make_grpo_collector(config: GRPOConfig, actor, *, selector=None,
                        plan: ResetPlan | None = None):
    """The collector of whole, fresh episodes: ``B`` trajectories per yield.

    ``frames_per_batch`` covers one full episode of every sub-env, and
    ``reset_at_each_iter=True`` starts each yield from fresh resets, dropping the
    episodes that early finishers began meanwhile: the data of a step is all collected
    with the weights of that step.

    Args:
        config (GRPOConfig): ``collector`` picks one process, ``ParallelEnv``,
            ``MultiSyncCollector`` or Ray (:mod:`~torchrl_extoken.training.ray_collection`).
        actor: the policy.

    Keyword Args:
        selector (TokenSelector, optional): the token selector of
            ``config.tokens="selector"`` with ``token_draw="at_reset"``, run on the outer
            env in this process.
        plan (ResetPlan, optional): with ``token_draw="planned"`` and tokens, the step's
            plan, ``rollouts_per_step`` rows (shared memory for worker processes; the
            trainer writes it before each collection). Required then.

    Returns:
        ``(collector, env)``: ``env`` is the env of this process (``None`` for
        ``multisync`` and ``ray``, whose envs live in the workers).

    Examples:
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> actor = ExTokenActor(instruction="task_id", num_tasks=10, seed=0)
        >>> cfg = GRPOConfig(rollouts_per_step=16, collector="single")
        >>> collector, env = make_grpo_collector(cfg, actor)
        >>> collector.trajs_per_batch
        16
        >>> collector.shutdown()
    """
    config.validate()
    B = config.rollouts_per_step
    _check_token_input(config, _interface(actor))
    if _planned(config):
        if plan is None:
            raise ValueError(f"token_draw='planned' with tokens={config.tokens!r} needs the "
                             "step's ResetPlan (plan=...), which the trainer writes.")
        if plan.num_envs != B:
            raise ValueError(f"The reset plan holds {plan.num_envs} rows; the collector runs "
                             f"rollouts_per_step={B} sub-envs.")
    frames = B * _max_decisions(config, _interface(actor).chunk_size)
    common = dict(total_frames=-1, trajs_per_batch=B, traj_format="cat",
                  reset_at_each_iter=True)
    kind = config.resolved_collector
    if kind == "ray":
        from .ray_collection import make_ray_collector

        return make_ray_collector(config, actor, plan=plan,
                                  frames_per_worker=frames // config.num_workers), None
    if kind == "multisync":
        fns = grpo_env_factories(config, actor, plan=plan)
        collector = MultiSyncCollector(
            fns, actor, frames_per_batch=frames, cat_results="stack", **common)
        return collector, None
    if kind == "parallel":
        planned = _planned(config)
        # a planned step is applied in the workers; a draw at reset stays on the outer env,
        # in this process, where the selector lives (docs/GUIDE.md, "GRPO: `train_grpo`")
        fns = grpo_env_factories(config, actor, tokens=planned, plan=plan)
        # use_buffers=False: TorchRL's shared-buffer mode spin-polls, which costs a core
        env = ParallelEnv(len(fns), fns, use_buffers=False)
        env = GRPOTrainingEnv(env)
        if not planned:
            env = _with_tokens(env, config, actor, selector)
    else:
        env = make_grpo_env(config, actor, selector=selector, plan=plan)
    collector = Collector(env, actor, frames_per_batch=frames,
                          auto_register_policy_transforms=False, **common)
    return collector, env


def _with_tokens(env, config, actor, selector=None):
    if config.tokens is not None:
        iface = _interface(actor)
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
    if tokens and _planned(config) and plan is None and not own_plans:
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
        iface = _interface(actor)
        # the workers need the policy's shape only, never its weights
        self.interface = dataclasses.replace(iface, use_token=iface.use_token and tokens)
        self.num_envs, self.offset = int(num_envs), int(offset)
        self.plan = plan

    def __call__(self):
        return make_grpo_env(self.config, self.interface, num_envs=self.num_envs,
                             group_id_offset=self.offset, plan=self.plan)


def trajectory_summary(batch, group_key="group_id") -> dict:
    """Per-trajectory success and length of a ``traj_format="cat"`` batch.

    Args:
        batch: decisions of whole trajectories, delimited by ``("next", "done")``.

    Keyword Args:
        group_key (NestedKey): the group id entry. Defaults to ``"group_id"``.

    Returns:
        a dict of tensors: ``success`` ``[n]`` (float), ``decisions`` ``[n]`` (int),
        ``group`` ``[n]`` (int), ``task`` ``[n]`` (int), ``init`` ``[n]`` when the batch
        has ``"init_id"``, and ``env_steps`` ``[n]`` when the batch counts env steps
        (``("next", "env_steps")``, as :func:`make_grpo_env` writes).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> b = TensorDict({"group_id": torch.tensor([[0], [0], [0]]),
        ...                 "task_id": torch.tensor([[1], [1], [1]]),
        ...                 "next": {"done": torch.tensor([[False], [True], [True]]),
        ...                          "reward": torch.tensor([[0.], [1.], [0.]])}}, [3])
        >>> s = trajectory_summary(b)
        >>> s["success"].tolist(), s["decisions"].tolist()
        ([1.0, 0.0], [2, 1])
    """
    done = batch.get(("next", "done")).reshape(-1)
    reward = batch.get(("next", "reward")).reshape(len(done), -1).sum(-1)
    if torch.isnan(reward).any():
        raise ValueError("NaN reward in the collected batch: the env's reward must be finite "
                         "(the suite's reward is a binary success).")
    ends = torch.nonzero(done).squeeze(-1)
    starts = torch.cat([ends.new_zeros(1), ends[:-1] + 1])
    # a trajectory's return: the running sum at its end minus the one before its start
    total = torch.cat([reward.new_zeros(1), reward.cumsum(0)])
    returns = total[ends + 1] - total[starts]
    out = {
        "success": (returns > 0).float(),
        "decisions": (ends - starts + 1),
        "group": batch.get(group_key).reshape(-1)[starts],
        "task": batch.get("task_id").reshape(-1)[starts],
    }
    init = batch.get("init_id", None)
    if init is not None:
        out["init"] = init.reshape(-1)[starts]
    steps = batch.get(("next", ENV_STEPS_KEY), None)
    if steps is not None:
        out["env_steps"] = steps.reshape(-1)[ends]
    return out


def canonical_order(batch, group_key="group_id", traj_key=("collector", "traj_ids")):
    """The decisions of a collected batch sorted by (group, trajectory), stably.

    ``MultiSyncCollector`` concatenates the workers' trajectories in the order they
    arrive, which varies from run to run; the trajectories themselves do not. The PPO
    minibatches are drawn by position, so without a fixed order two runs with one seed
    would train on different minibatches. Decisions keep their order within a trajectory.

    Args:
        batch (TensorDictBase): a flat ``traj_format="cat"`` batch.

    Keyword Args:
        group_key, traj_key (NestedKey): the group and trajectory id entries.

    Returns:
        the reordered batch.

    Example:
        >>> from tensordict import TensorDict
        >>> b = TensorDict({"group_id": torch.tensor([[1], [1], [0]]),
        ...                 ("collector", "traj_ids"): torch.tensor([5, 5, 2]),
        ...                 "x": torch.tensor([10, 11, 12])}, [3])
        >>> canonical_order(b)["x"].tolist()
        [12, 10, 11]
    """
    traj = batch.get(traj_key).reshape(-1).long()
    group = batch.get(group_key).reshape(-1).long()
    key = (group - group.min()) * (int(traj.max() - traj.min()) + 1) + (traj - traj.min())
    return batch[torch.sort(key, stable=True).indices]


def _step_seed(seed: int, step: int) -> int:
    return int(np.random.SeedSequence([int(seed), int(step)]).generate_state(1)[0])


def _seed_step(collector, config, step):
    # GRPOTrainingEnv.set_seed seeds the env, the token transform and the sampling RNG
    # of the process it lives in; multi-process collectors pass per-worker seeds on
    s = _step_seed(config.seed, step)
    torch.manual_seed(s)
    collector.set_seed(s)


def _transforms(env):
    from torchrl.envs.transforms import Compose

    while isinstance(env, TransformedEnv):
        t = env.transform
        yield from (t if isinstance(t, Compose) else [t])
        env = env.base_env
