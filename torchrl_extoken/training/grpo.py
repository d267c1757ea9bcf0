"""``train_grpo``: GRPO fine-tuning of a chunk policy on the embedded suite.

One RL step is synchronous and on-policy, the way TorchRL's ``vla_grpo`` recipe and
SimpleVLA-RL run it:

1. **collect** ``B = groups x G`` whole episodes from the *train* init states with the
   current weights: a TorchRL :class:`~torchrl.collectors.Collector` (or
   :class:`~torchrl.collectors.MultiSyncCollector`) with ``trajs_per_batch=B`` and
   ``reset_at_each_iter=True``, so every step starts fresh episodes and no decision comes
   from older weights;
2. **advantage**: the batch goes into a buffer whose ``MCAdvantage`` transform writes
   ``(R - mean) / std`` per group and drops all-fail / all-success groups;
3. **update**: ``epochs`` passes of ``ClipPPOLoss`` (no critic, clip ``(0.2, 0.28)``)
   over the kept decisions, in minibatches, with gradient-norm clipping and an optional
   KL to the warm-up policy;
4. every ``eval_every`` steps, **evaluate** greedily on the disjoint *eval* init states.

Every step is a pure function of the weights, the optimiser state, ``seed`` and the
step index: the env, the token transform and torch's generator are reseeded from
``(seed, step)`` at the start of each step. That is what makes a resumed run continue
exactly like an uninterrupted one.

With ``tokens=None`` this is the plain GRPO baseline; with ``tokens="uniform"`` each
rollout is conditioned on an exploration token held fixed for its episode (ExToken's
structured exploration), through :class:`~torchrl_extoken.transforms.ExplorationTokenTransform`
slotted in unchanged.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import ParallelEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm.auto import tqdm

from ..checkpoint import load_checkpoint, save_checkpoint
from ..envs import LiberoLikeEnv, get_suite
from ..evaluation.rollout import evaluate
from ..objectives.grpo import ReferenceKL, make_grpo_buffer, make_grpo_loss
from ..transforms import ExplorationTokenTransform, make_chunked_env
from ..utils import atomic_write_json
from ..validation import PolicyInterface, policy_interface

__all__ = ["GRPOConfig", "GRPOResult", "train_grpo", "make_grpo_env", "make_grpo_collector",
           "GRPOTrainingEnv",
           "grpo_env_factories", "GRPOEnvFactory", "trajectory_summary", "COLLECTORS"]

COLLECTORS = ("single", "parallel", "multisync")
ENV_STEPS_KEY = "env_steps"


@dataclass
class GRPOConfig:
    """Every setting of a GRPO run (CleanRL style: one flat dataclass, documented fields).

    The defaults are the small setting that learns visibly in minutes on 2 CPU cores;
    :meth:`paper` gives the peers' scale (B = 512, 100 steps).

    Example:
        >>> cfg = GRPOConfig(rollouts_per_step=64, group_size=8)
        >>> cfg.groups_per_step
        8
        >>> GRPOConfig.paper().rollouts_per_step
        512
    """

    suite: str = "spatial"
    """suite of the embedded benchmark: spatial, object, goal or long"""
    tasks: list[int] | None = None
    """task ids to train and evaluate on (default: every task of the suite)"""
    train_init_states: int | None = None
    """train on the first n train init states of each task (default: all 50)"""
    group_size: int = 8
    """G, rollouts per initial state (the peers' 8)"""
    rollouts_per_step: int = 128
    """B, trajectories per RL step; a multiple of group_size"""
    steps: int = 40
    """RL steps"""
    temperature: float = 1.0
    """sampling temperature of the rollouts (also in the loss: the ratio starts at 1)"""
    log_prob_level: str = "element"
    """"element": one PPO ratio per action token (SimpleVLA-RL); "chunk": one per decision"""
    lr: float = 1e-4
    """policy learning rate (Adam)"""
    anneal_lr: bool = False
    """decay the learning rate linearly to 0 at the last step (CleanRL's anneal_lr)"""
    epochs: int = 4
    """PPO passes over each step's kept decisions"""
    minibatch_size: int = 256
    """decisions per gradient step"""
    clip_epsilon: tuple[float, float] = (0.2, 0.28)
    """asymmetric ratio clip (low, high)"""
    max_grad_norm: float | None = 1.0
    """gradient-norm clip (None: off)"""
    entropy_coef: float = 0.0
    """entropy bonus weight (the peers use none)"""
    kl_coef: float = 0.0
    """weight of KL(pi || warm-up policy) (the peers use none)"""
    keep_return_bounds: tuple[float, float] | None = (0.1, 0.9)
    """dynamic sampling: keep groups whose mean success is inside (low, high)"""
    tokens: str | None = None
    """None: plain GRPO; "uniform": a uniform exploration token per rollout"""
    token_assignment: str = "per_group"
    """per_group: one token per GRPO group; per_rollout: one per rollout"""
    eval_every: int = 10
    """RL steps between greedy evaluations on the eval init states (0: only at the end)"""
    eval_init_states: int = 10
    """eval init states per task (from the eval split, disjoint from train)"""
    eval_decoding: str = "mean"
    """greedy decoding of the bin head at evaluation: mean (expected bin) or argmax"""
    collector: str = "multisync"
    """multisync: MultiSyncCollector(num_workers), the fastest on 2 cores; single: one
    batched env in this process; parallel: ParallelEnv(num_workers)"""
    num_workers: int = 2
    """worker processes for the parallel and multisync collectors"""
    seed: int = 0
    """seeds the init states, the tokens and the action sampling of every step"""
    out: str | None = None
    """directory for the CSV log, checkpoints and the result JSON (None: none)"""
    checkpoint_every: int = 10
    """RL steps between checkpoints (needs out)"""
    resume: bool = True
    """continue from out/checkpoint.pt when it exists"""
    logger: str = "csv"
    """csv or tensorboard (needs out)"""
    progress: bool = True
    """tqdm bar with success in its postfix"""
    metrics: list[str] = field(default_factory=list)
    """reserved for extra metric names written by callers"""

    @classmethod
    def paper(cls, **overrides) -> GRPOConfig:
        """The peers' scale: 64 initial states x 8 = 512 rollouts per step, 100 steps."""
        return cls(**{"rollouts_per_step": 512, "steps": 100, **overrides})

    @property
    def groups_per_step(self) -> int:
        """Initial states per step, ``rollouts_per_step // group_size``."""
        return self.rollouts_per_step // self.group_size

    def validate(self) -> GRPOConfig:
        """Raises a ``ValueError`` naming the first bad setting; returns ``self``."""
        if int(self.group_size) < 2:
            raise ValueError(f"group_size (G) must be >= 2, got {self.group_size}.")
        if self.rollouts_per_step < 1 or self.rollouts_per_step % self.group_size:
            raise ValueError(
                f"rollouts_per_step (B) must be a positive multiple of group_size "
                f"(G={self.group_size}): B = groups x G, got {self.rollouts_per_step}."
            )
        for name in ("steps", "epochs", "minibatch_size", "eval_init_states", "num_workers"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}.")
        if self.train_init_states is not None and not 1 <= self.train_init_states <= 50:
            raise ValueError(f"train_init_states must be in [1, 50] (the train split holds 50 "
                             f"per task) or None, got {self.train_init_states}.")
        if self.temperature <= 0:
            raise ValueError(f"temperature must be > 0, got {self.temperature}.")
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got {self.lr}.")
        choices = {"log_prob_level": ("element", "chunk"), "tokens": (None, "uniform"),
                   "token_assignment": ("per_group", "per_rollout"),
                   "eval_decoding": ("argmax", "mean"), "collector": COLLECTORS,
                   "logger": ("csv", "tensorboard")}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {list(allowed)}, got "
                                 f"{getattr(self, name)!r}.")
        if self.collector != "single" and self.groups_per_step % self.num_workers:
            raise ValueError(
                f"collector={self.collector!r} splits the {self.groups_per_step} groups of a "
                f"step over num_workers={self.num_workers} workers: make groups_per_step a "
                "multiple of num_workers."
            )
        suite = get_suite(self.suite)  # raises on an unknown suite
        if self.tasks is not None:
            if len(self.tasks) == 0:
                raise ValueError(
                    f"tasks is empty: no train init states to sample. Give task ids of suite "
                    f"{self.suite!r} (0..{len(suite.tasks) - 1}) or None for all of them.")
            for t in self.tasks:
                suite.resolve_task(t)
        return self


