"""A learned value baseline for GRPO's policy update: per-decision GAE instead of the group mean.

GRPO gives every decision of a trajectory the same advantage, ``(R - mean) / std`` over
its group: the success of the whole episode, credited to each of its ~14 decisions and to
every bit of exploration noise in them. :class:`GAEBaseline` replaces it with PPO's
per-decision credit: a value ``V(s)`` (TorchRL's :class:`~torchrl.modules.ValueOperator`
around :class:`~torchrl_extoken.modules.SuccessValueNet`, a success probability) and
TorchRL's :class:`~torchrl.objectives.value.GAE` over the collected batch, so a decision is
credited with what followed it, against what was expected from where it started. The
discount ``gamma`` (per decision) also makes a sooner success worth more: on the embedded
suite, where every failure is a timeout (``benchmarks/rl_diagnosis.py``), that is a signal
the binary group return does not carry.

Every group is kept (an all-fail group still says where the value was too hopeful), and
the advantages are normalised over the batch (PPO's convention). The value is fitted each
step on the step's lambda-returns (mean squared error, its own Adam), after the advantages
are computed: the policy update of a step never sees a value fitted to its own batch.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> baseline = GAEBaseline(state_dim=31, num_tasks=10, seed=0)
    >>> n = 6  # two trajectories of 3 decisions; the second one succeeds
    >>> batch = TensorDict({
    ...     ("observation", "state"): torch.zeros(n, 31),
    ...     "task_id": torch.zeros(n, 1, dtype=torch.long),
    ...     "next": {("observation", "state"): torch.zeros(n, 31),
    ...              "task_id": torch.zeros(n, 1, dtype=torch.long),
    ...              "reward": torch.tensor([[0.], [0.], [0.], [0.], [0.], [1.]]),
    ...              "done": torch.tensor([[0], [0], [1], [0], [0], [1]]).bool(),
    ...              "terminated": torch.tensor([[0], [0], [1], [0], [0], [1]]).bool()},
    ... }, [n])
    >>> out = baseline.advantages(batch)
    >>> out["advantage"].shape, bool(out["advantage"][5] > out["advantage"][2])
    (torch.Size([6, 1]), True)
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers import SamplerWithoutReplacement
from torchrl.objectives.value import GAE

from ..modules.value import make_success_value

__all__ = ["GAEBaseline", "make_decision_buffer"]


def make_decision_buffer(capacity: int, *, minibatch_size: int) -> ReplayBuffer:
    """A one-step buffer of decisions that already carry their ``"advantage"``.

    Like :func:`~torchrl_extoken.objectives.make_grpo_buffer` without the ``MCAdvantage``
    write path: reads sample decisions without replacement, epoch after epoch.

    Example:
        >>> make_decision_buffer(100, minibatch_size=10).batch_size
        10
    """
    return ReplayBuffer(storage=LazyTensorStorage(int(capacity)),
                        sampler=SamplerWithoutReplacement(drop_last=False),
                        batch_size=int(minibatch_size))


class GAEBaseline:
    """A value function and GAE advantages for :func:`~torchrl_extoken.training.train_grpo`.

    Args:
        state_dim (int): the state size.
        num_tasks (int): the task table of the value (the env's task ids).

    Keyword Args:
        num_tokens (int): ``K`` when the policy reads a token (the value reads it too);
            ``0`` (default) otherwise.
        gamma (float): discount per decision. Defaults to ``0.99``.
        lmbda (float): GAE's lambda. Defaults to ``0.95``.
        lr (float): the value's Adam learning rate. Defaults to ``1e-3``.
        epochs (int): passes over a step's decisions when fitting. Defaults to ``4``.
        minibatch_size (int): decisions per value step. Defaults to ``256``.
        seed (int, optional): seeds the value's initial weights.

    Example:
        >>> GAEBaseline(state_dim=31, num_tasks=10, seed=0).gamma
        0.99
    """

    def __init__(self, state_dim: int, num_tasks: int, *, num_tokens: int = 0,
                 gamma: float = 0.99, lmbda: float = 0.95, lr: float = 1e-3, epochs: int = 4,
                 minibatch_size: int = 256, seed: int | None = None) -> None:
        for name, value in (("gamma", gamma), ("lmbda", lmbda)):
            if not 0.0 < float(value) <= 1.0:
                raise ValueError(f"{name} must be in (0, 1], got {value!r}.")
        if not float(lr) > 0 or int(epochs) < 1 or int(minibatch_size) < 1:
            raise ValueError(f"lr must be > 0 and epochs, minibatch_size >= 1, got lr={lr!r}, "
                             f"epochs={epochs!r}, minibatch_size={minibatch_size!r}.")
        self.gamma, self.lmbda = float(gamma), float(lmbda)
        self.epochs, self.minibatch_size = int(epochs), int(minibatch_size)
        self.value = make_success_value(state_dim, num_tasks, num_tokens, seed=seed)
        self.optim = torch.optim.Adam(self.value.parameters(), lr=float(lr))
        # TorchRL's GAE over one flat batch of concatenated trajectories (done resets it)
        self.estimator = GAE(gamma=self.gamma, lmbda=self.lmbda, value_network=self.value,
                             average_gae=False, time_dim=0, deactivate_vmap=True)

    def advantages(self, batch: TensorDictBase) -> TensorDictBase:
        """Writes ``"advantage"`` (normalised over the batch) and ``"value_target"``.

        Args:
            batch: a flat ``[N]`` batch of whole trajectories in order, with ``("next",
                "reward")``, ``("next", "done")`` and ``("next", "terminated")``.

        Returns:
            ``batch``, with ``"advantage"`` ``[N, 1]``, ``"value_target"`` ``[N, 1]`` and
            ``"state_value"``.
        """
        # the horizon is part of the task: a timeout ends the episode with nothing left to
        # gain, so GAE must not bootstrap past it (the state does not hold the time left)
        batch.set(("next", "terminated"), batch.get(("next", "done")).clone())
        with torch.no_grad():
            self.estimator(batch)
        adv = batch.get("advantage")
        if not bool(torch.isfinite(adv).all()):
            raise FloatingPointError("GAE produced a non-finite advantage: check the rewards "
                                     "and the value's inputs.")
        std = adv.std()
        batch.set("advantage", (adv - adv.mean()) / std.clamp_min(1e-6))
        return batch

    def fit(self, batch: TensorDictBase, generator: torch.Generator | None = None) -> dict:
        """Fits the value to the batch's ``"value_target"``; returns its mean loss.

        Args:
            batch: what :meth:`advantages` returned.
            generator (torch.Generator, optional): orders the minibatches (seeded by the
                trainer, so a step is a pure function of its seed).

        Returns:
            ``{"value/loss": float, "value/mean": float}``.
        """
        target = batch.get("value_target").detach()
        n = batch.batch_size[0]
        losses = []
        for _ in range(self.epochs):
            order = torch.randperm(n, generator=generator)
            for start in range(0, n, self.minibatch_size):
                idx = order[start:start + self.minibatch_size]
                mb = batch[idx].exclude("state_value").clone()
                pred = self.value(mb).get("state_value")
                loss = torch.nn.functional.mse_loss(pred, target[idx])
                self.optim.zero_grad(set_to_none=True)
                loss.backward()
                self.optim.step()
                losses.append(float(loss.detach()))
        return {"value/loss": float(sum(losses) / len(losses)),
                "value/mean": float(batch.get("state_value").mean())}

    def state_dict(self) -> dict:
        """The value's and its optimiser's state, for checkpoints."""
        return {"value": self.value.state_dict(), "optim": self.optim.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        """Restores :meth:`state_dict`."""
        self.value.load_state_dict(state["value"])
        self.optim.load_state_dict(state["optim"])
