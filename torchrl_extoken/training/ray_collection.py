"""GRPO collection on Ray: TorchRL's ``RayCollector`` over the trainer's env factories.

``GRPOConfig(collector="ray")`` runs one remote TorchRL
:class:`~torchrl.collectors.Collector` per worker (a Ray actor), each stepping the same
:class:`~torchrl_extoken.training.grpo_envs.GRPOEnvFactory` env that
``multisync`` workers step, so every worker holds whole GRPO groups. Point the same run
at a cluster with ``GRPOConfig(ray_address="ray://head:10001")`` (or call
``ray.init(address=...)`` yourself first); without either, a local instance with
``num_workers`` CPUs starts.

Four things differ from :class:`~torchrl.collectors.distributed.RayCollector` as it ships,
and :class:`GRPORayCollector` does them:

* **Whole-trajectory batches are concatenated, not stacked.** RayCollector's synchronous
  iterator ``torch.stack``-s the workers' batches, which needs equal frame counts; a
  worker that returns ``trajs_per_batch`` whole episodes returns as many frames as its
  episodes lasted, so the batches differ in length. Concatenation keeps them whole.
* **Weights travel through Ray's object store.** RayCollector's default
  ``RayWeightSyncScheme`` opens a torch.distributed Gloo group between the trainer and
  the actors, whose rendezvous can time out with the actors up and idle. The trainer
  instead ``ray.put``-s its weights once per
  step and every remote collector loads them into its policy (``__ray_call__``), which
  works on one machine and across nodes alike.
* **Trajectory ids stay unique.** Each remote collector numbers its trajectories from
  0; the gathered batch shifts every worker's ids past the previous workers'.
* **The step's reset plan travels to the workers.** ``multisync`` workers read the plan
  (init states, tokens; :class:`~torchrl_extoken.transforms.ResetPlan`) from shared
  memory; Ray actors may sit on other machines, so each step the trainer's plan rows are
  sent to every worker before it collects.

A worker that dies (its actor process killed, its node lost) raises
:class:`~torchrl_extoken.training.watchdog.WorkerDiedError` naming the worker and its
pid, instead of a Ray traceback: at once where the trainer waits on it, and within the
:class:`~torchrl_extoken.training.watchdog.WorkerWatchdog`'s poll wherever else the
trainer is (the watchdog watches the workers of this node through :attr:`GRPORayCollector.procs`,
as it watches MultiSync's). A worker that lives but never answers raises
:class:`~torchrl_extoken.training.watchdog.CollectionTimeoutError` naming what was waited
for: every ``ray.get`` has a timeout (:data:`RAY_CALL_TIMEOUT_S` for a weight, plan or seed
call, :data:`~torchrl_extoken.training.watchdog.COLLECT_TIMEOUT_S` for a collection).
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import torch
from tensordict import TensorDict
from torchrl.collectors import Collector

from ..transforms import PlannedResets, ResetPlan
from .grpo_config import GRPOConfig
from .grpo_envs import env_transforms, grpo_env_factories
from .watchdog import COLLECT_TIMEOUT_S, CollectionTimeoutError, WorkerDiedError

__all__ = ["GRPORayCollector", "RayWorkerProcess", "make_ray_collector", "init_ray",
           "RAY_CALL_TIMEOUT_S"]

#: the longest a weight, plan or seed call to a Ray worker may wait for its answer
RAY_CALL_TIMEOUT_S = 600.0

_TRAJ_KEY = ("collector", "traj_ids")
#: frames without end: the trainer stops the iteration, not a frame budget
_NO_FRAME_LIMIT = 1 << 62


def _import_ray():
    try:
        import ray
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError("collector='ray' needs Ray: pip install 'torchrl-extoken[ray]' "
                          "(ray>=2.60).") from err
    return ray


def init_ray(address: str | None = None, num_cpus: int | None = None) -> None:
    """Connects this process to Ray, unless it already is.

    Args:
        address (str, optional): a running cluster (``"auto"``, ``"ray://head:10001"``);
            ``None`` starts a local instance.
        num_cpus (int, optional): CPUs of a local instance (ignored with ``address``).

    Example:
        >>> init_ray(num_cpus=2)  # doctest: +SKIP
    """
    ray = _import_ray()
    if ray.is_initialized():
        return
    kwargs = dict(address=address, include_dashboard=False, log_to_driver=False,
                  configure_logging=False)
    if address is None:
        kwargs["num_cpus"] = num_cpus
    ray.init(**kwargs)


def _write_worker_plan(collector: Collector, task, init, token, log_prob) -> int:
    """Runs in a Ray worker: writes its rows into its env's :class:`PlannedResets` plan."""
    for t in env_transforms(collector.env):
        if isinstance(t, PlannedResets):
            t.plan.write(task=task, init=init, token=token, log_prob=log_prob)
            return t.plan.version
    raise RuntimeError("The Ray worker's env has no PlannedResets transform to plan.")