@dataclass
class GRPOResult:
    """What :func:`train_grpo` returns.

    Attributes:
        history (list of dict): one row of metrics per RL step (the CSV log's rows).
        evals (list of dict): ``{"step", "interactions", "success", "per_task"}`` per
            evaluation, the first one before any update.
        config (GRPOConfig): the config that ran.
        wall_time (dict): seconds per phase: ``collect``, ``update``, ``eval``.
    """

    history: list[dict]
    evals: list[dict]
    config: GRPOConfig
    wall_time: dict

    def to_dict(self) -> dict:
        """A JSON-ready dict."""
        return {"config": dataclasses.asdict(self.config), "history": self.history,
                "evals": self.evals, "wall_time": self.wall_time}


# ---------------------------------------------------------------------------- factories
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


def make_grpo_env(config: GRPOConfig, policy, *, num_envs: int | None = None,
                  group_id_offset: int = 0) -> TransformedEnv:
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
    base = LiberoLikeEnv(
        config.suite, num_envs=n, tasks=config.tasks, split="train",
        group_repeats=config.group_size, group_id_offset=group_id_offset,
        instruction_key=iface.instruction_key,
        **({} if config.train_init_states is None
           else {"n_init_states": config.train_init_states}),
    )
    # counts env steps, not decisions: an episode stops inside its last chunk
    env = make_chunked_env(GRPOTrainingEnv(base, StepCounter(step_count_key=ENV_STEPS_KEY)),
                           iface.chunk_size)
    if config.tokens is not None:
        if not iface.use_token:
            raise ValueError(
                f"tokens={config.tokens!r} needs a token-conditioned actor (use_token=True); "
                "use tokens=None for the plain GRPO baseline."
            )
        env.append_transform(ExplorationTokenTransform(
            iface.num_tokens, source=config.tokens, assignment=config.token_assignment,
            seed=config.seed, token_key=iface.token_key))
    elif iface.use_token:
        raise ValueError(
            "The actor reads an exploration token, but tokens=None: set tokens='uniform' "
            "(structured exploration) or train the use_token=False baseline."
        )
    return env


