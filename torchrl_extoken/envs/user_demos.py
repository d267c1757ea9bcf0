"""Demos from the user's data: their own trajectories, or any scripted policy run through
an env that meets the GRPO env contract.

Both routes write the demo layout of docs/CONTRACTS.md ("Demo dataset"), so token fitting
(:func:`~torchrl_extoken.tokens.fit_tokens`), the warm-up and the selector's warm-up take
them as they take the embedded experts' demos. What the layout needs from a state vector
(the end effector, the gripper, the objects, optionally a goal) is the user's
:class:`StateLayout`; the behaviour mode of a demo is unknown (``-1``) unless given.

* :func:`demos_from_trajectories`: a list of dicts or TensorDicts, one per trajectory,
  with ``"observation"`` ``[T + 1, S]`` (or ``("observation", "state")``), ``"action"``
  ``[T, A]``, ``"task_id"``, and optionally ``"init_id"``, ``"success"``, ``"mode"``;
* :func:`collect_demos`: ``policy(observation, task_id) -> action`` rolled out through
  the env of a :class:`~.spec.GRPOEnvSpec` (or a built env), from given init states, with
  documented Gaussian action noise.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import os
from collections.abc import Callable, Mapping, Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from ..progress import progress_bar
from ..validation import check_int
from .contract import require_reset_targets
from .dataset import FORMAT_VERSION, DemoDataset

__all__ = ["StateLayout", "demos_from_trajectories", "collect_demos", "ScriptedPolicy"]

#: ``policy(observation [S] float32 numpy, task_id int) -> action [A]``
ScriptedPolicy = Callable[[np.ndarray, int], np.ndarray]


def _check_slice(name: str, value, state_dim: int | None = None, width: int | None = None):
    if not isinstance(value, slice) or value.start is None or value.stop is None:
        raise TypeError(f"StateLayout.{name} must be a slice with start and stop (e.g. "
                        f"slice(0, 3)), got {value!r}.")
    size = value.stop - value.start
    if width is not None and size != width:
        raise ValueError(f"StateLayout.{name} must cover {width} state entries, got {value!r} "
                         f"({size}).")
    if state_dim is not None and not 0 <= value.start < value.stop <= state_dim:
        raise ValueError(f"StateLayout.{name}={value!r} lies outside the state vector of "
                         f"{state_dim} entries.")


@dataclasses.dataclass(frozen=True)
class StateLayout:
    """Where the demo layout's entries sit in a state vector.

    Args:
        ee (slice): the end-effector position, 3 entries.
        gripper (slice): the gripper opening, 1 entry.
        objects (sequence of slice): one 3-entry position per manipulated object (may be
            empty).
        goal (slice, optional): a goal position, 3 entries; the task frame's x axis then
            points from the first object's start (or the end effector's) to it.

    The task frame of a demo (``frame_origin``, ``frame_yaw``): its origin is the first
    object's start (the end effector's with no object), its heading the direction to the
    goal in the table plane (``0`` without a goal). Trajectory encoders read paths in it.

    Example:
        >>> layout = StateLayout(ee=slice(0, 3), gripper=slice(3, 4), objects=[slice(4, 7)],
        ...                      goal=slice(36, 39))
        >>> layout.split(torch.zeros(2, 5, 39))["object_pos"].shape
        torch.Size([2, 5, 1, 3])
    """

    ee: slice
    gripper: slice
    objects: tuple[slice, ...] = ()
    goal: slice | None = None

    def __post_init__(self):
        object.__setattr__(self, "objects", tuple(self.objects))
        _check_slice("ee", self.ee, width=3)
        _check_slice("gripper", self.gripper, width=1)
        for i, o in enumerate(self.objects):
            _check_slice(f"objects[{i}]", o, width=3)
        if self.goal is not None:
            _check_slice("goal", self.goal, width=3)

    def check(self, state_dim: int) -> None:
        """Raises a ``ValueError`` naming a slice that does not fit ``state_dim``."""
        for name, value in (("ee", self.ee), ("gripper", self.gripper), ("goal", self.goal),
                            *((f"objects[{i}]", o) for i, o in enumerate(self.objects))):
            if value is not None:
                _check_slice(name, value, state_dim)

    def split(self, states: torch.Tensor) -> dict:
        """The per-step entries of ``states`` ``[..., T, S]``: ``ee_pos``, ``gripper``,
        ``object_pos`` ``[..., T, n_objects, 3]``."""
        objects = ([states[..., o] for o in self.objects] if self.objects
                   else [states[..., self.ee].new_zeros(*states.shape[:-1], 3)])
        return {"ee_pos": states[..., self.ee].clone(),
                "gripper": states[..., self.gripper].clone(),
                "object_pos": torch.stack(objects, dim=-2)}

    def frame(self, first: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(origin [n, 3], yaw [n])`` of the task frame from first states ``[n, S]``."""
        origin = first[:, self.objects[0] if self.objects else self.ee].clone()
        if self.goal is None:
            return origin, torch.zeros(first.shape[0])
        heading = first[:, self.goal] - origin
        return origin, torch.atan2(heading[:, 1], heading[:, 0])