def _worker_identity(collector: Collector) -> tuple[int, str]:
    """Runs in a Ray worker: its pid and its node's id."""
    import ray

    return os.getpid(), ray.get_runtime_context().get_node_id()


class RayWorkerProcess:
    """A Ray worker as a :class:`~torchrl_extoken.training.watchdog.WorkerWatchdog` sees
    it: ``pid``, ``exitcode`` (unknown: ``None``), ``is_alive()`` and ``kill()``.

    A worker on another node cannot be seen from here: it reads as alive, and its death
    surfaces where the trainer waits on it (``ray.get`` raises ``RayActorError``).

    Args:
        actor: the worker's Ray actor handle.
        pid (int): its process id.
        local (bool): it runs on this process's node.

    Example:
        >>> [p.is_alive() for p in collector.procs]  # doctest: +SKIP
        [True, True]
    """

    exitcode = None

    def __init__(self, actor, pid: int, *, local: bool):
        self.actor, self.pid, self.local = actor, int(pid), bool(local)

    def is_alive(self) -> bool:
        """Whether the worker's process runs (a process of this node reaped or a zombie:
        dead)."""
        if not self.local:
            return True
        try:
            with open(f"/proc/{self.pid}/stat") as f:
                return f.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
        except FileNotFoundError:
            return False
        except OSError:  # no /proc: ask the kernel
            try:
                os.kill(self.pid, 0)
            except ProcessLookupError:
                return False
            except PermissionError:
                pass
            return True

    def kill(self) -> None:
        """Kills the worker's actor."""
        _import_ray().kill(self.actor, no_restart=True)


def _load_weights(collector: Collector, weights) -> None:
    """Runs in a Ray worker: the trainer's weights into its policy."""
    with torch.no_grad():
        TensorDict.from_module(collector.policy).update_(weights)


def _policy_weights(collector: Collector):
    return TensorDict.from_module(collector.policy).data.clone()