def _max_decisions(config: GRPOConfig, chunk_size: int) -> int:
    return math.ceil(get_suite(config.suite).max_steps / chunk_size)


def make_grpo_collector(config: GRPOConfig, actor):
    """The collector of whole, fresh episodes: ``B`` trajectories per yield.

    ``frames_per_batch`` covers one full episode of every sub-env, and
    ``reset_at_each_iter=True`` starts each yield from fresh resets, dropping the
    episodes that early finishers began meanwhile: the data of a step is all collected
    with the weights of that step.

    Args:
        config (GRPOConfig): ``collector`` picks one process, ``ParallelEnv`` or
            ``MultiSyncCollector``.
        actor: the policy.

    Returns:
        ``(collector, env)``: ``env`` is the env of this process (``None`` for
        ``multisync``, whose envs live in the workers).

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
    frames = B * _max_decisions(config, _interface(actor).chunk_size)
    common = dict(total_frames=-1, trajs_per_batch=B, traj_format="cat",
                  reset_at_each_iter=True)
    if config.collector == "multisync":
        fns = grpo_env_factories(config, actor)
        collector = MultiSyncCollector(
            fns, actor, frames_per_batch=frames, cat_results="stack", **common)
        return collector, None
    if config.collector == "parallel":
        # the token transform stays on the outer env, in this process (see the README)
        fns = grpo_env_factories(config, actor, tokens=False)
        # use_buffers=False: TorchRL's shared-buffer mode spin-polls, which costs a core
        env = ParallelEnv(len(fns), fns, use_buffers=False)
        env = GRPOTrainingEnv(env)
        env = _with_tokens(env, config, actor)
    else:
        env = make_grpo_env(config, actor)
    collector = Collector(env, actor, frames_per_batch=frames,
                          auto_register_policy_transforms=False, **common)
    return collector, env


def _with_tokens(env, config, actor):
    if config.tokens is not None:
        iface = _interface(actor)
        env.append_transform(ExplorationTokenTransform(
            iface.num_tokens, source=config.tokens, assignment=config.token_assignment,
            seed=config.seed, token_key=iface.token_key))
    return env


def grpo_env_factories(config: GRPOConfig, actor, *, num_workers: int | None = None,
                       tokens: bool = True) -> list[GRPOEnvFactory]:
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
    return [GRPOEnvFactory(config, actor, n, (w + 1) << 36, tokens=tokens) for w in range(W)]


class GRPOEnvFactory:
    """A picklable constructor of one worker's training env (see :func:`grpo_env_factories`).

    Args:
        config (GRPOConfig): the run's config.
        actor: the policy (its shape only).
        num_envs (int): sub-envs of this worker (a multiple of the group size).
        offset (int): added to this worker's group ids.

    Keyword Args:
        tokens (bool): include the exploration-token transform. Defaults to ``True``.

    Example:
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> actor = ExTokenActor(instruction="task_id", num_tasks=10, seed=0)
        >>> GRPOEnvFactory(GRPOConfig(), actor, 8, 0)().batch_size
        torch.Size([8])
    """

    def __init__(self, config, actor, num_envs, offset, tokens=True):
        self.config = dataclasses.replace(config, tokens=config.tokens if tokens else None)
        iface = _interface(actor)
        # the workers need the policy's shape only, never its weights
        self.interface = dataclasses.replace(iface, use_token=iface.use_token and tokens)
        self.num_envs, self.offset = int(num_envs), int(offset)

    def __call__(self):
        return make_grpo_env(self.config, self.interface, num_envs=self.num_envs,
                             group_id_offset=self.offset)


# ---------------------------------------------------------------------------- metrics
def trajectory_summary(batch, group_key="group_id") -> dict:
    """Per-trajectory success and length of a ``traj_format="cat"`` batch.

    Args:
        batch: decisions of whole trajectories, delimited by ``("next", "done")``.

    Keyword Args:
        group_key (NestedKey): the group id entry. Defaults to ``"group_id"``.

    Returns:
        a dict of tensors: ``success`` ``[n]`` (float), ``decisions`` ``[n]`` (int),
        ``group`` ``[n]`` (int), ``task`` ``[n]`` (int), and ``env_steps`` ``[n]`` when
        the batch counts env steps (``("next", "env_steps")``, as :func:`make_grpo_env`
        writes).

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
    traj = torch.zeros(len(done), dtype=torch.long)
    traj[ends[:-1] + 1] = 1
    traj = traj.cumsum(0)[: int(ends[-1]) + 1] if len(ends) else traj[:0]
    returns = torch.zeros(len(ends)).index_add_(0, traj, reward[: len(traj)])
    out = {
        "success": (returns > 0).float(),
        "decisions": (ends - starts + 1),
        "group": batch.get(group_key).reshape(-1)[starts],
        "task": batch.get("task_id").reshape(-1)[starts],
    }
    steps = batch.get(("next", ENV_STEPS_KEY), None)
    if steps is not None:
        out["env_steps"] = steps.reshape(-1)[ends]
    return out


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