def _get(traj, key, default=None):
    if isinstance(traj, TensorDictBase):
        return traj.get(key, default)
    if isinstance(key, tuple):
        value = traj
        for k in key:
            if not isinstance(value, Mapping) or k not in value:
                return default
            value = value[k]
        return value
    return traj.get(key, default)


def _scalar(value):
    """A one-element integer tensor or array as a Python int; anything else as given."""
    if isinstance(value, torch.Tensor) and value.numel() == 1 and not value.is_floating_point():
        return value.item()
    if isinstance(value, np.ndarray) and value.size == 1 and np.issubdtype(value.dtype, np.integer):
        return value.item()
    return value


def _states_of(traj, i: int) -> torch.Tensor:
    for key in (("observation", "state"), "observation", "state"):
        value = _get(traj, key)
        if value is not None and not isinstance(value, Mapping | TensorDictBase):
            return torch.as_tensor(np.asarray(value), dtype=torch.float32)
    raise ValueError(f"Trajectory {i} has no states: give 'observation' [T + 1, S] (or "
                     "('observation', 'state')).")


def demos_from_trajectories(
    trajectories: Sequence[Mapping | TensorDictBase],
    layout: StateLayout,
    *,
    task_names: Sequence[str],
    instructions: Sequence[str] | None = None,
    name: str = "custom",
    max_steps: int | None = None,
    meta: Mapping | None = None,
    path: str | os.PathLike | None = None,
) -> DemoDataset:
    """A :class:`~.dataset.DemoDataset` of the user's own trajectories.

    Args:
        trajectories: one dict (or TensorDict) per trajectory:

            * ``"observation"`` (or ``("observation", "state")``): ``[T + 1, S]``, the
              states from the first to the one after the last action;
            * ``"action"``: ``[T, A]``;
            * ``"task_id"``: an int in ``[0, len(task_names))``;
            * optional ``"init_id"`` (int, default ``-1``), ``"success"`` (bool, default
              ``True``), ``"mode"`` (int, the behaviour mode if known, default ``-1``);
            * optional ``"image"``: ``[T + 1, C, H, W]`` uint8 camera frames, stored as
              ``("observation", "image")`` (on every trajectory or on none).
        layout (StateLayout): where the end effector, gripper, objects and goal sit in S.

    Keyword Args:
        task_names (sequence of str): one name per task id of the env.
        instructions (sequence of str, optional): one instruction per task (default: the
            names with ``_`` and ``-`` as spaces).
        name (str): the dataset's env name (``meta["suite"]``). Defaults to ``"custom"``.
        max_steps (int, optional): the padded length ``T_max`` (default: the longest).
        meta (mapping, optional): more metadata to record.
        path (path, optional): written there atomically, and returned memory-mapped.

    Returns:
        a :class:`~.dataset.DemoDataset` in the documented layout.

    Raises:
        ValueError: naming the trajectory and the entry that is missing, of the wrong
            shape, or not finite.

    Example:
        >>> layout = StateLayout(ee=slice(0, 3), gripper=slice(3, 4), objects=[slice(4, 7)])
        >>> trajs = [{"observation": torch.rand(6, 7), "action": torch.rand(5, 4),
        ...           "task_id": 0, "success": True}]
        >>> ds = demos_from_trajectories(trajs, layout, task_names=["push"])
        >>> ds.td["steps", "object_pos"].shape, int(ds.td["length"][0])
        (torch.Size([1, 6, 1, 3]), 5)
    """
    if len(trajectories) == 0:
        raise ValueError("trajectories is empty: give at least one trajectory.")
    if max_steps is not None:
        check_int("max_steps", max_steps, strict=True)
    task_names = [str(t) for t in task_names]
    if not task_names:
        raise ValueError("task_names is empty: give one name per task id.")
    states, actions, images, rows = [], [], [], []
    state_dim = action_dim = None
    for i, traj in enumerate(trajectories):
        s = _states_of(traj, i)
        a = _get(traj, "action")
        if a is None:
            raise ValueError(f"Trajectory {i} has no 'action' [T, A].")
        a = torch.as_tensor(np.asarray(a), dtype=torch.float32)
        if s.ndim != 2 or a.ndim != 2 or s.shape[0] != a.shape[0] + 1 or a.shape[0] < 1:
            raise ValueError(f"Trajectory {i}: 'observation' must be [T + 1, S] and 'action' "
                             f"[T, A] with T >= 1, got {list(s.shape)} and {list(a.shape)}.")
        state_dim = s.shape[1] if state_dim is None else state_dim
        action_dim = a.shape[1] if action_dim is None else action_dim
        if (s.shape[1], a.shape[1]) != (state_dim, action_dim):
            raise ValueError(f"Trajectory {i} has S={s.shape[1]}, A={a.shape[1]}; trajectory 0 "
                             f"has S={state_dim}, A={action_dim}.")
        if not (torch.isfinite(s).all() and torch.isfinite(a).all()):
            raise ValueError(f"Trajectory {i} holds a non-finite state or action.")
        task = _scalar(_get(traj, "task_id"))
        if isinstance(task, bool) or not isinstance(task, numbers.Integral) \
                or not 0 <= task < len(task_names):
            raise ValueError(f"Trajectory {i}: task_id must be an int in [0, {len(task_names)}), "
                             f"got {task!r}.")
        images.append(_image_of(traj, i, s.shape[0]))
        if (images[-1] is None) != (images[0] is None):
            raise ValueError(f"Trajectory {i} {'lacks' if images[-1] is None else 'has'} an "
                             "'image' entry that trajectory 0 "
                             f"{'has' if images[-1] is None else 'lacks'}: give it on every "
                             "trajectory or on none.")
        init_id, mode = (check_int(f"Trajectory {i}: {key}", _scalar(_get(traj, key, -1)), -1,
                                   strict=True) for key in ("init_id", "mode"))
        states.append(s)
        actions.append(a)
        rows.append((int(task), init_id, bool(_get(traj, "success", True)), mode))
    layout.check(state_dim)
    longest = max(a.shape[0] for a in actions)
    T = longest if max_steps is None else int(max_steps)
    if T < longest:
        raise ValueError(f"max_steps={max_steps} is shorter than the longest trajectory "
                         f"({longest} actions).")
    n = len(states)
    S = torch.zeros(n, T + 1, state_dim)
    A = torch.zeros(n, T + 1, action_dim)
    length = torch.tensor([a.shape[0] for a in actions])
    for j, (s, a) in enumerate(zip(states, actions)):
        S[j, : s.shape[0]] = s
        S[j, s.shape[0]:] = s[-1]  # padded with the last state, as the experts' demos
        A[j, : a.shape[0]] = a
    image = None
    if images[0] is not None:
        image = torch.zeros(n, T + 1, *images[0].shape[1:], dtype=torch.uint8)
        for j, frames in enumerate(images):
            image[j, : frames.shape[0]] = frames
            image[j, frames.shape[0]:] = frames[-1]
    return _dataset(S, A, length, rows, layout, task_names=task_names,
                    instructions=instructions, name=name, max_steps=T, meta=meta, path=path,
                    image=image)