class GRPORayCollector:
    """Whole GRPO groups from remote TorchRL collectors, one batch per worker per step.

    It holds a :class:`~torchrl.collectors.distributed.RayCollector` (the remote
    actors, their weight sync and seeding) and gathers each step itself (see the module
    docstring for why). Iterate it like a collector; :meth:`shutdown` stops the actors.

    Args:
        ray_collector (RayCollector): built with ``sync=True`` over
            :class:`~torchrl_extoken.training.grpo_envs.GRPOEnvFactory` envs.
        policy (nn.Module): the trainer's policy, whose weights every collection uses.

    Keyword Args:
        plan (ResetPlan, optional): the trainer's plan of every worker's rows, in worker
            order; sent to the workers whenever its version changed.

    Example:
        >>> collector = make_ray_collector(config, actor)  # doctest: +SKIP
        >>> batch = next(iter(collector))  # doctest: +SKIP
    """

    def __init__(self, ray_collector, policy, *, plan: ResetPlan | None = None,
                 timeout: float = RAY_CALL_TIMEOUT_S,
                 collect_timeout: float = COLLECT_TIMEOUT_S) -> None:
        self._ray = _import_ray()
        self.ray_collector = ray_collector
        self.policy = policy
        self.plan = plan
        self.timeout, self.collect_timeout = float(timeout), float(collect_timeout)
        self._sent_version = 0
        self._weights_sent = False
        self._workers = list(ray_collector.remote_collectors)
        self.worker_pids = [None] * len(self._workers)
        identities = self._get([w.__ray_call__.remote(_worker_identity) for w in self._workers],
                               what="its pid (at start)")
        self.worker_pids = [pid for pid, _ in identities]
        node = self._ray.get_runtime_context().get_node_id()
        #: the workers as the watchdog watches them (:class:`RayWorkerProcess`)
        self.procs = [RayWorkerProcess(w, pid, local=worker_node == node)
                      for w, (pid, worker_node) in zip(self._workers, identities, strict=True)]

    @property
    def num_workers(self) -> int:
        """Remote collectors."""
        return len(self._workers)

    def _get(self, refs: list, workers: list[int] | None = None, *, what: str,
             timeout: float | None = None) -> list:
        """``ray.get`` of one reference per worker (``workers``: their indices, default
        ``0..len(refs)-1``), each within ``timeout`` (default ``self.timeout``); a dead
        worker raises WorkerDiedError, a silent one CollectionTimeoutError naming ``what``."""
        out = []
        timeout = self.timeout if timeout is None else timeout
        for j, ref in enumerate(refs):
            i = j if workers is None else workers[j]
            try:
                out.append(self._ray.get(ref, timeout=timeout))
            except (self._ray.exceptions.GetTimeoutError,
                    self._ray.exceptions.ActorUnavailableError) as err:
                # alive but silent (Ray may lose its heartbeat first); a stalled worker
                # would hold the shutdown too
                self._ray.kill(self._workers[i], no_restart=True)
                said = "" if isinstance(err, self._ray.exceptions.GetTimeoutError) else \
                    f" Ray said: {str(err).splitlines()[0]}"
                raise CollectionTimeoutError(
                    f"ray worker {i} (pid {self.worker_pids[i]}) gave no answer to {what} "
                    f"within {timeout:g} s; the run stopped (the worker was killed).{said}",
                    what=f"ray worker {i}: {what}", seconds=timeout) from err
            except self._ray.exceptions.RayActorError as err:
                raise WorkerDiedError(
                    f"ray worker {i} (pid {self.worker_pids[i]}) died; the run stopped. "
                    f"Ray said: {str(err).splitlines()[0]}",
                    worker=i, pid=self.worker_pids[i], exitcode=None) from err
        return out

    def send_weights(self) -> None:
        """Loads this process's current policy weights into every worker."""
        ref = self._ray.put(TensorDict.from_module(self.policy).data)
        self._get([w.__ray_call__.remote(_load_weights, ref) for w in self._workers],
                  what="the policy weights")

    def update_policy_weights_(self, policy_or_weights=None) -> None:
        """TorchRL's collector call: ``policy_or_weights`` (a module or its weights,
        optional) into this process's policy, then into every worker, now.

        The next collection does not send them again.
        """
        if policy_or_weights is not None:
            weights = policy_or_weights
            if isinstance(weights, torch.nn.Module):
                weights = TensorDict.from_module(weights)
            TensorDict.from_module(self.policy).data.update_(weights.data.to("cpu"))
        self.send_weights()
        self._weights_sent = True

    def worker_weights(self, worker: int = 0):
        """The policy weights worker ``worker`` holds (a TensorDict copy)."""
        return self._get([self._workers[worker].__ray_call__.remote(_policy_weights)],
                         [worker], what="its policy weights")[0]

    def _send_plan(self) -> None:
        plan = self.plan
        if plan is None or plan.version == self._sent_version:
            return
        n = plan.num_envs // self.num_workers
        refs = []
        for w, worker in enumerate(self._workers):
            rows = plan.view(w * n, n)
            refs.append(worker.__ray_call__.remote(
                _write_worker_plan, rows.task.clone(), rows.init.clone(),
                rows.token.clone(), rows.log_prob.clone()))
        self._get(refs, what="the step's reset plan")
        self._sent_version = plan.version

    def next(self):
        """One batch: each worker's whole trajectories, concatenated in worker order."""
        if not self._weights_sent:
            self.send_weights()
        self._weights_sent = False
        self._send_plan()
        batches = [b.reshape(-1) for b in self._get(
            [w.next.remote() for w in self._workers], what="its batch of the step",
            timeout=self.collect_timeout)]
        # every remote collector numbers its trajectories from 0: shift them past the
        # previous workers' ids, so that a trajectory id names one trajectory
        offset = 0
        for b in batches:
            ids = b.get(_TRAJ_KEY)
            b.set(_TRAJ_KEY, ids + offset)
            offset += int(ids.max()) + 1 if ids.numel() else 0
        return torch.cat(batches)

    def __iter__(self) -> Iterator:
        while True:
            yield self.next()

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        """Seeds every worker's env in turn (as TorchRL's collectors do: each worker's
        seed follows from the previous one's); a dead worker raises WorkerDiedError."""
        # RayCollector.set_seed, through _get: its own ray.get would raise Ray's
        # ActorDiedError, which names no worker, when a worker dies between two steps
        for i, worker in enumerate(self._workers):
            [seed] = self._get([worker.set_seed.remote(seed, static_seed)], workers=[i],
                               what="the step's seed")
        return seed

    def shutdown(self, timeout: float | None = None) -> None:
        """Stops the remote collectors (the Ray instance stays up)."""
        try:
            self.ray_collector.shutdown(shutdown_ray=False)
        except Exception:  # noqa: BLE001 - a dead actor cannot be shut down gracefully
            for worker in self._workers:
                try:
                    self._ray.kill(worker)
                except Exception:  # noqa: BLE001
                    pass


