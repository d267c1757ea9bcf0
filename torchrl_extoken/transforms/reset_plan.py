"""Reset plans: (task, init state, token) targets decided in one process, applied in another.

ExToken's token selector reads a group's *initial observation*, but with a
multi-process collector (TorchRL's :class:`~torchrl.collectors.MultiSyncCollector`, a
:class:`~torchrl.envs.ParallelEnv`) the episodes start inside worker processes, whose
copies of the selector would hold stale weights. A reset plan turns that around: the
main process decides, before a collection, which (task, init state) every sub-env starts
from and which token it is conditioned on (it can rebuild the initial observations
itself: the suite's init states are fixed), writes those targets into a
:class:`ResetPlan` in shared memory, and :class:`PlannedResets` applies them inside the
workers at their next full reset. Nothing but a few integers crosses the process line,
and the workers never see the selector.

:class:`PlannedResets` needs a base env with ``set_reset_targets(task_ids, init_ids)``
(:class:`~torchrl_extoken.envs.LiberoLikeEnv` has it; see docs/CONTRACTS.md) and a full
reset per collection (TorchRL collectors with ``reset_at_each_iter=True``, as GRPO's
collector runs).
"""

from __future__ import annotations

import contextlib
import os
import tempfile

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite
from torchrl.envs.transforms import Transform

from ..validation import check_int
from .exploration_token import carry_token, token_observation_spec

__all__ = ["ResetPlan", "PlannedResets"]