# ---------------------------------------------------------------------------- trainer
def _make_logger(config: GRPOConfig):
    if config.out is None:
        return None
    from torchrl.record.loggers import CSVLogger, TensorboardLogger

    cls = CSVLogger if config.logger == "csv" else TensorboardLogger
    return cls(exp_name="grpo", log_dir=str(Path(config.out) / "logs"))


def _evaluate(actor, config: GRPOConfig, step: int):
    previous = actor.decoding
    actor.set_distribution(decoding=config.eval_decoding)
    try:
        res = _run_eval(actor, config)
    finally:
        actor.set_distribution(decoding=previous)
    return {"step": step, "success": res.mean, "per_task": res.per_task()}


def _run_eval(actor, config: GRPOConfig):
    return evaluate(actor, config.suite, tokens=config.tokens, split="eval",
                   n_init_states=config.eval_init_states, tasks=config.tasks,
                   seed=config.seed, deterministic=True, progress=False)


def _checkpoint(path: Path, actor, optim, step, history, evals, wall, config):
    save_checkpoint(path, step=step, modules={"policy": actor}, optimizers={"optimizer": optim},
                    extra={"history": history, "evals": evals, "wall": wall,
                           "config": _jsonable_config(config)})


def _jsonable_config(config: GRPOConfig) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v
            for k, v in dataclasses.asdict(config).items()}


def _load_checkpoint(path: Path, actor, optim, config: GRPOConfig):
    ckpt = load_checkpoint(path, restore_rng=False)
    saved = ckpt.extra.get("config", {})
    # a resumed run must be the same run: only its length and bookkeeping may change
    free = {"steps", "out", "resume", "progress", "checkpoint_every", "logger"}
    now = _jsonable_config(config)
    changed = sorted(k for k in now if k not in free and saved.get(k) != now[k])
    if changed:
        raise ValueError(f"{str(path)!r} was saved by a run with other settings ({changed}); "
                         "resume with the same config, or use another out directory.")
    ckpt.restore(modules={"policy": actor}, optimizers={"optimizer": optim}, rng=False)
    return ckpt.step, ckpt.extra["history"], ckpt.extra["evals"], ckpt.extra["wall"]