def _image_of(traj, i: int, n_states: int) -> torch.Tensor | None:
    image = _get(traj, "image")
    if image is None:
        return None
    image = torch.as_tensor(np.asarray(image))
    if image.dtype != torch.uint8 or image.ndim != 4 or image.shape[0] != n_states:
        raise ValueError(f"Trajectory {i}: 'image' must be uint8 [T + 1, C, H, W] with "
                         f"T + 1 = {n_states}, got {image.dtype} {list(image.shape)}.")
    return image


def _dataset(S, A, length, rows, layout, *, task_names, instructions, name, max_steps, meta,
             path, image=None) -> DemoDataset:
    n, T1 = S.shape[:2]
    task, init, success, mode = (torch.tensor(c) for c in zip(*rows))
    steps = TensorDict({("observation", "state"): S, "action": A, **layout.split(S),
                        "mask": torch.arange(T1)[None, :] <= length[:, None]},
                       batch_size=[n, T1])
    if image is not None:
        steps["observation", "image"] = image
    origin, yaw = layout.frame(S[:, 0])
    td = TensorDict({"task_id": task.long(), "init_id": init.long(), "mode": mode.long(),
                     "success": success.bool(), "length": length.long(),
                     "frame_origin": origin, "frame_yaw": yaw.float(), "steps": steps},
                    batch_size=[n])
    if instructions is None:
        instructions = [t.replace("_", " ").replace("-", " ") for t in task_names]
    if len(instructions) != len(task_names):
        raise ValueError(f"{len(instructions)} instructions for {len(task_names)} tasks.")
    known = bool((mode >= 0).all())
    info = {
        "format_version": FORMAT_VERSION,
        "suite": name,
        "task_names": list(task_names),
        "instructions": list(instructions),
        "mode_names": [[] for _ in task_names],
        "modes": "given" if known else "unknown",
        "state_dim": int(S.shape[-1]),
        "action_dim": int(A.shape[-1]),
        "max_steps": int(max_steps),
        "tasks": sorted(set(task.tolist())),
        "render": image is not None,
        **dict(meta or {}),
    }
    if known:
        info["mode_names"] = [[str(m) for m in range(int(mode.max()) + 1)] for _ in task_names]
    ds = DemoDataset(td, info)
    return ds.save(path) if path is not None else ds


