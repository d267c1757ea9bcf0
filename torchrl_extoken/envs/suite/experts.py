"""Scripted multimodal experts: a waypoint plan per (task family, mode), and its controller.

A plan is a list of :class:`Segment` legs laid out from the init state; one planner per
task family is registered with :func:`register_plan` and looked up by :func:`plan`. The
:class:`ScriptedExpert` turns a plan into actions in the suite's action space: a
proportional controller on the fingertip position, plus a gripper command, plus small
Gaussian noise so demos of one mode are not identical.

A new task family needs a planner here, next to the others::

    @register_plan(MyTask)
    def _my_plan(task, mode, layout):
        return _grasp(task.obj) + _release_at(goal)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import numpy as np

from .layout import STATE_DIM, layout_fixture, layout_object, state_object
from .scene import PLATE_HALF_HEIGHT, WALL_HALF
from .sim import ACTION_DIM, BatchedSim
from .suites import get_suite, init_states
from .tasks import (
    CUBES,
    ApproachPushTask,
    ChainTask,
    PushPickTask,
    RouteTask,
    TaskFamily,
    WhichTask,
    object_half_height,
    target_xy,
)

__all__ = ["Segment", "plan", "register_plan", "ScriptedExpert", "rollout_experts"]

#: distance (m) at which the proportional controller saturates at full speed
_P_RANGE = 0.015
CARRY_Z = 0.15  # carrying height for "pick"-style modes
LOW_CARRY_Z = 0.075  # carrying height when going around obstacles
HOVER = 0.08  # approach height above an object before descending


@dataclasses.dataclass
class Segment:
    """One leg of a scripted plan: drive the fingertip to ``target`` with gripper ``grip``.

    Args:
        target: a fixed xyz, or a function of the current state vector giving one
            (closed-loop legs, such as descending onto an object that moved).
        grip: gripper command in ``[-1, 1]`` (``+1`` closes).
        tol: the leg ends once the fingertip is within ``tol`` metres of the target.
        hold: extra steps spent at the target (to let the fingers close or open).
        max_steps: the leg is abandoned after this many steps.
        speed: action magnitude cap in ``(0, 1]``; pushing runs slower.

    Example:
        >>> Segment(target=(0.0, 0.0, 0.1), grip=-1.0).tol
        0.006
    """

    target: Sequence[float] | Callable[[np.ndarray], np.ndarray]
    grip: float
    tol: float = 0.006
    hold: int = 0
    max_steps: int = 80
    speed: float = 1.0

    def resolve(self, state: np.ndarray) -> np.ndarray:
        """The leg's target xyz for the current state vector."""
        if callable(self.target):
            return np.asarray(self.target(state), dtype=np.float64)
        return np.asarray(self.target, dtype=np.float64)


# ----------------------------------------------------------------------------- registry
Planner = Callable[[TaskFamily, str, np.ndarray], list[Segment]]
_PLANNERS: dict[type, Planner] = {}


def register_plan(family: type[TaskFamily]) -> Callable[[Planner], Planner]:
    """Registers ``planner(task, mode, layout) -> list[Segment]`` for a task family.

    Subclasses of ``family`` use it too, unless they register their own.

    Args:
        family (type): a :class:`~torchrl_extoken.envs.suite.tasks.TaskFamily` subclass.

    Example:
        >>> class Wave(RouteTask):
        ...     pass
        >>> @register_plan(Wave)
        ... def _wave(task, mode, layout):
        ...     return [Segment((0.0, 0.0, 0.15), grip=-1.0)]
        >>> len(plan(Wave("w", "wave", obj="red_cube"), "left", None))
        1
    """
    if not (isinstance(family, type) and issubclass(family, TaskFamily)):
        raise TypeError(f"register_plan expects a TaskFamily subclass, got {family!r}.")

    def register(planner: Planner) -> Planner:
        _PLANNERS[family] = planner
        return planner

    return register


def plan(task: TaskFamily, mode: str, layout: np.ndarray) -> list[Segment]:
    """The expert's waypoint plan for ``mode`` of ``task`` from init state ``layout``.

    Args:
        task (TaskFamily): the task.
        mode (str): one of ``task.modes``.
        layout (np.ndarray): the init state the episode starts from.

    Raises:
        ValueError: for an unknown mode.
        TypeError: for a task family without a registered planner.

    Example:
        >>> from torchrl_extoken.envs.suite.suites import get_task, init_states
        >>> task = get_task("spatial", 0)
        >>> segments = plan(task, "over", init_states("spatial", 0)[0][0])
        >>> segments[-1].grip
        -1.0
    """
    task.mode_index(mode)  # raises on an unknown mode
    for cls in type(task).__mro__:
        if cls in _PLANNERS:
            return _PLANNERS[cls](task, mode, layout)
    raise TypeError(
        f"No expert plan is registered for {type(task).__name__}: add one with "
        f"@register_plan({type(task).__name__}) in torchrl_extoken/envs/experts.py."
    )


