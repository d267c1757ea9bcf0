"""The settings of a GRPO run (:class:`GRPOConfig`) and what a run returns (:class:`GRPOResult`)."""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import torch

from ..envs.spec import GRPOEnvSpec, env_spec
from ..validation import check_token_mask
from .config_fields import GRPO_FIELDS, check_fields
from .config_records import config_record, format_config
from .device import resolve_device
from .selector_config import SelectorConfig, selector_record_names

__all__ = ["GRPOConfig", "GRPOResult", "COLLECTORS", "TOKEN_DRAWS", "config_record",
           "format_config", "accepts_record_names"]

COLLECTORS = ("auto", "single", "parallel", "multisync", "ray")
#: where the tokens (and, with them, the init states) of a step are drawn
TOKEN_DRAWS = ("planned", "at_reset")


def accepts_record_names(cls):
    """Class decorator of a config dataclass: its constructor (and so ``dataclasses.replace``)
    also takes the selector section's fields by their record names.

    ``GRPOConfig(selector_lr=3e-4)`` is ``GRPOConfig(selector=SelectorConfig(lr=3e-4))``;
    given with ``selector=``, the record names replace that section's fields. Presets and
    run records use the record names (:func:`config_record`).

    Example:
        >>> GRPOConfig(selector_lr=3e-4, selector_every=1).selector.every
        1
    """
    init = cls.__init__
    names = selector_record_names()

    @functools.wraps(init)
    def __init__(self, *args, **kwargs):
        flat = {names[k]: kwargs.pop(k) for k in [k for k in kwargs if k in names]}
        if flat:
            section = kwargs.get("selector")
            if section is None:
                section = type(self).__dataclass_fields__["selector"].default_factory()
            kwargs["selector"] = dataclasses.replace(section, **flat)
        init(self, *args, **kwargs)

    cls.__init__ = __init__
    return cls