def make_ray_collector(config: GRPOConfig, actor, *, plan: ResetPlan | None = None,
                       frames_per_worker: int) -> GRPORayCollector:
    """The ``collector="ray"`` collection of :func:`~torchrl_extoken.training.make_grpo_collector`.

    Args:
        config (GRPOConfig): the run (``num_workers`` remote collectors, ``ray_address``).
        actor: the policy; its weights are sent to the workers before every collection.

    Keyword Args:
        plan (ResetPlan, optional): the trainer's plan (``token_draw="planned"`` with
            tokens); each worker's env keeps its own copy of its rows.
        frames_per_worker (int): frames that cover one full episode of every sub-env of a
            worker.

    Returns:
        a :class:`GRPORayCollector`.

    Example:
        >>> make_ray_collector(GRPOConfig(collector="ray"), actor,
        ...                    frames_per_worker=8 * 14)  # doctest: +SKIP
    """
    from torchrl.collectors.distributed import RayCollector

    init_ray(config.ray_address, num_cpus=config.num_workers)
    W = config.num_workers
    n = config.rollouts_per_step // W
    # own_plans: a planned env keeps a plan of its own, written by _write_worker_plan
    fns = grpo_env_factories(config, actor, own_plans=True)
    ray_collector = RayCollector(
        fns, actor, frames_per_batch=frames_per_worker * W, total_frames=_NO_FRAME_LIMIT,
        sync=True, num_collectors=W, weight_sync_schemes={},  # weights: send_weights
        # RayCollector hands its own reset_at_each_iter to the remote collectors, over
        # collector_kwargs: every collection must start from the plan's fresh resets
        reset_at_each_iter=True, trajs_per_batch=n,
        remote_configs={"num_cpus": 1, "num_gpus": 0, "memory": 2 * 1024 ** 3},
        collector_kwargs=dict(traj_format="cat", auto_register_policy_transforms=False))
    return GRPORayCollector(ray_collector, actor, plan=plan if config.plans_every_start else None)