def train_grpo(config: GRPOConfig, actor, *, reference=None) -> GRPOResult:
    """Fine-tunes ``actor`` with GRPO on the embedded suite (see the module docstring).

    The actor is trained in place. Its sampling temperature and log-prob level are set
    from ``config`` (the same distribution collects and enters the loss, so the PPO ratio
    is exactly 1 at the first minibatch of every step).

    Logged every step (CSV by default, under ``config.out/logs``): ``train/success``
    (sampled), ``train/groups_kept``, ``train/groups_dropped``, ``losses/clipfrac``,
    ``losses/approx_kl``, ``losses/entropy``, ``losses/ratio_first`` (the mean ratio of
    the first minibatch: 1), ``charts/env_decisions``, ``charts/interactions`` (env steps
    so far), ``time/collect``, ``time/update``, ``time/eval``; ``eval/success`` (greedy,
    eval init states) every ``eval_every`` steps and at the start and end.

    Args:
        config (GRPOConfig): the run.
        actor: an :class:`~torchrl_extoken.modules.ExTokenActor` (the warm-up policy).

    Keyword Args:
        reference: the frozen policy of the KL term (default: a copy of ``actor`` as given;
            only used when ``config.kl_coef > 0``).

    Returns:
        a :class:`GRPOResult`.

    Examples:
        >>> from torchrl_extoken.modules import ExTokenActor
        >>> actor = ExTokenActor(instruction="task_id", num_tasks=10, seed=0)
        >>> cfg = GRPOConfig(rollouts_per_step=16, steps=1, tasks=[0], eval_init_states=2,
        ...                  collector="single", progress=False)
        >>> result = train_grpo(cfg, actor)  # doctest: +SKIP
    """
    config.validate()
    _configure_actor(actor, config)
    params = [p for p in actor.parameters() if p.requires_grad]
    optim = torch.optim.Adam(params, lr=config.lr)
    kl_term = ReferenceKL(actor, reference=reference) if config.kl_coef > 0 else None
    loss_module = make_grpo_loss(actor, clip_epsilon=tuple(config.clip_epsilon),
                                 entropy_coef=config.entropy_coef)
    out = None if config.out is None else Path(config.out)
    ckpt = None if out is None else out / "checkpoint.pt"
    history, evals, wall = [], [], {"collect": 0.0, "update": 0.0, "eval": 0.0}
    start = 0
    if ckpt is not None and config.resume and ckpt.exists():
        start, history, evals, wall = _load_checkpoint(ckpt, actor, optim, config)
    logger = _make_logger(config)
    interactions = history[-1]["charts/interactions"] if history else 0

    if not evals:
        t0 = time.perf_counter()
        evals.append({**_evaluate(actor, config, 0), "interactions": 0})
        wall["eval"] += time.perf_counter() - t0
        _log(logger, {"eval/success": evals[-1]["success"]}, 0)

    collector, env = make_grpo_collector(config, actor)
    chunk = _interface(actor).chunk_size
    capacity = config.rollouts_per_step * _max_decisions(config, chunk)
    rb = make_grpo_buffer(config.group_size, capacity, minibatch_size=config.minibatch_size,
                          keep_return_bounds=config.keep_return_bounds)
    bar = tqdm(range(start, config.steps), initial=start, total=config.steps,
               disable=not config.progress, desc=f"GRPO {config.suite}")
    try:
        iterator = iter(collector)
        for step in bar:
            row = {"step": step + 1}
            if config.anneal_lr:
                for group in optim.param_groups:
                    group["lr"] = config.lr * (1.0 - step / config.steps)
            row["charts/lr"] = optim.param_groups[0]["lr"]
            # ---- collect
            _seed_step(collector, config, step)
            t0 = time.perf_counter()
            with set_exploration_type(ExplorationType.RANDOM):
                batch = next(iterator)
            row["time/collect"] = time.perf_counter() - t0
            batch = batch.reshape(-1)
            summary = trajectory_summary(batch)
            interactions += int(summary["env_steps"].sum())
            row["train/success"] = float(summary["success"].mean())
            row["charts/env_decisions"] = int(batch.numel())
            row["charts/interactions"] = int(interactions)
            # ---- advantage (MCAdvantage, dynamic sampling) and update
            t0 = time.perf_counter()
            rb.empty()
            rb.extend(batch)
            n_groups = int(summary["group"].unique().numel())
            kept = _kept_groups(rb)
            row["train/groups_kept"] = kept
            row["train/groups_dropped"] = n_groups - kept
            if len(rb) == 0:
                row["train/skipped"] = 1
            else:
                row.update(_update(rb, loss_module, optim, params, config, kl_term))
                row["train/skipped"] = 0
            row["time/update"] = time.perf_counter() - t0
            # ---- evaluate
            if (config.eval_every and (step + 1) % config.eval_every == 0) or \
                    step + 1 == config.steps:
                t0 = time.perf_counter()
                evals.append({**_evaluate(actor, config, step + 1),
                              "interactions": int(interactions)})
                row["time/eval"] = time.perf_counter() - t0
                row["eval/success"] = evals[-1]["success"]
            for k in ("collect", "update", "eval"):
                wall[k] += row.get(f"time/{k}", 0.0)
            history.append(row)
            _log(logger, row, step + 1)
            bar.set_postfix(success=f"{row['train/success']:.2f}",
                            kept=f"{kept}/{n_groups}",
                            eval=f"{evals[-1]['success']:.2f}")
            if ckpt is not None and ((step + 1) % config.checkpoint_every == 0
                                     or step + 1 == config.steps):
                _checkpoint(ckpt, actor, optim, step + 1, history, evals, wall, config)
    finally:
        collector.shutdown()
    result = GRPOResult(history, evals, config, wall)
    if out is not None:
        atomic_write_json(out / "result.json", result.to_dict())
    return result


