"""GRPO's collection: the collector of whole fresh episodes, the step's seeds, and
per-trajectory summaries. The envs it runs come from
:mod:`~torchrl_extoken.training.grpo_envs`."""

from __future__ import annotations

import numpy as np
import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import ParallelEnv

from ..transforms import ResetPlan
from .grpo_config import GRPOConfig
from .grpo_envs import (
    ENV_STEPS_KEY,
    GRPOTrainingEnv,
    as_policy_interface,
    check_token_input,
    grpo_env_factories,
    make_grpo_env,
    max_decisions,
    with_exploration_tokens,
)

__all__ = ["make_grpo_collector", "trajectory_summary", "canonical_order", "step_seed",
           "seed_step"]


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
        actor: the policy the collection runs, on the CPU (the trainers pass
            :func:`~torchrl_extoken.training.device.collecting_policy`'s copy).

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
    iface = as_policy_interface(actor)
    check_token_input(config, iface)
    if config.plans_every_start:
        if plan is None:
            raise ValueError(f"token_draw='planned' with tokens={config.tokens!r} needs the "
                             "step's ResetPlan (plan=...), which the trainer writes.")
        if plan.num_envs != B:
            raise ValueError(f"The reset plan holds {plan.num_envs} rows; the collector runs "
                             f"rollouts_per_step={B} sub-envs.")
    frames = B * max_decisions(config, iface.chunk_size)
    # the envs, the collecting copy of the policy and the batches stay on the CPU; the
    # learner (config.device) hands its weights over with update_policy_weights_()
    common = dict(total_frames=-1, trajs_per_batch=B, traj_format="cat",
                  reset_at_each_iter=True, env_device="cpu", policy_device="cpu",
                  storing_device="cpu")
    kind = config.resolved_collector
    if kind == "ray":
        from .ray_collection import make_ray_collector

        return make_ray_collector(config, actor, plan=plan,
                                  frames_per_worker=frames // config.num_workers), None
    if kind == "multisync":
        fns = grpo_env_factories(config, actor, plan=plan)
        # A policy that reads a language instruction gets it as a string (NonTensorData).
        # TorchRL's shared buffers put that string in a multiprocessing Array, which the
        # worker cannot then send through its queue ("SynchronizedString objects should
        # only be shared between processes through inheritance"): the send fails in a
        # feeder thread and the trainer waits forever. Without buffers the batches are
        # pickled whole, strings included; the tensor-only case keeps its buffers.
        strings = iface.instruction_key is not None
        collector = MultiSyncCollector(
            fns, actor, frames_per_batch=frames, cat_results="stack",
            use_buffers=False if strings else None, **common)
        return collector, None
    if kind == "parallel":
        planned = config.plans_every_start
        # a planned step is applied in the workers; a draw at reset stays on the outer env,
        # in this process, where the selector lives (docs/GUIDE.md, "GRPO: `train_grpo`")
        fns = grpo_env_factories(config, actor, tokens=planned, plan=plan)
        # use_buffers=False: TorchRL's shared-buffer mode spin-polls, which costs a core
        env = ParallelEnv(len(fns), fns, use_buffers=False)
        env = GRPOTrainingEnv(env)
        if not planned:
            env = with_exploration_tokens(env, config, actor, selector)
    else:
        env = make_grpo_env(config, actor, selector=selector, plan=plan)
    collector = Collector(env, actor, frames_per_batch=frames,
                          auto_register_policy_transforms=False, **common)
    return collector, env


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


def step_seed(seed: int, step: int) -> int:
    """The seed of RL step ``step`` of a run seeded ``seed`` (a ``SeedSequence`` draw).

    Example:
        >>> step_seed(0, 1) == step_seed(0, 1) != step_seed(0, 2)
        True
    """
    return int(np.random.SeedSequence([int(seed), int(step)]).generate_state(1)[0])


def seed_step(collector, config: GRPOConfig, step: int) -> None:
    """Seeds this process's torch generator and ``collector`` for RL step ``step``.

    Example:
        >>> seed_step(collector, config, 0)  # doctest: +SKIP
    """
    # GRPOTrainingEnv.set_seed seeds the env, the token transform and the sampling RNG
    # of the process it lives in; multi-process collectors pass per-worker seeds on
    s = step_seed(config.seed, step)
    torch.manual_seed(s)
    collector.set_seed(s)