def collect_demos(
    env,
    policy: ScriptedPolicy,
    layout: StateLayout,
    *,
    demos_per_task: int,
    tasks: Sequence[int] | None = None,
    action_noise: float = 0.0,
    seed: int = 0,
    split: str = "train",
    n_init_states: int | None = None,
    max_steps: int | None = None,
    num_envs: int = 8,
    instructions: Sequence[str] | None = None,
    meta: Mapping | None = None,
    path: str | os.PathLike | None = None,
    progress: bool | str = False,
) -> DemoDataset:
    """Demos of a scripted policy, rolled out through an env of the GRPO env contract.

    Demo ``j`` of a task starts from init state ``j % n_init_states`` of ``split`` and
    runs until success or ``max_steps``. The executed action is ``clip(a + e, low,
    high)``, ``a = policy(observation, task_id)`` and ``e ~ N(0, action_noise^2 I)``
    drawn from ``numpy.random.default_rng(seed)``, sub-env after sub-env; the recorded
    action is the executed one.

    Args:
        env (GRPOEnvSpec or EnvBase): the benchmark (its spec builds ``num_envs`` sub-envs
            with ``init_state_mode="cycle"``), or a built env with ``set_reset_targets``.
        policy (callable): ``policy(observation, task_id) -> action``, with the state
            observation a float32 numpy ``[S]``.
        layout (StateLayout): where the demo entries sit in the state.

    Keyword Args:
        demos_per_task (int): D per task.
        tasks (sequence of int, optional): task ids (default: every task of the spec, or
            the env's ``task_ids``).
        action_noise (float): std of the Gaussian action noise. Defaults to ``0``.
        seed (int): seeds the noise. Defaults to ``0``.
        split (str): ``"train"`` (default) or ``"eval"`` (a spec only).
        n_init_states (int, optional): init states the demos cycle through (default: the
            env's).
        max_steps (int, optional): episode cap (default: the env's).
        num_envs (int): sub-envs run together (a spec only). Defaults to ``8``.
        instructions (sequence of str, optional): one per task (default: the spec's, else
            the task names as words).
        meta (mapping, optional): more metadata to record.
        path (path, optional): written there atomically, and returned memory-mapped.
        progress (bool or str): a bar over the tasks.

    Returns:
        a :class:`~.dataset.DemoDataset` (``mode = -1``: a scripted policy's mode is unknown).

    Example:
        >>> import functools
        >>> from torchrl_extoken.envs import env_spec
        >>> from torchrl_extoken.envs.suite.experts import ScriptedExpert
        >>> layout = StateLayout(ee=slice(0, 3), gripper=slice(3, 4),
        ...                      objects=[slice(4, 7), slice(7, 10), slice(10, 13), slice(13, 16)])
        >>> hold = lambda obs, task: [0.0, 0.0, 0.0, -1.0]
        >>> ds = collect_demos(env_spec("spatial"), hold, layout, demos_per_task=2, tasks=[0],
        ...                    max_steps=5, num_envs=2)
        >>> ds.td["steps", "action"].shape, ds.meta["suite"]
        (torch.Size([2, 6, 4]), 'spatial')
    """
    from torchrl.envs import EnvBase

    from .spec import env_spec

    D = int(demos_per_task)
    if D < 1:
        raise ValueError(f"demos_per_task must be >= 1, got {demos_per_task}.")
    noise = float(action_noise)
    if noise < 0 or not math.isfinite(noise):
        raise ValueError(f"action_noise must be a finite std >= 0, got {action_noise}.")
    if not callable(policy):
        raise TypeError(f"policy must be callable (observation, task_id) -> action, got "
                        f"{type(policy).__name__}.")
    own = not isinstance(env, EnvBase)
    if own:
        spec = env_spec(env)
        task_ids = spec.task_ids(tasks)
        name, task_names = spec.name, list(spec.task_names)
        if instructions is None:
            instructions = spec.instructions
        env = spec.make(max(1, min(int(num_envs), D)), tasks=task_ids, split=split,
                        n_init_states=n_init_states, init_state_mode="cycle",
                        max_steps=max_steps)
    else:
        # what this function reads off a built env, unless an argument gives it
        require_reset_targets(env, who="collect_demos(env=...)", attributes=[
            "num_envs", *(["task_ids"] if tasks is None else []),
            *(["n_init_states"] if n_init_states is None else []),
            *(["max_steps"] if max_steps is None else [])])
        task_ids = [int(t) for t in (tasks if tasks is not None else env.task_ids)]
        name = str(getattr(getattr(env, "suite", None), "name", getattr(env, "suite", "custom")))
        task_names = list(getattr(env, "task_names", [f"task_{t}" for t in range(max(task_ids) + 1)]))
    n_init = int(n_init_states or env.n_init_states)
    T1 = int(env.max_steps if max_steps is None else max_steps) + 1
    rng = np.random.default_rng(seed)
    parts = []
    try:
        for task_id in progress_bar(task_ids, desc=f"demos[{name}]", progress=progress):
            for start in range(0, D, env.num_envs):
                inits = np.arange(start, min(start + env.num_envs, D)) % n_init
                parts.append(_rollout(env, policy, task_id, inits, T1, noise, rng))
    finally:
        if own:
            env.close()
    S = torch.as_tensor(np.concatenate([p["states"] for p in parts]))
    A = torch.as_tensor(np.concatenate([p["actions"] for p in parts]))
    length = torch.as_tensor(np.concatenate([p["length"] for p in parts]), dtype=torch.int64)
    rows = [(t, i, s, -1) for p in parts
            for t, i, s in zip(p["task_id"].tolist(), p["init_id"].tolist(), p["success"].tolist())]
    return _dataset(S, A, length, rows, layout, task_names=task_names,
                    instructions=instructions, name=name, max_steps=T1 - 1,
                    meta={"demos_per_task": D, "split": split, "seed": int(seed),
                          "noise": noise, **dict(meta or {})}, path=path)