def _configure_actor(actor, config: GRPOConfig) -> None:
    # one distribution for collection and for the loss: the ratio starts at exactly 1
    if not hasattr(actor, "set_distribution"):
        raise TypeError(f"train_grpo needs an ExTokenActor-like actor with set_distribution(); "
                        f"got {type(actor).__name__}.")
    actor.set_distribution(temperature=config.temperature,
                           log_prob_level=config.log_prob_level)


def _kept_groups(rb) -> int:
    if len(rb) == 0:
        return 0
    return int(rb[:].get("group_id").unique().numel())


def _update(rb, loss_module, optim, params, config: GRPOConfig, kl_term) -> dict:
    n = len(rb)
    per_epoch = math.ceil(n / config.minibatch_size)
    stats = {"clip": [], "kl": [], "ent": [], "ref_kl": []}
    ratio_first = None
    for it in range(config.epochs * per_epoch):
        mb = rb.sample()
        out = loss_module(mb)
        loss = out["loss_objective"] + out.get("loss_entropy", 0.0)
        if kl_term is not None:
            ref_kl = kl_term(mb)
            loss = loss + config.kl_coef * ref_kl
            stats["ref_kl"].append(float(ref_kl.detach()))
        if not torch.isfinite(loss):
            raise FloatingPointError(
                f"The GRPO loss is {float(loss)} at update {it}: refusing to step the "
                "optimiser (check the advantages and the learning rate).")
        if it == 0:
            with torch.no_grad():
                ratio_first = _mean_ratio(loss_module, mb)
        optim.zero_grad(set_to_none=True)
        loss.backward()
        if config.max_grad_norm is not None:
            torch.nn.utils.clip_grad_norm_(params, config.max_grad_norm)
        optim.step()
        stats["clip"].append(float(out["clip_fraction"]))
        stats["kl"].append(float(out["kl_approx"]))
        stats["ent"].append(float(out["entropy"]))
    row = {"losses/clipfrac": float(np.mean(stats["clip"])),
           "losses/approx_kl": float(np.mean(stats["kl"])),
           "losses/entropy": float(np.mean(stats["ent"])),
           "losses/ratio_first": ratio_first,
           "train/decisions_kept": n,
           "train/optim_steps": config.epochs * per_epoch}
    if stats["ref_kl"]:
        row["losses/ref_kl"] = float(np.mean(stats["ref_kl"]))
    return row


def _mean_ratio(loss_module, mb) -> float:
    actor = loss_module.actor_network
    key = loss_module.tensor_keys.sample_log_prob
    dist = actor.get_dist(mb.copy())
    lp = dist.log_prob(mb.get(loss_module.tensor_keys.action))
    return float((lp - mb.get(key)).exp().mean())


def _log(logger, row: dict, step: int) -> None:
    if logger is None:
        return
    for k, v in row.items():
        if k != "step" and isinstance(v, int | float) and v is not None:
            logger.log_scalar(k, float(v), step=step)