class ResetPlan:
    """Per-sub-env reset targets ``(task, init state, token, token log-prob)``, shareable.

    The plan holds one row per sub-env of the whole collection (every worker's sub-envs,
    in worker order). :meth:`write` replaces every row and bumps :attr:`version`;
    :meth:`view` gives a worker the rows of its sub-envs, sharing storage, so a write in
    the main process is seen by every worker. With ``share=True`` the storage is a
    memory-mapped file (in ``/dev/shm`` where it exists) that a pickled plan reopens by
    its path: TorchRL ships env constructors to workers with cloudpickle, which would
    copy a tensor, shared memory or not. The creating plan deletes the file on
    :meth:`close` (or when it is garbage-collected).

    Args:
        num_envs (int): sub-envs in the whole collection.

    Keyword Args:
        share (bool): back the plan by a shared file. Defaults to ``False``.

    Examples:
        >>> plan = ResetPlan(4)
        >>> plan.write(task=[0, 0, 3, 3], init=[5, 5, 7, 7], token=[2, 2, 0, 0])
        >>> plan.version, plan.view(2, 2).task.tolist()
        (1, [3, 3])
        >>> import pickle
        >>> shared = ResetPlan(2, share=True)
        >>> copy = pickle.loads(pickle.dumps(shared))
        >>> shared.write(task=[1, 1], init=[4, 4])
        >>> copy.version, copy.init.tolist()
        (1, [4, 4])
        >>> shared.close()
        >>> plan.write(task=[0, 0], init=[1, 1])
        Traceback (most recent call last):
        ...
        ValueError: ResetPlan.write: task must hold one id per sub-env (4), got 2.
    """

    def __init__(self, num_envs: int, *, share: bool = False) -> None:
        self.num_envs = check_int("num_envs", num_envs)
        self._total, self._offset = self.num_envs, 0
        self._path, self._owner = None, False
        size = 4 * self.num_envs + 1
        if share:
            folder = "/dev/shm" if os.path.isdir("/dev/shm") else tempfile.gettempdir()
            fd, self._path = tempfile.mkstemp(prefix="extoken_plan_", suffix=".bin", dir=folder)
            os.close(fd)
            self._owner = True
            self._buf = torch.from_file(self._path, shared=True, size=size, dtype=torch.int64)
        else:
            self._buf = torch.zeros(size, dtype=torch.int64)
        self._buf[: 3 * self.num_envs] = -1
        self._buf[3 * self.num_envs:] = 0

    # ------------------------------------------------------------------ storage
    def _rows(self, col: int) -> torch.Tensor:
        start = col * self._total + self._offset
        return self._buf[start: start + self.num_envs]

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_owner"] = False  # a copy never deletes the file
        if self._path is not None:
            state.pop("_buf")
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        if self._path is not None:
            self._buf = torch.from_file(self._path, shared=True, size=4 * self._total + 1,
                                        dtype=torch.int64)

    def close(self) -> None:
        """Deletes the shared file (the creating plan only; copies keep their mapping)."""
        if self._owner and self._path is not None and os.path.exists(self._path):
            os.unlink(self._path)
        self._owner = False

    def __del__(self):
        with contextlib.suppress(Exception):
            self.close()

    # ------------------------------------------------------------------ contents
    @property
    def version(self) -> int:
        """How many times the plan was written (0: never; workers then reset as usual)."""
        return int(self._buf[4 * self._total])

    @property
    def task(self) -> torch.Tensor:
        """int64 ``[n]``: task id per sub-env."""
        return self._rows(0)

    @property
    def init(self) -> torch.Tensor:
        """int64 ``[n]``: init-state id per sub-env."""
        return self._rows(1)

    @property
    def token(self) -> torch.Tensor:
        """int64 ``[n]``: exploration token per sub-env (``-1``: none planned)."""
        return self._rows(2)

    @property
    def log_prob(self) -> torch.Tensor:
        """float32 ``[n]``: the log-probability the token was drawn with."""
        return self._rows(3).view(torch.float64).float()

    def write(self, *, task, init, token=None, log_prob=None) -> None:
        """Replaces every row (one value per sub-env) and bumps the version.

        Args are sequences or tensors of length :attr:`num_envs`; ``token=None`` plans
        no token, ``log_prob=None`` writes zeros.
        """
        n = self.num_envs
        cols = []
        for name, value in (("task", task), ("init", init), ("token", token),
                            ("log_prob", log_prob)):
            if value is None:
                cols.append(None)
                continue
            t = torch.as_tensor(value).reshape(-1)
            if t.numel() != n:
                raise ValueError(f"ResetPlan.write: {name} must hold one id per sub-env ({n}), "
                                 f"got {t.numel()}.")
            cols.append(t)
        task, init, token, log_prob = cols
        self._rows(0).copy_(task.long())
        self._rows(1).copy_(init.long())
        self._rows(2).copy_(torch.full((n,), -1) if token is None else token.long())
        lp = torch.zeros(n, dtype=torch.float64) if log_prob is None else log_prob.double()
        self._rows(3).copy_(lp.view(torch.int64))
        # the version goes last: a reader that sees it sees the rows
        self._buf[4 * self._total] += 1

    def view(self, offset: int, num_envs: int) -> ResetPlan:
        """The rows ``[offset, offset + num_envs)``: one worker's part, sharing storage."""
        offset, num_envs = int(offset), check_int("num_envs", num_envs)
        if offset < 0 or offset + num_envs > self.num_envs:
            raise ValueError(f"ResetPlan.view({offset}, {num_envs}) is out of the plan's "
                             f"{self.num_envs} rows.")
        part = ResetPlan.__new__(ResetPlan)
        part.__dict__.update(self.__dict__)
        part.num_envs, part._offset, part._owner = num_envs, self._offset + offset, False
        return part

    def __repr__(self) -> str:
        return f"ResetPlan(num_envs={self.num_envs}, version={self.version})"


def _base_env(env):
    while hasattr(env, "base_env"):
        env = env.base_env
    return env