def _rollout(env, policy: ScriptedPolicy, task_id: int, inits: np.ndarray, T1: int,
             noise: float, rng: np.random.Generator) -> dict:
    """Runs ``policy`` from ``inits`` of task ``task_id`` in the first ``len(inits)`` sub-envs."""
    n, m = env.num_envs, len(inits)
    task_t = np.full(n, task_id)
    init_t = np.full(n, -1)
    init_t[:m] = inits
    env.set_reset_targets(torch.as_tensor(task_t), torch.as_tensor(init_t))
    td = env.reset()
    S = td["observation", "state"].shape[-1]
    A = env.action_spec.shape[-1]
    states = np.zeros((m, T1, S), np.float32)
    actions = np.zeros((m, T1, A), np.float32)
    length = np.full(m, T1 - 1)
    success = np.zeros(m, dtype=bool)
    alive = np.zeros(n, dtype=bool)
    alive[:m] = True
    states[:, 0] = td["observation", "state"][:m].numpy()
    low, high = env.action_spec.space.low[0].numpy(), env.action_spec.space.high[0].numpy()
    for t in range(T1 - 1):
        obs = td["observation", "state"].numpy()
        act = np.zeros((n, A), np.float32)
        for i in np.flatnonzero(alive):
            a = np.asarray(policy(obs[i], task_id), np.float64)
            if a.size != A or not np.isfinite(a).all():
                raise ValueError(
                    f"policy(observation, task_id={task_id}) must return {A} finite action "
                    f"values, got {a.tolist()!r} at step {t} of sub-env {i}: a NaN or "
                    "infinite action would be recorded into the demos.")
            if noise > 0:
                a = a + rng.normal(0.0, noise, size=a.shape)
            act[i] = np.clip(a, low, high)
        td["action"] = torch.as_tensor(act)
        # sub-envs that ended (and the unused ones) are not stepped (TorchRL's "_step" mask)
        td["_step"] = torch.as_tensor(alive)
        nxt = env.step(td)["next"]
        live = alive[:m]
        actions[live, t] = act[:m][live]
        states[:, t + 1] = np.where(live[:, None], nxt["observation", "state"][:m].numpy(),
                                    states[:, t])
        done = nxt["done"].reshape(-1).numpy()
        ended = live & done[:m]
        success[ended] = nxt["success"].reshape(-1).numpy()[:m][ended]
        length[ended] = t + 1
        alive[:m] &= ~done[:m]
        if not alive.any():
            break
        td = nxt
    return {"task_id": np.full(m, task_id), "init_id": inits, "states": states,
            "actions": actions, "length": length, "success": success}
