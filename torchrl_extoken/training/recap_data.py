"""RECAP's growing dataset: demos and every iteration's rollouts, one row per decision.

:class:`RecapDataset` is a TorchRL :class:`~torchrl.data.ReplayBuffer` on a
:class:`~torchrl.data.LazyMemmapStorage`, so the rows live on disk (memory-mapped), not in
the trainer's memory. A row is one decision (one action chunk):

===================================  =========================================================
entry                                what
===================================  =========================================================
``("observation", "state")``         the state at the decision ``[S]``
``"task_id"``, ``"exploration_token"``  ``[1]`` each; the token is ``-1`` when there is none
``"action"``, ``"action_is_pad"``    the chunk ``[H, A]``; chunk steps never executed (past an
                                     episode's end) are padding
``"success"``                        the episode's success (bool)
``"steps_to_end"``                   env steps from the decision to the episode's end
``"success_to_go"``                  ``success * gamma ** steps_to_end``, the value target
``"episode"``, ``"iteration"``       provenance: a running episode id; ``0`` for demos, ``i``
                                     for the rollouts of RECAP iteration ``i``
``"source"``                         ``0`` demo, ``1`` rollout
``"advantage"``,                     the latest labels (:meth:`set_labels`): the advantage
``"advantage_indicator"``            ``success_to_go - V`` and ``I = [advantage > eps]``
                                     (``-1`` until labelled)
===================================  =========================================================

**Saving is atomic and loading runs no code.** :meth:`save` writes the rows as a
memory-mapped TensorDict (``rows/``) with a manifest (each file's size and SHA-256, each
column's shape and dtype, the row count) into a temporary folder and renames it into place;
a cut while saving leaves the previous dump whole and a stray temporary folder that the next
:meth:`save` or :meth:`clean` removes. :meth:`load` checks the manifest and refuses a dump
that does not match it, naming the file. TorchRL's ``ReplayBuffer.dumps`` / ``loads`` are
not used: ``loads`` unpickles the buffer's ``prefetch.pkl`` and its storage checkpointer
opens the memory maps with ``allow_pickle=True``, and the rows are the dataset's whole
state (the default sampler and a writer that never wraps hold nothing else).
:func:`train_recap` writes a new dump at each phase and names it in its (also atomic)
checkpoint, so the checkpoint never points at a dataset it did not see complete.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, ReplayBuffer
from torchrl.data.vla.schema import ACTION_IS_PAD_KEY, ACTION_KEY, STATE_KEY

from ..manifest import BadDumpError, check_manifest, read_tensordict, write_manifest
from ..validation import MissingKeyError
from .grpo_envs import ENV_STEPS_KEY
from .warmup import chunk_dataset

__all__ = ["RecapDataset", "success_to_go", "rollout_rows", "demo_rows", "SOURCE_DEMO",
           "SOURCE_ROLLOUT"]

SOURCE_DEMO, SOURCE_ROLLOUT = 0, 1
_META = "recap_dataset.json"
_ROWS = "rows"
_TOKEN = "exploration_token"
_COLUMNS = (STATE_KEY, "task_id", _TOKEN, ACTION_KEY, ACTION_IS_PAD_KEY, "success",
            "steps_to_end", "success_to_go", "episode", "iteration", "source", "advantage",
            "advantage_indicator")


def success_to_go(success: torch.Tensor, steps_to_end: torch.Tensor, gamma: float) -> torch.Tensor:
    """The Monte-Carlo value target of a decision: ``success * gamma ** steps_to_end``.

    Args:
        success (torch.Tensor): the episode's success, bool or float.
        steps_to_end (torch.Tensor): env steps from the decision to the episode's end.
        gamma (float): discount per env step, in ``(0, 1]``.

    Example:
        >>> success_to_go(torch.tensor([True, True, False]), torch.tensor([0, 2, 1]), 0.5)
        tensor([1.0000, 0.2500, 0.0000])
    """
    if not 0.0 < float(gamma) <= 1.0:
        raise ValueError(f"gamma must be in (0, 1], got {gamma}.")
    return success.float() * float(gamma) ** steps_to_end.float()


def _finish(rows: dict, n: int, gamma: float) -> TensorDict:
    rows["success_to_go"] = success_to_go(rows["success"], rows["steps_to_end"], gamma)
    rows["advantage"] = torch.zeros(n)
    rows["advantage_indicator"] = torch.full((n, 1), -1, dtype=torch.long)
    return TensorDict(rows, batch_size=[n])


def demo_rows(demos, chunk_size: int, *, tokens=None, gamma: float, episode_offset: int = 0,
              every: int | None = None) -> TensorDict:
    """The dataset rows of a demo set: its successful demos, one row per decision.

    Args:
        demos: a :class:`~torchrl_extoken.envs.dataset.DemoDataset` (or its TensorDict).
        chunk_size (int): ``H``.

    Keyword Args:
        tokens (TokenBook or torch.Tensor, optional): the demos' tokens (see
            :func:`~torchrl_extoken.training.chunk_dataset`); none: token ``-1``.
        gamma (float): discount per env step.
        episode_offset (int): the first episode id.
        every (int, optional): a row every ``every`` env steps of a demo (default
            ``chunk_size``: a demo's decisions, as a rollout of the chunk policy has them;
            the warm-up's every-step samples would outnumber the rollouts eight to one);
            ``1`` keeps every step.

    Returns:
        a TensorDict of the rows (see the module docstring).

    Example:
        >>> rows = demo_rows(demos, 8, tokens=book, gamma=0.99)  # doctest: +SKIP
    """
    td = getattr(demos, "td", demos)
    # the TensorDict, not the DemoDataset: no instruction strings (a memory map holds
    # tensors; the trainer adds the instructions from the task ids where a policy reads them)
    samples = chunk_dataset(td, chunk_size, tokens=tokens, include_image=False)
    every = chunk_size if every is None else every
    if int(every) < 1:
        raise ValueError(f"every must be >= 1, got {every}.")
    samples = samples[samples["t"] % int(every) == 0]
    n = samples.batch_size[0]
    demo = samples["demo_index"]
    token = samples.get(_TOKEN, None)
    rows = {
        STATE_KEY: samples[STATE_KEY], "task_id": samples["task_id"],
        _TOKEN: torch.full((n, 1), -1, dtype=torch.long) if token is None else token,
        ACTION_KEY: samples[ACTION_KEY], ACTION_IS_PAD_KEY: samples[ACTION_IS_PAD_KEY],
        "success": torch.ones(n, dtype=torch.bool),  # chunk_dataset keeps successful demos
        "steps_to_end": td["length"][demo].long() - samples["t"].long(),
        "episode": demo.long() + int(episode_offset),
        "iteration": torch.zeros(n, dtype=torch.long),
        "source": torch.full((n,), SOURCE_DEMO, dtype=torch.long),
    }
    return _finish(rows, n, gamma)


def rollout_rows(batch: TensorDictBase, *, iteration: int, gamma: float,
                 episode_offset: int = 0, token_key=_TOKEN,
                 traj_key=("collector", "traj_ids")) -> TensorDict:
    """The dataset rows of a collected batch of whole episodes (one per decision).

    Args:
        batch (TensorDictBase): a flat batch of decisions of whole trajectories, as the
            GRPO collectors yield (``("next", "done")``, ``("next", "success")``,
            ``("next", "env_steps")``, the trajectory ids).

    Keyword Args:
        iteration (int): the RECAP iteration that collected it.
        gamma (float): discount per env step.
        episode_offset (int): the first episode id.
        token_key, traj_key (NestedKey): the batch's entries.

    Returns:
        a TensorDict of the rows (see the module docstring).

    Example:
        >>> rows = rollout_rows(batch, iteration=1, gamma=0.99)  # doctest: +SKIP
    """
    flat = batch.reshape(-1)
    for key in (("next", "done"), ("next", "success"), ("next", ENV_STEPS_KEY), traj_key,
                STATE_KEY, "task_id", ACTION_KEY):
        if flat.get(key, None) is None:
            raise MissingKeyError(f"The collected batch has no {key!r} entry: RECAP needs "
                                  "whole episodes from the GRPO collectors (make_grpo_collector).")
    n = flat.batch_size[0]
    traj = flat.get(traj_key).reshape(-1).long()
    done = flat.get(("next", "done")).reshape(-1)
    steps = flat.get(("next", ENV_STEPS_KEY)).reshape(-1).long()  # cumulative, after each decision
    succ = flat.get(("next", "success")).reshape(-1)
    new = torch.ones(n, dtype=torch.bool)
    new[1:] = traj[1:] != traj[:-1]
    episode = torch.cumsum(new.long(), 0) - 1
    # per episode: its env steps and success at its last decision
    if n == 0:
        raise ValueError("The collected batch is empty.")
    last = torch.zeros(int(episode.max()) + 1, dtype=torch.long).scatter_reduce_(
        0, episode, torch.arange(n), reduce="amax", include_self=False)
    if not bool(done[last].all()):
        raise ValueError("The collected batch holds an unfinished episode: RECAP labels "
                         "whole episodes (collect with reset_at_each_iter, trajs_per_batch).")
    total = steps[last][episode]
    before = torch.where(new, torch.zeros_like(steps), torch.roll(steps, 1))
    action = flat.get(ACTION_KEY)
    executed = (steps - before).clamp(min=1)
    pad = torch.arange(action.shape[-2])[None, :] >= executed[:, None]
    token = flat.get(token_key, None)
    rows = {
        STATE_KEY: flat.get(STATE_KEY).float(),
        "task_id": flat.get("task_id").reshape(n, 1).long(),
        _TOKEN: (torch.full((n, 1), -1, dtype=torch.long) if token is None
                 else token.reshape(n, 1).long()),
        ACTION_KEY: action.float(), ACTION_IS_PAD_KEY: pad,
        "success": succ.bool()[last][episode],
        "steps_to_end": total - before,
        "episode": episode + int(episode_offset),
        "iteration": torch.full((n,), int(iteration), dtype=torch.long),
        "source": torch.full((n,), SOURCE_ROLLOUT, dtype=torch.long),
    }
    return _finish(rows, n, gamma)


class RecapDataset:
    """RECAP's dataset: a :class:`~torchrl.data.ReplayBuffer` on a ``LazyMemmapStorage``.

    Args:
        capacity (int): the most rows it will hold (demos plus every iteration's
            rollouts); the memory map is sized once.

    Keyword Args:
        gamma (float): discount per env step of the value targets. Defaults to ``0.99``.
        scratch_dir (path, optional): where the live memory map lives (default: a
            temporary folder of the storage's own).

    Example:
        >>> ds = RecapDataset(10_000, gamma=0.99)
        >>> ds.add(demo_rows(demos, 8, tokens=book, gamma=0.99))  # doctest: +SKIP
        >>> ds.save("out/dataset-0001")  # doctest: +SKIP
        >>> ds = RecapDataset.load("out/dataset-0001", 10_000, gamma=0.99)  # doctest: +SKIP
    """

    def __init__(self, capacity: int, *, gamma: float = 0.99, scratch_dir=None) -> None:
        if int(capacity) < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}.")
        success_to_go(torch.ones(1), torch.zeros(1), gamma)  # validates gamma
        self.capacity, self.gamma = int(capacity), float(gamma)
        self.buffer = ReplayBuffer(storage=LazyMemmapStorage(
            self.capacity, scratch_dir=None if scratch_dir is None else str(scratch_dir)))

    def __len__(self) -> int:
        return len(self.buffer)

    @property
    def num_episodes(self) -> int:
        """Episodes held (the next episode id)."""
        return 0 if len(self) == 0 else int(self.buffer[:]["episode"].max()) + 1

    def add(self, rows: TensorDictBase) -> None:
        """Appends rows (from :func:`demo_rows` or :func:`rollout_rows`)."""
        missing = [k for k in _COLUMNS if rows.get(k, None) is None]
        if missing:
            raise MissingKeyError(f"RECAP dataset rows need {missing}: build them with "
                                  "demo_rows or rollout_rows (a dataset without success "
                                  "entries cannot be labelled).")
        if len(self) + rows.batch_size[0] > self.capacity:
            raise ValueError(f"Adding {rows.batch_size[0]} rows to {len(self)} exceeds the "
                             f"dataset's capacity of {self.capacity}.")
        self.buffer.extend(rows.select(*_COLUMNS))

    def data(self) -> TensorDict:
        """Every row, as an in-memory TensorDict (a copy)."""
        if len(self) == 0:
            raise ValueError("The RECAP dataset is empty.")
        return self.buffer[:].clone()

    def set_labels(self, advantage: torch.Tensor, indicator: torch.Tensor) -> None:
        """Writes the rows' latest advantages and indicators (one per row)."""
        n = len(self)
        if advantage.shape != (n,) or indicator.reshape(-1).shape != (n,):
            raise ValueError(f"Expected one advantage and one indicator per row ({n}), got "
                             f"{list(advantage.shape)} and {list(indicator.shape)}.")
        rows = self.buffer[:].clone()  # a copy: the storage is written from it, not aliased
        rows.set_("advantage", advantage.float())
        rows.set_("advantage_indicator", indicator.reshape(n, 1).long())
        # set_cursor=False: an overwrite of the rows held, not new rows
        self.buffer.storage.set(torch.arange(n), rows, set_cursor=False)

    def save(self, path) -> Path:
        """Dumps the rows to ``path`` atomically (a temporary folder renamed into place).

        ``path`` must not exist yet (each phase writes a new dump). The folder holds
        ``recap_dataset.json`` (capacity, gamma, rows), ``rows/`` (a memory-mapped
        TensorDict) and ``manifest.json`` over both.
        """
        path = Path(path)
        if path.exists():
            raise FileExistsError(f"{str(path)!r} exists: a RECAP dataset dump is written once.")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
        try:
            if len(self):
                self.buffer[:].memmap(tmp / _ROWS, copy_existing=True)
            (tmp / _META).write_text(json.dumps({"capacity": self.capacity, "gamma": self.gamma,
                                                 "rows": len(self)}))
            write_manifest(tmp, rows=len(self), what="RECAP dataset")
            os.replace(tmp, path)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return path

    @classmethod
    def load(cls, path, capacity: int, *, gamma: float = 0.99) -> RecapDataset:
        """A dataset restored from a :meth:`save` dump, in a memory map of ``capacity`` rows.

        Raises:
            FileNotFoundError: if ``path`` holds no dump.
            BadDumpError: naming the file, if the dump does not match its manifest (a file
                missing, added, truncated or overwritten), holds pickled or non-tensor
                entries, or its columns are not the dataset's. Nothing is unpickled.
            ValueError: if the dump's ``gamma`` is not ``gamma``.
        """
        path = Path(path)
        if not (path / _META).is_file():
            raise FileNotFoundError(f"{str(path)!r} holds no RECAP dataset dump "
                                    "(RecapDataset.save writes one).")
        manifest = check_manifest(path, what="RECAP dataset")
        meta = json.loads((path / _META).read_text())
        if meta.get("gamma") != float(gamma):
            raise ValueError(f"The dump at {str(path)!r} holds targets discounted with gamma="
                             f"{meta.get('gamma')}, not {gamma}.")
        n = manifest["rows"]
        out = cls(max(int(capacity), n), gamma=gamma)
        if n == 0:
            return out
        rows = read_tensordict(path / _ROWS, what="RECAP dataset")
        found = set(rows.keys(include_nested=True, leaves_only=True))
        if rows.batch_size != (n,) or meta.get("rows") != n or found != set(_COLUMNS):
            raise BadDumpError(
                f"The RECAP dataset at {str(path)!r} holds {list(rows.batch_size)} rows of "
                f"{sorted(map(str, found))}; its manifest says {n} rows of "
                f"{sorted(map(str, _COLUMNS))}.")
        out.add(rows)
        return out

    @staticmethod
    def clean(folder, keep) -> None:
        """Removes the dumps (``dataset-*``) and temporary folders in ``folder`` but ``keep``."""
        keep = {Path(k).name for k in ([keep] if isinstance(keep, str | Path) else keep)}
        for p in Path(folder).glob("*dataset-*"):
            if p.name not in keep and p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