class PlannedResets(Transform):
    """Starts every sub-env from its :class:`ResetPlan` row at the next full reset.

    At every full reset (no ``"_reset"`` mask, as collectors with ``reset_at_each_iter=True``
    do at the start of every collection) once the plan was written, the base env's
    ``set_reset_targets`` receives the plan's task and init-state ids; after the
    reset, the ids the env reports are checked against the plan, and, with a token key,
    the plan's token and log-prob are written (and carried through the episode's steps,
    like :class:`~torchrl_extoken.transforms.ExplorationTokenTransform`). Partial resets
    (sub-envs that finished early start a new episode) keep the env's own choice of init
    state and repeat the sub-env's planned token: GRPO's collector drops those episodes.

    Before the first write (e.g. a collector's construction reset) the env chooses its
    starts as usual and the token is a placeholder, 0.

    Args:
        plan (ResetPlan): this env's rows (``plan.view(...)`` for a worker).

    Keyword Args:
        token_key (NestedKey, optional): where the planned token goes (``int64 [N, 1]``);
            ``None`` plans init states only. Defaults to ``"exploration_token"``.
        log_prob_key (NestedKey): where its log-prob goes. Defaults to
            ``"exploration_token_log_prob"``.
        num_tokens (int, optional): ``K``, for the observation spec (needed with a token).
        task_key, init_key (NestedKey): the ids the env reports, checked after the reset.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_extoken.envs import LiberoLikeEnv
        >>> plan = ResetPlan(4)
        >>> env = TransformedEnv(LiberoLikeEnv("spatial", num_envs=4, group_repeats=2),
        ...                      PlannedResets(plan, num_tokens=3))
        >>> plan.write(task=[1, 1, 4, 4], init=[9, 9, 2, 2], token=[0, 0, 2, 2])
        >>> td = env.reset()
        >>> td["task_id"].flatten().tolist(), td["exploration_token"].flatten().tolist()
        ([1, 1, 4, 4], [0, 0, 2, 2])
    """

    def __init__(
        self,
        plan: ResetPlan,
        *,
        token_key: NestedKey | None = "exploration_token",
        log_prob_key: NestedKey = "exploration_token_log_prob",
        num_tokens: int | None = None,
        task_key: NestedKey = "task_id",
        init_key: NestedKey = "init_id",
    ) -> None:
        if not isinstance(plan, ResetPlan):
            raise TypeError(f"PlannedResets needs a ResetPlan, got {type(plan).__name__}.")
        if token_key is not None and num_tokens is None:
            raise ValueError("PlannedResets with a token_key needs num_tokens (K) for its spec.")
        out = [] if token_key is None else [token_key, log_prob_key]
        super().__init__(in_keys=[], out_keys=out)
        self.plan = plan
        self.token_key, self.log_prob_key = token_key, log_prob_key
        self.num_tokens = None if num_tokens is None else check_int("num_tokens", num_tokens)
        self.task_key, self.init_key = task_key, init_key
        self._pending = False

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase | None:
        full = tensordict is None or tensordict.get("_reset", None) is None
        # every full reset after a write starts from the plan: a worker's construction
        # reset may come before or after the first write, a collection's reset comes after
        self._pending = full and self.plan.version > 0
        if self._pending:
            base = _base_env(self.container)
            if not hasattr(base, "set_reset_targets"):
                raise TypeError(f"PlannedResets needs a base env with set_reset_targets(task_ids, "
                                f"init_ids); {type(base).__name__} has none.")
            base.set_reset_targets(self.plan.task.clone(), self.plan.init.clone())
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        if self._pending:
            self._pending = False
            for key, want in ((self.task_key, self.plan.task), (self.init_key, self.plan.init)):
                got = tensordict_reset.get(key, None)
                if got is not None and not torch.equal(got.reshape(-1).cpu(), want):
                    raise RuntimeError(
                        f"PlannedResets: the env started {key!r} {got.reshape(-1).tolist()[:8]}"
                        f"... but the plan says {want.tolist()[:8]}...: the base env ignored "
                        "its reset targets.")
        if self.token_key is not None:
            token = self.plan.token.clone()
            if self.plan.version == 0:
                # a reset before any plan (a collector's construction): a placeholder token
                token = token.clamp_min(0)
            elif bool((token < 0).any()):
                raise ValueError("PlannedResets writes tokens, but the plan holds none (-1): "
                                 "write the plan with token=... before the reset.")
            shape = (*tensordict_reset.batch_size, 1)
            device = tensordict_reset.device
            tensordict_reset.set(self.token_key, token.reshape(shape).to(device))
            tensordict_reset.set(self.log_prob_key,
                                 self.plan.log_prob.clone().reshape(shape).to(device))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase):
        if self.token_key is not None:
            carry_token(tensordict, next_tensordict, (self.token_key, self.log_prob_key))
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        if self.token_key is None:
            return observation_spec
        return token_observation_spec(observation_spec, self.num_tokens, self.token_key,
                                      self.log_prob_key)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(plan={self.plan!r}, token_key={self.token_key!r})"