# ----------------------------------------------------------------------------- plan pieces
def _object_now(obj: str, dz: float = 0.0):
    def target(state):
        p = state_object(state[None], obj)[0].copy()
        p[2] += dz
        return p

    return target


def _grasp(obj: str) -> list[Segment]:
    """Hover over the object, descend, close: closed-loop on the object's position."""
    return [
        Segment(_object_now(obj, HOVER), grip=-1.0, tol=0.01),
        Segment(_object_now(obj, 0.0), grip=-1.0, tol=0.004, speed=0.6),
        Segment(_object_now(obj, 0.0), grip=1.0, tol=1.0, hold=10),
    ]


def _release_at(xyz, lift_to: float = 0.12) -> list[Segment]:
    xyz = np.asarray(xyz, dtype=np.float64)
    return [
        Segment(xyz, grip=1.0, tol=0.005, speed=0.6),
        Segment(xyz, grip=-1.0, tol=1.0, hold=8),
        Segment((xyz[0], xyz[1], lift_to), grip=-1.0, tol=0.02),
    ]


def _carry_at(obj: str, start, goal, z: float) -> list[Segment]:
    """Grasp ``obj``, lift it to ``z`` where it stands, carry it at ``z``, put it down at ``goal``."""
    return (
        _grasp(obj)
        + [Segment((start[0], start[1], z), grip=1.0, tol=0.015),
           Segment((goal[0], goal[1], z), grip=1.0, tol=0.015)]
        + _release_at(goal)
    )


def _place_target(states_or_layout_xyz, obj: str, onto: str) -> np.ndarray:
    """Fingertip xyz that puts ``obj`` down on ``onto`` at the given fixture/object xy."""
    x, y = states_or_layout_xyz[:2]
    if onto == "plate":
        z = 2 * PLATE_HALF_HEIGHT + object_half_height(obj) + 0.004
    elif onto == "zone":
        z = object_half_height(obj) + 0.004
    else:  # on top of another object
        z = 2 * object_half_height(onto) + object_half_height(obj) + 0.006
    return np.array([x, y, z])


# ----------------------------------------------------------------------------- planners
@register_plan(RouteTask)
def _route_plan(task: RouteTask, mode: str, layout: np.ndarray) -> list[Segment]:
    goal = _place_target(target_xy(layout, task.onto), task.obj, task.onto)
    wall = layout_fixture(layout, "wall")
    wall_top = wall[2] + WALL_HALF[2]
    segs = _grasp(task.obj)
    start = layout_object(layout, task.obj)[:3]
    if mode == "over":
        z = wall_top + 0.065
        segs.append(Segment((start[0], start[1], z), grip=1.0, tol=0.015))
        segs.append(Segment((goal[0], goal[1], z), grip=1.0, tol=0.015))
    else:
        sign = 1.0 if mode == "left" else -1.0
        # clear the wall's end by the palm's half width plus a margin
        y_side = wall[1] + sign * (WALL_HALF[1] + 0.085)
        z = LOW_CARRY_Z
        segs.append(Segment((start[0], start[1], z), grip=1.0, tol=0.015))
        segs.append(Segment((wall[0] - 0.09, y_side, z), grip=1.0, tol=0.02))
        segs.append(Segment((wall[0] + 0.09, y_side, z), grip=1.0, tol=0.02))
        segs.append(Segment((goal[0], goal[1], z), grip=1.0, tol=0.012))
    segs += _release_at(goal)
    return segs


def _push_pick(obj: str, mode: str, layout: np.ndarray) -> list[Segment]:
    """Bring ``obj`` into the zone: ``"push"``, ``"drag"`` or ``"pick"``."""
    start = layout_object(layout, obj)[:3].copy()
    zone = layout_fixture(layout, "zone")[:2]
    goal = _place_target(zone, obj, "zone")
    if mode == "pick":
        return _carry_at(obj, start, goal, CARRY_Z)
    if mode == "drag":
        slide_z = object_half_height(obj) + 0.003
        return _grasp(obj) + [
            Segment((start[0], start[1], slide_z), grip=1.0, tol=0.01),
            Segment((goal[0], goal[1], slide_z), grip=1.0, tol=0.006, speed=0.5,
                    max_steps=150),
            Segment((goal[0], goal[1], slide_z), grip=-1.0, tol=1.0, hold=8),
            Segment((goal[0], goal[1], 0.12), grip=-1.0, tol=0.02),
        ]
    return _push(obj, layout, "over")