@accepts_record_names
@dataclass
class GRPOConfig:
    """Every setting of a GRPO run: documented fields, with the selector's in a section
    (:class:`SelectorConfig`, ``config.selector``).

    The defaults are the small setting that learns visibly in minutes on 2 CPU cores;
    :meth:`paper` gives the peers' scale (B = 512, 100 steps). :func:`format_config`
    prints a config with where each value came from.

    Example:
        >>> cfg = GRPOConfig(rollouts_per_step=64, group_size=8)
        >>> cfg.groups_per_step
        8
        >>> GRPOConfig.paper().rollouts_per_step
        512
    """

    suite: str | GRPOEnvSpec = "spatial"
    """the env: an embedded suite's name (spatial, object, goal, long, held_out), or the
    GRPOEnvSpec of any env that meets the GRPO env contract (e.g. metaworld_env_spec());
    records, logs and a resume compare its name"""
    tasks: list[int] | None = None
    """task ids to train and evaluate on (default: every task of the suite)"""
    train_init_states: int | None = None
    """train on the first n train init states of each task (default: all 50)"""
    train_split: str = "train"
    """the init states RL trains on: "train" (the held-out protocol: evaluation runs on
    the disjoint eval split) or "eval" (the peer protocol of SimpleVLA-RL and RIPT-VLA:
    train on the very eval init states that are reported; label such numbers so)"""
    group_size: int = 8
    """G, rollouts per initial state (the peers' 8)"""
    rollouts_per_step: int = 128
    """B, trajectories per RL step; a multiple of group_size"""
    candidates_per_group: int | None = None
    """C > G: roll each init state out C times and keep G per group through a rollout
    filter before the advantages (interactions count all C); None: collect G"""
    rollout_filter: str | None = None
    """with candidates_per_group: "random" (built by train_grpo), "diverse" or "custom"
    (pass the filter as train_grpo(rollout_filter=...); its name is checked, and
    recorded so that a resume with another filter is refused)"""
    steps: int = 40
    """RL steps"""
    temperature: float = 1.0
    """sampling temperature of the rollouts (also in the loss: the ratio starts at 1)"""
    sampling: str = "gaussian"
    """rollout distribution of the bin head: "gaussian" (a Normal of std noise_std around
    the expected bin value, i.e. centred on the "mean" decoding that evaluation deploys)
    or "bins" (the categoricals themselves, the peers' token sampling)"""
    noise_std: float = 0.1
    """std of the "gaussian" rollout distribution, in action units of the [-1, 1] box
    (with noise_std_bounds: its starting value)"""
    noise_correlation: float = 0.0
    """rho in [0, 1): the correlation of the "gaussian" noise between the steps of one
    chunk, per action dimension (covariance sigma^2 ((1 - rho) I + rho 11^T)); 0: white.
    A correlated offset is a speed or direction held for a chunk, which the position
    controller does not average away; with rho > 0 one PPO ratio per action dimension
    and decision (log_prob_level="element")"""
    noise_std_lr: float | None = None
    """with noise_std_bounds: the learned std's own Adam learning rate (None: lr)"""
    noise_std_bounds: tuple[float, float] | None = None
    """(low, high): learn the "gaussian" rollout std, one state-independent value per
    action dimension kept inside the bounds (DPPO: (0.01, 0.2)); the actor must carry it
    (actor.with_learned_noise(noise_std, noise_std_bounds); run_mode does this). None:
    the std stays noise_std"""
    mean_offset: bool = False
    """add a continuous, zero-initialised offset to the decoded action (a residual head on
    the policy's features, Jacobian 1), so the Gaussian rollouts' gradient moves the
    deployed action directly instead of through the bins' softmax; the actor must carry
    it (actor.with_mean_offset(); run_mode does this). Needs sampling="gaussian"."""
    log_prob_level: str = "element"
    """"element": one PPO ratio per action token (SimpleVLA-RL); "chunk": one per decision"""
    lr: float = 3e-5
    """policy learning rate (Adam); 3e-5 keeps the per-element approximate KL of the
    gaussian rollouts near 0.01 ("bins" suits 1e-4)"""
    anneal_lr: bool = False
    """decay the learning rate linearly to 0 at the last step (CleanRL's anneal_lr)"""
    target_kl: float | None = None
    """KL control: a step's epochs stop after the first epoch whose mean approximate KL
    (per action element) exceeds target_kl (CleanRL checks after each epoch; one
    minibatch's estimate is too noisy to stop on); None: every epoch runs"""
    adaptive_lr: bool = False
    """with target_kl: after each step the learning rate is divided by 1.5 when the KL of
    the step's last epoch exceeded 2 x target_kl and multiplied by 1.5 when it stayed under
    target_kl / 2 (RSL-RL's adaptive schedule), within [lr / 10, 10 x lr]"""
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
    advantage: str = "group"
    """"group": GRPO's (R - mean) / std over each group, the same for every decision of a
    trajectory; "gae": PPO's per-decision credit, a learned value V(s) and GAE over the
    batch (training.value_baseline.GAEBaseline), every group kept, normalised over the
    batch; keep_return_bounds then plays no part"""
    gae_gamma: float = 0.99
    """advantage="gae": discount per decision (a sooner success is worth more)"""
    gae_lambda: float = 0.95
    """advantage="gae": GAE's lambda"""
    value_lr: float = 1e-3
    """advantage="gae": the value's Adam learning rate (4 epochs per step)"""
    skip_solved: int = 0
    """dynamic init-state sampling (RIPT-VLA): a train init state whose last group all
    succeeded is passed over by the next skip_solved draws that land on it, then
    re-admitted (RIPT-VLA: 3), so the budget goes to states not yet solved; 0: off.
    The trainer then plans every start (plans_every_start)"""
    tokens: str | None = None
    """None: plain GRPO (mode grpo); "uniform": a uniform exploration token per group
    (mode uniform); "selector": the token selector's draw per group, trained by
    REINFORCE next to the policy, argmax at evaluation (mode extoken)"""
    token_assignment: str = "per_group"
    """per_group: one token per GRPO group; per_rollout: one per rollout (the G rollouts
    of a group then start from one state with several tokens; see StepPlanner)"""
    token_mask: tuple[tuple[bool, ...], ...] | None = None
    """per-task tokens, from a book fitted with K="auto": book.token_mask().tolist(),
    bool [num_tasks, K], one row per task id; uniform draws (planner and
    transform) pick only a task's own tokens, and the selector must be built with the
    same mask (TokenSelector(..., token_mask=...)). None (default): every task has all K"""
    token_draw: str = "planned"
    """planned (default): the step's (task, init state, token) of every rollout are drawn
    in this process before the collection (StepPlanner) and sent to the envs as reset
    targets (ResetPlan), so every collector, multisync included, runs every mode with
    the same plan; at_reset: the ExplorationTokenTransform draws at each reset, and the
    env its own init states (the selector then needs collector single or parallel)"""
    update_policy: bool = True
    """False switches GRPO's policy update off (mode selector_only): rollouts are still
    collected with the policy's sampling, and only the selector learns, by REINFORCE;
    the policy's parameters stay bit-identical. Needs tokens="selector"."""
    selector: SelectorConfig = dataclasses.field(default_factory=SelectorConfig)
    """tokens="selector": how the selector learns (:class:`SelectorConfig`); its fields may
    also be given by their record names, ``GRPOConfig(selector_lr=3e-4)``"""
    eval_every: int = 10
    """RL steps between greedy evaluations on the eval init states (0: only at the end)"""
    eval_init_states: int = 10
    """eval init states per task (from the eval split, disjoint from train)"""
    eval_oracle: bool = False
    """token-conditioned runs: also evaluate every fixed token at each evaluation (K more
    greedy evaluations) and record per-token success, the best-of-K success per eval
    state (``"oracle"``, an upper bound) and, with the selector, its regret to it"""
    eval_oracle_every: int = 0
    """with ``eval_oracle``: sweep every token only at the evaluations whose step is a
    multiple of this (the start and the end always; a sweep costs K evaluations); 0: all"""
    eval_decoding: str = "mean"
    """greedy decoding of the bin head at evaluation: mean (expected bin) or argmax"""
    eval_num_envs: int | None = None
    """episodes an evaluation steps together (None: every (task, init state) pair at once).
    A simulator whose sub-envs are heavy (real LIBERO: ~0.8 GB and seconds each) wants a
    few, e.g. the collection's size; the results do not depend on it"""
    collector: str = "auto"
    """auto (default): multisync where it applies (the fastest on 2 cores), else single;
    multisync: MultiSyncCollector(num_workers); single: one batched env in this process;
    parallel: ParallelEnv(num_workers); ray: num_workers remote TorchRL collectors on Ray
    (TorchRL's RayCollector, needs the [ray] extra; see ray_address). All are
    reproducible run to run and on resume. With token_draw="planned" every mode runs on
    every collector."""
    num_workers: int = 2
    """worker processes for the parallel and multisync collectors, remote collectors for ray"""
    ray_address: str | None = None
    """collector="ray": the cluster to join (ray.init(address=...), e.g. "auto" or
    "ray://head:10001"); None: the Ray instance this process already joined, else a
    local one with num_workers CPUs"""
    device: str = "cpu"
    """where the learner (the policy, its loss and its optimiser) lives: "cpu", "cuda",
    "cuda:N", or "auto" (CUDA when a GPU is there). The envs and the collection stay on
    the CPU, on a copy of the policy that gets the learner's weights after each update;
    free to change on resume"""
    seed: int = 0
    """seeds the init states, the tokens and the action sampling of every step"""
    out: str | None = None
    """directory for the CSV log, checkpoints and the result JSON (None: none)"""
    checkpoint_every: int = 10
    """RL steps between checkpoints (needs out)"""
    resume: bool | str = True
    """continue from out/checkpoint.pt when it exists; the checkpoint's run must have had
    the same inputs (the config but its free fields, the env spec, RECAP's demos), else
    the resume is refused naming what differs. "force": go on anyway, with a warning
    (docs/RELIABILITY.md)"""
    logger: str = "csv"
    """csv or tensorboard (needs out)"""
    progress: bool | str = True
    """a tqdm bar with success in its postfix at a terminal, plain lines in a log;
    "lines": lines always; False: none (:func:`~torchrl_extoken.progress.progress_bar`)"""

    @classmethod
    def paper(cls, **overrides) -> GRPOConfig:
        """The peers' scale: 64 initial states x 8 = 512 rollouts per step, 100 steps."""
        return cls(**{"rollouts_per_step": 512, "steps": 100, **overrides})

    @property
    def resolved_collector(self) -> str:
        """The collector ``"auto"`` stands for: ``"multisync"`` unless the groups of a step
        do not split evenly over ``num_workers``, or the selector draws at reset
        (``token_draw="at_reset"``, so it must live with the envs); then ``"single"``."""
        if self.collector != "auto":
            return self.collector
        at_reset_selector = self.tokens == "selector" and self.token_draw == "at_reset"
        if at_reset_selector or self.num_workers < 2 or \
                (self.rollouts_per_step // max(self.group_size, 1)) % self.num_workers:
            return "single"
        return "multisync"

    @property
    def env(self) -> GRPOEnvSpec:
        """The :class:`~torchrl_extoken.envs.GRPOEnvSpec` that ``suite`` stands for."""
        return env_spec(self.suite)

    @property
    def plans_every_start(self) -> bool:
        """Whether the trainer plans every rollout's start (task, init state) itself:
        with tokens, or on an env that cannot restrict its own draws to ``tasks``. Plain
        GRPO on the embedded suite keeps the env's own draws. Only with
        ``token_draw="planned"``."""
        if self.token_draw != "planned":
            return False
        return self.tokens is not None or not self.env.selects_tasks or self.skip_solved > 0

    @property
    def groups_per_step(self) -> int:
        """Initial states per step, ``rollouts_per_step // group_size``."""
        return self.rollouts_per_step // self.group_size

    def collection_config(self) -> GRPOConfig:
        """The config the collector sees: with ``candidates_per_group = C``, groups of ``C``
        candidates (the same init states, ``C / G`` times the rollouts) and no filter.

        Example:
            >>> cfg = GRPOConfig(rollouts_per_step=16, group_size=4, candidates_per_group=8,
            ...                  rollout_filter="random").collection_config()
            >>> cfg.group_size, cfg.rollouts_per_step
            (8, 32)
        """
        if self.candidates_per_group is None:
            return self
        c = int(self.candidates_per_group)
        return dataclasses.replace(self, group_size=c, rollouts_per_step=self.groups_per_step * c,
                                   candidates_per_group=None, rollout_filter=None)

    def __post_init__(self) -> None:
        if self.token_mask is not None:
            # plain tuples: the config is compared on resume and written to JSON
            # (a malformed mask is left as given, for validate to name)
            try:
                mask = torch.as_tensor(self.token_mask)
            except (TypeError, ValueError, RuntimeError):
                return
            if mask.dtype == torch.bool and mask.dim() == 2:
                self.token_mask = tuple(tuple(row) for row in mask.tolist())

    def validate(self) -> GRPOConfig:
        """Raises a ``ValueError`` naming the first bad setting; returns ``self``.

        Only checks: the config is left as it is.

        Example:
            >>> GRPOConfig(rollouts_per_step=12, group_size=8).validate()
            Traceback (most recent call last):
            ...
            ValueError: rollouts_per_step (B) must be a positive multiple of group_size (G=8): B = groups x G, got 12.
        """
        check_fields(self, GRPO_FIELDS)
        if not isinstance(self.selector, SelectorConfig):
            raise ValueError(f"selector must be a SelectorConfig (or give its fields by their "
                             f"record names, selector_lr=...), got {self.selector!r}.")
        self._check_batch()
        self._check_rollouts()
        self._check_update()
        self._check_tokens()
        self._check_choices()
        self._check_collection()
        return self

    def _check_batch(self) -> None:
        if int(self.group_size) < 2:
            raise ValueError(f"group_size (G) must be >= 2, got {self.group_size}.")
        if self.rollouts_per_step < 1 or self.rollouts_per_step % self.group_size:
            raise ValueError(
                f"rollouts_per_step (B) must be a positive multiple of group_size "
                f"(G={self.group_size}): B = groups x G, got {self.rollouts_per_step}."
            )
        if self.candidates_per_group is not None:
            if int(self.candidates_per_group) <= self.group_size:
                raise ValueError(f"candidates_per_group must be > group_size (G={self.group_size}) "
                                 f"or None, got {self.candidates_per_group}.")
            if self.rollout_filter not in ("random", "diverse", "custom"):
                raise ValueError(f"candidates_per_group={self.candidates_per_group} needs "
                                 "rollout_filter 'random', 'diverse' or 'custom', got "
                                 f"{self.rollout_filter!r}.")
        elif self.rollout_filter is not None:
            raise ValueError(f"rollout_filter={self.rollout_filter!r} filters candidates: set "
                             "candidates_per_group (> group_size), or rollout_filter=None.")
        if self.token_mask is not None:
            if self.tokens is None:
                raise ValueError("token_mask masks the tokens of a token mode: set tokens="
                                 "'uniform' or 'selector', or token_mask=None.")
            width = len(self.token_mask[0]) if len(self.token_mask) else 0
            mask = check_token_mask(self.token_mask, width)
            tasks = self.env.task_ids(self.tasks)
            if mask.shape[0] <= max(tasks):
                raise ValueError(f"token_mask has {mask.shape[0]} rows, but task id {max(tasks)} "
                                 "is trained: one row per task id (book.token_mask()).")
        n_train = self.env.n_init_states
        if self.train_init_states is not None and not 1 <= self.train_init_states <= n_train:
            raise ValueError(f"train_init_states must be in [1, {n_train}] (the train split "
                             f"holds {n_train} per task) or None, got "
                             f"{self.train_init_states}.")

    def _check_rollouts(self) -> None:
        if self.temperature <= 0:
            raise ValueError(f"temperature must be > 0, got {self.temperature}.")
        if self.train_split not in ("train", "eval"):
            raise ValueError(f"train_split must be 'train' (held-out protocol) or 'eval' (peer "
                             f"protocol), got {self.train_split!r}.")
        if self.noise_std_bounds is not None:
            low, high = (float(b) for b in self.noise_std_bounds)
            if not 0 < low < float(self.noise_std) < high:
                raise ValueError(f"noise_std_bounds must be (low, high) with 0 < low < noise_std "
                                 f"({self.noise_std}) < high, got {self.noise_std_bounds!r}.")
            if self.sampling != "gaussian":
                raise ValueError("noise_std_bounds learns the std of the Gaussian rollouts: it "
                                 f"needs sampling='gaussian', got {self.sampling!r}.")
        if not 0.0 <= float(self.noise_correlation) < 1.0:
            raise ValueError(f"noise_correlation must be in [0, 1), got "
                             f"{self.noise_correlation!r}.")
        if self.noise_correlation and self.sampling != "gaussian":
            raise ValueError("noise_correlation correlates the Gaussian rollouts' noise: it "
                             f"needs sampling='gaussian', got {self.sampling!r}.")
        if self.mean_offset and self.sampling != "gaussian":
            raise ValueError("mean_offset shifts the Gaussian rollouts' centre: it needs "
                             f"sampling='gaussian', got {self.sampling!r}.")
        if self.noise_std_lr is not None:
            if self.noise_std_bounds is None:
                raise ValueError("noise_std_lr is the learned std's learning rate: set "
                                 "noise_std_bounds too, or noise_std_lr=None.")
            if not self.noise_std_lr > 0:
                raise ValueError(f"noise_std_lr must be > 0, got {self.noise_std_lr!r}.")

    def _check_update(self) -> None:
        if self.advantage not in ("group", "gae"):
            raise ValueError(f"advantage must be 'group' (GRPO) or 'gae' (a learned value), got "
                             f"{self.advantage!r}.")
        for name in ("gae_gamma", "gae_lambda"):
            if not 0.0 < float(getattr(self, name)) <= 1.0:
                raise ValueError(f"{name} must be in (0, 1], got {getattr(self, name)!r}.")
        if not float(self.value_lr) > 0:
            raise ValueError(f"value_lr must be > 0, got {self.value_lr!r}.")
        if self.target_kl is not None and not self.target_kl > 0:
            raise ValueError(f"target_kl must be > 0 or None, got {self.target_kl!r}.")
        if self.adaptive_lr and self.target_kl is None:
            raise ValueError("adaptive_lr=True adapts the learning rate to target_kl: set "
                             "target_kl (e.g. 0.01), or adaptive_lr=False.")
        if self.adaptive_lr and self.anneal_lr:
            raise ValueError("adaptive_lr and anneal_lr both set the learning rate every step: "
                             "choose one.")
        if self.skip_solved and self.token_draw != "planned":
            raise ValueError("skip_solved plans the starts in the trainer: it needs "
                             "token_draw='planned'.")
        if self.token_draw not in TOKEN_DRAWS:
            raise ValueError(f"token_draw must be one of {list(TOKEN_DRAWS)}, got "
                             f"{self.token_draw!r}.")

    def _check_tokens(self) -> None:
        if not self.update_policy and self.tokens != "selector":
            raise ValueError("update_policy=False (mode selector_only) trains the token "
                             "selector alone: it needs tokens='selector' and a token-"
                             f"conditioned policy, got tokens={self.tokens!r}.")
        self.check_eval_oracle(self.eval_oracle)
        if self.eval_oracle_every and not self.eval_oracle:
            raise ValueError(f"eval_oracle_every={self.eval_oracle_every} thins out the oracle "
                             "sweeps of eval_oracle=True, but eval_oracle is False: set "
                             "eval_oracle=True, or leave eval_oracle_every at 0.")
        if self.tokens == "selector":
            if self.token_draw == "at_reset":
                if self.resolved_collector in ("multisync", "ray"):
                    raise ValueError(
                        "tokens='selector' with token_draw='at_reset' draws on the outer env, "
                        f"in this process: collector={self.resolved_collector!r} cannot honour "
                        "it (its workers would hold stale selector weights). Use "
                        "token_draw='planned', or collector='single' or 'parallel'.")
                if self.token_assignment != "per_group":
                    raise ValueError(
                        "token_draw='at_reset' keeps the selector's one draw per group: "
                        f"token_assignment={self.token_assignment!r} needs token_draw='planned'.")
            self.selector.validate()
            if self.selector.baseline == "state" and self.token_assignment != "per_rollout":
                raise ValueError("selector_baseline='state' compares tokens at the same state: "
                                 "it needs token_assignment='per_rollout' (with one token per "
                                 "group every advantage would be 0).")

    def check_eval_oracle(self, oracle: bool) -> None:
        """Refuses an oracle sweep (every token evaluated) on a run without tokens.

        Example:
            >>> GRPOConfig().check_eval_oracle(True)
            Traceback (most recent call last):
            ...
            ValueError: An oracle evaluation (eval_oracle=True) sweeps the exploration tokens: it needs tokens='uniform' or 'selector' (a token-conditioned policy), got tokens=None.
        """
        if oracle and self.tokens is None:
            raise ValueError("An oracle evaluation (eval_oracle=True) sweeps the exploration "
                             "tokens: it needs tokens='uniform' or 'selector' (a token-"
                             "conditioned policy), got tokens=None.")

    def _check_choices(self) -> None:
        if not self.noise_std > 0:
            raise ValueError(f"noise_std must be > 0, got {self.noise_std}.")
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got {self.lr}.")
        choices = {"log_prob_level": ("element", "chunk"),
                   "tokens": (None, "uniform", "selector"),
                   "sampling": ("bins", "gaussian"),
                   "token_assignment": ("per_group", "per_rollout"),
                   "eval_decoding": ("argmax", "mean"), "collector": COLLECTORS,
                   "logger": ("csv", "tensorboard")}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {list(allowed)}, got "
                                 f"{getattr(self, name)!r}.")

    @property
    def torch_device(self) -> torch.device:
        """The :class:`torch.device` of the learner (``"auto"`` resolved)."""
        return resolve_device(self.device)

    def _check_collection(self) -> None:
        resolve_device(self.device)
        if self.resolved_collector != "single" and self.groups_per_step % self.num_workers:
            raise ValueError(
                f"collector={self.resolved_collector!r} splits the {self.groups_per_step} groups "
                f"of a step (B={self.rollouts_per_step} / G={self.group_size}) over "
                f"num_workers={self.num_workers} workers, which does not divide: a group must "
                "not straddle two workers. Make groups_per_step a multiple of num_workers."
            )
        if self.ray_address is not None and self.resolved_collector != "ray":
            raise ValueError(f"ray_address={self.ray_address!r} names the Ray cluster of "
                             f"collector='ray', but the collector is {self.resolved_collector!r}: "
                             "set collector='ray', or ray_address=None.")
        spec = self.env  # raises on an unknown suite
        if self.tasks is not None:
            if len(self.tasks) == 0:
                raise ValueError(
                    f"tasks is empty: no train init states to sample. Give task ids of "
                    f"{spec.name!r} (0..{spec.num_tasks - 1}) or None for all of them.")
            try:
                spec.task_ids(self.tasks)
            except ValueError as err:
                raise ValueError(f"tasks={list(self.tasks)!r}: {err}") from None
        if not spec.selects_tasks and self.token_draw != "planned":
            raise ValueError(f"{spec.name!r} envs cannot restrict their starts to tasks "
                             "(GRPOEnvSpec.selects_tasks=False): the trainer must plan them, "
                             "token_draw='planned'.")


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
        return {"config": config_record(self.config), "history": self.history,
                "evals": self.evals, "wall_time": self.wall_time}

    def eval_curve(self) -> dict:
        """The greedy eval success over training, as benchmark cells record it.

        Returns:
            ``{"interactions": [...], "steps": [...], "success": [...]}``, one entry per
            evaluation (the first before any update).

        Example:
            >>> r = GRPOResult([], [{"step": 0, "interactions": 0, "success": 0.5}],
            ...                GRPOConfig(), {})
            >>> r.eval_curve()
            {'interactions': [0], 'steps': [0], 'success': [0.5]}
        """
        return {"interactions": [e["interactions"] for e in self.evals],
                "steps": [e["step"] for e in self.evals],
                "success": [e["success"] for e in self.evals]}