#: how far beside the object (m, across the push) the ``left``/``right`` approaches descend
_SIDE_OFFSET = 0.10


def _push(obj: str, layout: np.ndarray, approach: str) -> list[Segment]:
    """Push ``obj`` into the zone with the closed gripper, from behind it.

    ``approach`` is how the fingertip gets behind the object: ``"over"`` (hop over it
    and drop in), ``"left"`` / ``"right"`` (descend beside it, on the side of ``+y`` /
    ``-y`` in the push frame, and sweep round behind it low). The push itself is the same.
    """
    start = layout_object(layout, obj)[:3].copy()
    goal = _place_target(layout_fixture(layout, "zone")[:2], obj, "zone")
    # push: stand behind the object (opposite the goal), low, gripper closed
    direction = goal[:2] - start[:2]
    direction /= np.linalg.norm(direction)
    behind = start[:2] - direction * (object_half_height(obj) + 0.035)
    # stop so that the object's centre lands on the zone centre
    stop = goal[:2] - direction * (object_half_height(obj) + 0.012)
    push_z = 0.018
    if approach == "over":
        legs = [Segment((behind[0], behind[1], 0.10), grip=1.0, tol=0.01)]
    else:
        sign = 1.0 if approach == "left" else -1.0
        side = np.array([-direction[1], direction[0]]) * sign * _SIDE_OFFSET
        beside = start[:2] + side
        corner = behind + side - direction * 0.03
        legs = [
            Segment((beside[0], beside[1], 0.10), grip=1.0, tol=0.01),
            Segment((beside[0], beside[1], push_z), grip=1.0, tol=0.008),
            Segment((corner[0], corner[1], push_z), grip=1.0, tol=0.01),
        ]
    return legs + [
        Segment((behind[0], behind[1], push_z), grip=1.0, tol=0.006),
        Segment((stop[0], stop[1], push_z), grip=1.0, tol=0.006, speed=0.45,
                max_steps=150),
        Segment((stop[0] - direction[0] * 0.04, stop[1] - direction[1] * 0.04, 0.10),
                grip=1.0, tol=0.02),
    ]


@register_plan(PushPickTask)
def _push_pick_plan(task: PushPickTask, mode: str, layout: np.ndarray) -> list[Segment]:
    return _push_pick(task.obj, mode, layout)


@register_plan(ApproachPushTask)
def _approach_push_plan(task: ApproachPushTask, mode: str, layout: np.ndarray) -> list[Segment]:
    return _push(task.obj, layout, mode)


@register_plan(WhichTask)
def _which_plan(task: WhichTask, mode: str, layout: np.ndarray) -> list[Segment]:
    cube = CUBES[task.mode_index(mode)]
    start = layout_object(layout, cube)[:3]
    goal = _place_target(layout_fixture(layout, task.onto)[:2], cube, task.onto)
    return _carry_at(cube, start, goal, CARRY_Z)


@register_plan(ChainTask)
def _chain_plan(task: ChainTask, mode: str, layout: np.ndarray) -> list[Segment]:
    def carry(obj, onto):
        start = layout_object(layout, obj)[:3]
        goal = _place_target(layout_fixture(layout, onto)[:2], obj, onto)
        return _carry_at(obj, start, goal, LOW_CARRY_Z + 0.03)

    a = carry(task.obj_a, "plate")
    if mode == "a_then_b":
        return a + carry(task.obj_b, "zone")
    if mode == "b_then_a":
        return carry(task.obj_b, "zone") + a
    return a + _push_pick(task.obj_b, "push", layout)


# ----------------------------------------------------------------------------- the expert
class ScriptedExpert:
    """Closed-loop scripted expert for one task, executing one mode.

    Args:
        task: the task.
        mode: one of ``task.modes``; the expert reports it as :attr:`mode`.
        layout: the init state the episode starts from (plans are laid out from it).
        noise: standard deviation of the Gaussian noise added to the xyz action.
        rng: random generator for the noise (seed it for reproducible demos).

    Example:
        >>> from torchrl_extoken.envs.suite.suites import get_task
        >>> task = get_task("spatial", 0)
        >>> lay, var = task.sample_layout(np.random.default_rng(0))
        >>> mode = task.modes[int(np.flatnonzero(task.feasible_modes(lay, var))[0])]
        >>> expert = ScriptedExpert(task, mode, lay, rng=np.random.default_rng(0))
        >>> expert.act(np.zeros(31)).shape
        (4,)
    """

    def __init__(
        self,
        task: TaskFamily,
        mode: str,
        layout: np.ndarray,
        *,
        noise: float = 0.05,
        rng: np.random.Generator | None = None,
    ):
        self.task = task
        self.mode = mode
        self.mode_index = task.mode_index(mode)
        self.noise = float(noise)
        self.rng = rng if rng is not None else np.random.default_rng()
        self.segments: list[Segment] = plan(task, mode, layout)
        self._seg = 0
        self._steps_in_seg = 0
        self._holding = 0

    @property
    def finished(self) -> bool:
        """True once the last segment of the plan is done."""
        return self._seg >= len(self.segments)

    def act(self, state: np.ndarray) -> np.ndarray:
        """The action for the current state (a float64 ``[4]`` in ``[-1, 1]``)."""
        grip = self.segments[-1].grip if self.finished else self.segments[self._seg].grip
        while not self.finished:
            seg = self.segments[self._seg]
            grip = seg.grip
            target = seg.resolve(state)
            err = target - state[:3]
            reached = np.linalg.norm(err) < seg.tol
            if reached and self._holding >= seg.hold:
                self._advance()
                continue
            if reached:
                self._holding += 1
            self._steps_in_seg += 1
            if self._steps_in_seg > seg.max_steps:
                self._advance()
                continue
            xyz = np.clip(err / _P_RANGE, -1.0, 1.0) * seg.speed
            xyz = xyz + self.rng.normal(0.0, self.noise, 3)
            return np.concatenate([np.clip(xyz, -1.0, 1.0), [grip]])
        return np.array([0.0, 0.0, 0.0, grip])

    def _advance(self):
        self._seg += 1
        self._steps_in_seg = 0
        self._holding = 0


def rollout_experts(
    suite: str,
    task_id: int,
    init_ids,
    modes,
    *,
    split: str = "train",
    noise: float = 0.05,
    rng: np.random.Generator | None = None,
    render: bool = False,
    max_steps: int | None = None,
) -> dict:
    """Runs one expert episode per ``(init id, mode index)`` pair, all in one batched sim.

    Episodes end at success, at divergence or at the suite's ``max_steps``; later rows
    repeat the final observation.

    Args:
        suite: suite name.
        task_id: the task.
        init_ids: init-state ids (in ``split``), one per episode.
        modes: mode indices, one per episode.
        split: init-state split.
        noise: expert action noise.
        rng: random generator for the noise.
        render: also return ``[n, T + 1, 3, 64, 64]`` frames.
        max_steps: override the suite's episode length.

    Returns:
        A dict of numpy arrays: ``states [n, T + 1, 31]``, ``actions [n, T + 1, 4]``,
        ``images`` (or ``None``), ``length [n]`` and ``success [n]``.

    Example:
        >>> out = rollout_experts("spatial", 0, [0], [2], rng=np.random.default_rng(0))
        >>> out["states"].shape[-1], out["success"].shape
        (31, (1,))
    """
    s = get_suite(suite)
    task = s.tasks[task_id]
    layouts, _ = init_states(suite, task_id, split)
    rng = rng if rng is not None else np.random.default_rng(0)
    n, horizon = len(init_ids), int(max_steps or s.max_steps)
    sim = BatchedSim(n)
    sim.reset(range(n), [layouts[i] for i in init_ids])
    experts = [
        ScriptedExpert(task, task.modes[m], layouts[i], noise=noise, rng=rng)
        for i, m in zip(init_ids, modes)
    ]
    states = np.zeros((n, horizon + 1, STATE_DIM))
    actions = np.zeros((n, horizon + 1, ACTION_DIM))
    images = np.zeros((n, horizon + 1, 3, 64, 64), np.uint8) if render else None
    length = np.full(n, horizon)
    success = np.zeros(n, dtype=bool)
    alive = np.ones(n, dtype=bool)
    states[:, 0] = sim.states()
    if render:
        images[:, 0] = sim.render()
    for t in range(horizon):
        act = np.stack([e.act(x) for e, x in zip(experts, states[:, t])])
        act[~alive] = 0.0
        actions[:, t] = act
        nxt, diverged = sim.step(act)
        # finished episodes are frozen: their later rows repeat the final observation
        states[:, t + 1] = np.where(alive[:, None], nxt, states[:, t])
        if render:
            frames = sim.render()
            images[:, t + 1] = np.where(alive[:, None, None, None], frames, images[:, t])
        ok = task.success(nxt) & alive & ~diverged
        ended = alive & (ok | diverged)
        success |= ok
        length[ended] = t + 1
        alive &= ~ended
        if not alive.any():
            break
    sim.close()
    return {"states": states, "actions": actions, "images": images, "length": length,
            "success": success}
