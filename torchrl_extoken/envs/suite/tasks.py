"""Task families of the embedded suite: layouts, modes, success predicates, task frames.

Every task has several distinct ways to succeed (its *modes*) and init states in which
the feasible or best mode differs. That is exactly the structure ExToken's tokens and
selector are meant to discover. The families:

``route``
    Carry an object past a wall onto a target (the plate, the zone, or on top of
    another cube). Modes: ``left`` (around the wall's +y end), ``right`` (around its
    -y end), ``over`` (lift over it). The wall is shifted to block one side, or raised
    to block going over, per init state.
``push_pick``
    Bring an object into the target zone. Modes: ``push`` (slide it with the closed
    gripper from behind), ``drag`` (grasp it and slide it along the table), ``pick``
    (grasp, carry high, put down). A ``bump`` on the path blocks ``push``/``drag``; an
    overhead ``bridge`` blocks ``pick``.
``which``
    Put *any* cube on the plate (three equivalent cubes). Modes: ``use_red``,
    ``use_blue``, ``use_green``. A low ``bridge`` over the farthest slot makes the cube
    standing there unreachable from above.
``chain``
    Two sub-goals: object A onto the plate and object B into the zone. Modes:
    ``a_then_b``, ``b_then_a``, ``a_then_push_b``. A ``bump`` in front of B blocks
    pushing it.
``approach_push`` (held out, in no suite of :data:`~.suites.SUITES`)
    Push a row of cubes until the last one is in the zone; modes ``over``, ``left``,
    ``right``: how the gripper gets behind the row. The push itself, and so every
    object's path, is the same in every mode.

Success is evaluated on the state vector (docs/CONTRACTS.md) and is the only success
metric of the suite: the predicate holds at some step, and the episode terminates
there, so "success at the end" and "success at any time" are the same number.

How an expert completes each mode (its waypoint plan) lives with the experts, in
:mod:`torchrl_extoken.envs.suite.experts`.
"""

from __future__ import annotations

import numpy as np

from .layout import (
    empty_layout,
    layout_fixture,
    layout_object,
    set_layout_fixture,
    set_layout_object,
    state_fixture,
    state_object,
)
from .scene import (
    BRIDGE_HALF,
    BUMP_HALF,
    CUBE_HALF,
    CYL_HALF_HEIGHT,
    PLATE_HALF_HEIGHT,
    PLATE_RADIUS,
    WALL_HALF,
    ZONE_HALF,
)

__all__ = [
    "TaskFamily",
    "RouteTask",
    "PushPickTask",
    "WhichTask",
    "ChainTask",
    "ApproachPushTask",
    "CUBES",
    "object_half_height",
    "target_xy",
]

TALL_WALL_TOP = 2 * WALL_HALF[2]  # fully raised wall
LOW_WALL_TOP = 0.07


def object_half_height(obj: str) -> float:
    """Half the height of object ``obj``: its centre's height when it rests on the table.

    Args:
        obj (str): an object name (``"red_cube"``, ..., ``"yellow_cylinder"``).

    Example:
        >>> object_half_height("red_cube") == CUBE_HALF
        True
    """
    return CYL_HALF_HEIGHT if obj == "yellow_cylinder" else CUBE_HALF


class TaskFamily:
    """Base class of a task family. A task is one family instance with fixed arguments.

    Subclasses define the modes (:attr:`mode_docs`, one line per mode, in order; :attr:`modes`
    is their names), an init-state sampler, feasibility of each mode per init state (or a
    :attr:`feasible_by_variant` table), the success predicate and the task frame. The expert's plan per mode is
    registered next to the experts (:func:`torchrl_extoken.envs.suite.experts.register_plan`).

    Args:
        name: the task's registry name (unique within its suite).
        instruction: the English language instruction.

    Example:
        >>> task = RouteTask("demo", "put the red cube on the plate", obj="red_cube")
        >>> task.modes
        ('left', 'right', 'over')
    """

    #: the behaviour modes, in order: the keys of :attr:`mode_docs`
    modes: tuple[str, ...] = ()
    #: ``{mode: what the expert does}``, one entry per mode, in order
    mode_docs: dict[str, str] = {}
    variants: tuple[str, ...] = ()
    #: ``{variant: one bool per mode}``: which modes are feasible, for families where the
    #: variant alone decides it
    feasible_by_variant: dict[str, tuple[bool, ...]] = {}

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "mode_docs" in cls.__dict__:
            cls.modes = tuple(cls.mode_docs)

    def __init__(self, name: str, instruction: str):
        self.name = name
        self.instruction = instruction

    # -- init states ---------------------------------------------------------------
    def sample_layout(self, rng: np.random.Generator) -> tuple[np.ndarray, int]:
        """Draws one init state. Returns ``(layout, variant_index)``."""
        raise NotImplementedError

    def feasible_modes(self, layout: np.ndarray, variant: int) -> np.ndarray:
        """Boolean ``[len(modes)]``: which modes the expert can complete from this state.

        Reads :attr:`feasible_by_variant` unless a subclass computes it.
        """
        if not self.feasible_by_variant:
            raise NotImplementedError(f"{type(self).__name__} defines no feasible_modes.")
        return np.array(self.feasible_by_variant[self.variants[variant]])

    # -- evaluation ----------------------------------------------------------------
    def success(self, states: np.ndarray) -> np.ndarray:
        """Boolean ``[n]`` success predicate on a state matrix ``[n, STATE_DIM]``."""
        raise NotImplementedError

    def frame(self, layout: np.ndarray) -> tuple[np.ndarray, float]:
        """The task frame ``(origin xyz, yaw)``: origin at the manipulated object's start,
        x axis toward its goal. Trajectory encoders express paths in this frame so that
        embeddings capture behaviour rather than layout."""
        raise NotImplementedError

    # -- modes ---------------------------------------------------------------------
    def mode_index(self, mode: str) -> int:
        """The index of ``mode`` in :attr:`modes`; raises ``ValueError`` for an unknown mode."""
        if mode not in self.modes:
            raise ValueError(
                f"Unknown mode {mode!r} for task {self.name!r}; expected one of {self.modes}."
            )
        return self.modes.index(mode)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, modes={self.modes})"


# ---------------------------------------------------------------------------------
# shared predicates and layout pieces
# ---------------------------------------------------------------------------------
def _on_plate(states: np.ndarray, obj: str) -> np.ndarray:
    p = state_object(states, obj)
    plate = state_fixture(states, "plate")
    rest_z = 2 * PLATE_HALF_HEIGHT + object_half_height(obj)
    xy = np.linalg.norm(p[:, :2] - plate[:, :2], axis=-1) < PLATE_RADIUS - 0.015
    return xy & (np.abs(p[:, 2] - rest_z) < 0.008)


def _in_zone(states: np.ndarray, obj: str) -> np.ndarray:
    p = state_object(states, obj)
    zone = state_fixture(states, "zone")
    inside = np.all(np.abs(p[:, :2] - zone[:, :2]) < ZONE_HALF - 0.012, axis=-1)
    return inside & (np.abs(p[:, 2] - object_half_height(obj)) < 0.008)


def _on_top(states: np.ndarray, obj: str, base: str) -> np.ndarray:
    p = state_object(states, obj)
    b = state_object(states, base)
    xy = np.linalg.norm(p[:, :2] - b[:, :2], axis=-1) < 0.018
    z = np.abs((p[:, 2] - b[:, 2]) - (object_half_height(obj) + object_half_height(base))) < 0.01
    return xy & z & (b[:, 2] < object_half_height(base) + 0.008)


def _gripper_start(rng: np.random.Generator) -> tuple[float, float, float]:
    # on the objects' side of the table, clear of every wall, bump and bridge position
    return (rng.uniform(-0.13, -0.10), rng.uniform(-0.04, 0.04), 0.15)


def target_xy(layout: np.ndarray, onto: str) -> np.ndarray:
    """The xy of the target ``onto`` (``"plate"``, ``"zone"`` or an object) in ``layout``.

    Args:
        layout (np.ndarray): an init state (``[LAYOUT_DIM]``).
        onto (str): ``"plate"``, ``"zone"`` or an object name.

    Example:
        >>> from torchrl_extoken.envs.suite.layout import empty_layout
        >>> target_xy(empty_layout(), "plate").shape
        (2,)
    """
    if onto in ("plate", "zone"):
        return layout_fixture(layout, onto)[:2].copy()
    return layout_object(layout, onto)[:2].copy()


def _yaw_between(a_xy, b_xy) -> float:
    d = np.asarray(b_xy) - np.asarray(a_xy)
    return float(np.arctan2(d[1], d[0]))


def _frame_toward(layout: np.ndarray, obj: str, onto: str) -> tuple[np.ndarray, float]:
    """The task frame at ``obj``'s start, x axis toward the target ``onto``."""
    start = layout_object(layout, obj)[:2]
    goal = target_xy(layout, onto)
    return np.array([start[0], start[1], 0.0]), _yaw_between(start, goal)


def _place_objects(
    layout: np.ndarray, rng: np.random.Generator, names, boxes, min_dist: float = 0.07
):
    """Places each of ``names`` uniformly in its ``(x0, x1, y0, y1)`` box with spacing."""
    placed = []
    for name, (x0, x1, y0, y1) in zip(names, boxes):
        for _ in range(100):
            xy = rng.uniform((x0, y0), (x1, y1))
            if all(np.linalg.norm(xy - q) > min_dist for q in placed):
                break
        placed.append(xy)
        set_layout_object(
            layout, name, (xy[0], xy[1], object_half_height(name)), rng.uniform(-0.4, 0.4)
        )
    return placed


# ---------------------------------------------------------------------------------
# route: around the wall, left or right, or over it
# ---------------------------------------------------------------------------------
class RouteTask(TaskFamily):
    """Carry ``obj`` past a wall onto ``onto`` (``"plate"``, ``"zone"`` or an object name).

    The wall stands between the object and the target, across the straight path. Per
    init state it is shifted toward ``-y`` (the left, ``+y``, way around stays open), toward
    ``+y`` (the right way stays open) or centred and too long to go around, and it is
    either fully raised (going over is impossible) or low.

    Args:
        name: registry name.
        instruction: language instruction.
        obj: the object to carry.
        onto: target: ``"plate"``, ``"zone"`` or another object (stacking).
        distractors: other objects placed away from the path.

    Example:
        >>> task = RouteTask("t", "put the red cube on the plate", obj="red_cube")
        >>> lay, var = task.sample_layout(np.random.default_rng(0))
        >>> bool(task.feasible_modes(lay, var).any())
        True
    """

    mode_docs = {
        "left": "carry low around the wall's +y end",
        "right": "carry low around the wall's -y end",
        "over": "lift high over the (low) wall",
    }
    #: (wall centre offset along y, wall raised?) per variant
    variants = ("left_only", "right_only", "over_only", "left_or_over", "right_or_over")
    _variant_geometry = {
        "left_only": (-0.12, True),
        "right_only": (0.12, True),
        "over_only": (0.0, False),
        "left_or_over": (-0.12, False),
        "right_or_over": (0.12, False),
    }
    feasible_by_variant = {
        "left_only": (True, False, False),
        "right_only": (False, True, False),
        "over_only": (False, False, True),
        "left_or_over": (True, False, True),
        "right_or_over": (False, True, True),
    }

    def __init__(self, name, instruction, *, obj, onto="plate", distractors=()):
        super().__init__(name, instruction)
        self.obj, self.onto, self.distractors = obj, onto, tuple(distractors)

    def sample_layout(self, rng):
        variant = int(rng.integers(len(self.variants)))
        offset, raised = self._variant_geometry[self.variants[variant]]
        lay = empty_layout(gripper=_gripper_start(rng))
        y0 = rng.uniform(-0.03, 0.03)
        _place_objects(lay, rng, [self.obj], [(-0.22, -0.17, y0, y0)])
        tx, ty = rng.uniform(0.15, 0.2), y0 + rng.uniform(-0.02, 0.02)
        if self.onto in ("plate", "zone"):
            z = PLATE_HALF_HEIGHT if self.onto == "plate" else 0.0005
            set_layout_fixture(lay, self.onto, (tx, ty, z))
        else:
            set_layout_object(lay, self.onto, (tx, ty, object_half_height(self.onto)), 0.0)
        top = TALL_WALL_TOP if raised else LOW_WALL_TOP
        wx = rng.uniform(-0.025, 0.025)
        set_layout_fixture(
            lay, "wall", (wx, y0 + offset + rng.uniform(-0.01, 0.01), top - WALL_HALF[2])
        )
        # distractors sit in the far corners, clear of every route
        for k, name in enumerate(self.distractors):
            sy = 1 if k % 2 == 0 else -1
            set_layout_object(
                lay, name, (rng.uniform(0.2, 0.25), sy * rng.uniform(0.2, 0.25),
                            object_half_height(name)), rng.uniform(-0.4, 0.4),
            )
        return lay, variant

    def success(self, states):
        if self.onto == "plate":
            return _on_plate(states, self.obj)
        if self.onto == "zone":
            return _in_zone(states, self.obj)
        return _on_top(states, self.obj, self.onto)

    def frame(self, layout):
        return _frame_toward(layout, self.obj, self.onto)


# ---------------------------------------------------------------------------------
# push_pick: push it, drag it, or pick it up
# ---------------------------------------------------------------------------------
class PushPickTask(TaskFamily):
    """Bring ``obj`` into the target zone by pushing, dragging or carrying it.

    Per init state, a low ``bump`` across the path blocks sliding (``push``/``drag``), or
    a ``bridge`` over the path blocks high carrying (``pick``), or the path is clear.

    Args:
        name: registry name.
        instruction: language instruction.
        obj: the object to move.
        distractors: other objects placed away from the path.

    Example:
        >>> task = PushPickTask("t", "move the red cube into the zone", obj="red_cube")
        >>> task.modes
        ('push', 'drag', 'pick')
    """

    mode_docs = {
        "push": "closed gripper behind the object, slide it along the table",
        "drag": "grasp it and slide it along the table without lifting",
        "pick": "grasp it, carry it high, put it down in the zone",
    }
    variants = ("bump", "bridge", "open")
    feasible_by_variant = {
        "bump": (False, False, True),
        "bridge": (True, True, False),
        "open": (True, True, True),
    }

    def __init__(self, name, instruction, *, obj, distractors=()):
        super().__init__(name, instruction)
        self.obj, self.distractors = obj, tuple(distractors)

    def sample_layout(self, rng):
        variant = int(rng.integers(len(self.variants)))
        lay = empty_layout(gripper=_gripper_start(rng))
        y0 = rng.uniform(-0.08, 0.08)
        x0 = rng.uniform(-0.17, -0.12)
        set_layout_object(lay, self.obj, (x0, y0, object_half_height(self.obj)), 0.0)
        zx, zy = rng.uniform(0.12, 0.16), y0 + rng.uniform(-0.015, 0.015)
        set_layout_fixture(lay, "zone", (zx, zy, 0.0005))
        mid = rng.uniform(-0.02, 0.02)
        if self.variants[variant] == "bump":
            set_layout_fixture(lay, "bump", (mid, y0, BUMP_HALF[2]))
        elif self.variants[variant] == "bridge":
            set_layout_fixture(lay, "bridge", (mid, 0.0, 0.10 + BRIDGE_HALF[2]))
        for k, name in enumerate(self.distractors):
            sy = 1 if y0 < 0 else -1
            set_layout_object(
                lay, name, (rng.uniform(-0.2, 0.2) if k else rng.uniform(-0.2, -0.1),
                            sy * rng.uniform(0.2, 0.25), object_half_height(name)), 0.0,
            )
        return lay, variant

    def success(self, states):
        return _in_zone(states, self.obj)

    def frame(self, layout):
        return _frame_toward(layout, self.obj, "zone")


# ---------------------------------------------------------------------------------
# which: any of three equivalent cubes
# ---------------------------------------------------------------------------------
CUBES = ("red_cube", "blue_cube", "green_cube")


class WhichTask(TaskFamily):
    """Put *any* cube on the plate (or in the zone): three equivalent cubes, three modes.

    Each cube keeps its lane (red at +y, green in the middle, blue at -y) but stands at a
    random one of three distances from the target. In the ``blocked`` variant a low bridge hangs over the farthest slot, so the
    cube standing there cannot be grasped from above.

    Args:
        name: registry name.
        instruction: language instruction.
        onto: ``"plate"`` or ``"zone"``.

    Example:
        >>> WhichTask("t", "put a cube on the plate").modes
        ('use_red', 'use_blue', 'use_green')
    """

    mode_docs = {f"use_{c.split('_')[0]}": f"carry the {c.replace('_', ' ')}" for c in CUBES}
    variants = ("open", "blocked")
    _slots_x = (-0.22, -0.11, 0.0)
    _lanes_y = (0.14, -0.14, 0.0)  # red, blue, green

    def __init__(self, name, instruction, *, onto="plate"):
        super().__init__(name, instruction)
        self.onto = onto

    def sample_layout(self, rng):
        variant = int(rng.integers(len(self.variants)))
        lay = empty_layout(gripper=_gripper_start(rng))
        # Each cube keeps its side of the table (red left, green centre, blue right), so
        # the choice of cube shows in the end-effector path; how far each one stands is
        # random, and that decides which one the bridge blocks.
        order = rng.permutation(len(CUBES))
        for cube_i, slot in enumerate(order):
            x = self._slots_x[slot] + rng.uniform(-0.01, 0.01)
            y = self._lanes_y[cube_i] + rng.uniform(-0.02, 0.02)
            set_layout_object(lay, CUBES[cube_i], (x, y, CUBE_HALF), rng.uniform(-0.4, 0.4))
        tx, ty = rng.uniform(0.15, 0.2), rng.uniform(-0.05, 0.05)
        z = PLATE_HALF_HEIGHT if self.onto == "plate" else 0.0005
        set_layout_fixture(lay, self.onto, (tx, ty, z))
        if self.variants[variant] == "blocked":
            # the bar's underside sits just above the cube top: no room for the fingers
            set_layout_fixture(lay, "bridge", (self._slots_x[0], 0.0, 0.055 + BRIDGE_HALF[2]))
        return lay, variant

    def _far_cube(self, layout) -> int:
        xs = [layout_object(layout, c)[0] for c in CUBES]
        return int(np.argmin(xs))

    def feasible_modes(self, layout, variant):
        ok = np.ones(3, dtype=bool)
        if self.variants[variant] == "blocked":
            ok[self._far_cube(layout)] = False
        return ok

    def success(self, states):
        check = _on_plate if self.onto == "plate" else _in_zone
        return np.any(np.stack([check(states, c) for c in CUBES]), axis=0)

    def frame(self, layout):
        # The cube is the choice, so the frame is anchored at the target, x toward the
        # gripper's start: the three cubes then keep their slots in this frame.
        goal = layout_fixture(layout, self.onto)[:2]
        return np.array([goal[0], goal[1], 0.0]), _yaw_between(goal, layout[:2])


# ---------------------------------------------------------------------------------
# chain (long): two sub-goals, in either order, pushing or carrying the second
# ---------------------------------------------------------------------------------
class ChainTask(TaskFamily):
    """Two sub-goals: ``obj_a`` onto the plate and ``obj_b`` into the zone.

    Per init state, a ``bump`` may stand between ``obj_b`` and the zone, which blocks
    pushing it.

    Args:
        name: registry name.
        instruction: language instruction.
        obj_a: object for the plate.
        obj_b: object for the zone.

    Example:
        >>> ChainTask("t", "...", obj_a="red_cube", obj_b="blue_cube").modes
        ('a_then_b', 'b_then_a', 'a_then_push_b')
    """

    mode_docs = {
        "a_then_b": "carry A to the plate, then carry B to the zone",
        "b_then_a": "carry B to the zone, then carry A to the plate",
        "a_then_push_b": "carry A to the plate, then push B into the zone",
    }
    variants = ("open", "bump")

    def __init__(self, name, instruction, *, obj_a, obj_b):
        super().__init__(name, instruction)
        self.obj_a, self.obj_b = obj_a, obj_b

    def sample_layout(self, rng):
        variant = int(rng.integers(len(self.variants)))
        lay = empty_layout(gripper=_gripper_start(rng))
        # A on the -y half, B on the +y half; the plate and zone on the +x side
        ay = rng.uniform(-0.16, -0.1)
        by = rng.uniform(0.1, 0.16)
        set_layout_object(lay, self.obj_a, (rng.uniform(-0.2, -0.14), ay,
                                            object_half_height(self.obj_a)), rng.uniform(-0.4, 0.4))
        bx = rng.uniform(-0.16, -0.12)
        set_layout_object(lay, self.obj_b, (bx, by, object_half_height(self.obj_b)), 0.0)
        set_layout_fixture(lay, "plate", (rng.uniform(0.14, 0.19), ay + rng.uniform(-0.02, 0.02),
                                          PLATE_HALF_HEIGHT))
        set_layout_fixture(lay, "zone", (rng.uniform(0.12, 0.16), by + rng.uniform(-0.015, 0.015),
                                         0.0005))
        if self.variants[variant] == "bump":
            set_layout_fixture(lay, "bump", (rng.uniform(-0.02, 0.02), by + 0.1, BUMP_HALF[2]))
        return lay, variant

    def feasible_modes(self, layout, variant):
        return np.array([True, True, self.variants[variant] == "open"])

    def success(self, states):
        return _on_plate(states, self.obj_a) & _in_zone(states, self.obj_b)

    def frame(self, layout):
        return _frame_toward(layout, self.obj_a, "plate")


# ---------------------------------------------------------------------------------
# approach_push (held out): one push, three ways of getting behind the object
# ---------------------------------------------------------------------------------
class ApproachPushTask(TaskFamily):
    """Push a row of cubes along the table until ``obj``, the last, is in the zone.

    ``obj`` stands behind the cubes of ``row`` (nearly touching, in a line toward the
    zone); the closed gripper pushes ``obj``, which pushes the row. Every mode ends with
    the same straight push from behind ``obj``, so the objects' paths (a slide along
    the table, start to zone) are the same in every mode: only the end-effector's
    approach tells the modes apart. Modes: ``over`` (hop over ``obj`` and drop in behind
    it), ``left`` and ``right`` (descend beside it on the ``+y`` or ``-y`` side of the
    push and sweep round behind it low). The push length varies widely (``0.2`` to
    ``0.4`` m), variance of every object path that is no mode either: equal feature
    weights let the objects drown the end-effector's mode signal. It is the task of
    :data:`~torchrl_extoken.envs.suite.suites.HELD_OUT_SUITES`'s ``held_out`` suite, for
    testing token fitting on a task nobody tuned the encoder for. Every mode is
    feasible from every init state (one variant, ``open``).

    Args:
        name: registry name.
        instruction: language instruction.
        obj: the pushed object (success: it rests in the zone).
        row: the cubes standing in front of it, pushed along.

    Example:
        >>> task = ApproachPushTask("t", "push the row into the zone", obj="red_cube")
        >>> lay, var = task.sample_layout(np.random.default_rng(0))
        >>> task.modes, bool(task.feasible_modes(lay, var).all())
        (('over', 'left', 'right'), True)
    """

    mode_docs = {
        "over": "hop over the object, drop in behind it, push",
        "left": "descend on the push's +y side, sweep round behind the object low, push",
        "right": "descend on the push's -y side, sweep round behind the object low, push",
    }
    variants = ("open",)
    #: centre spacing (m) of the cubes in the row: 5 mm between faces
    _spacing = 2 * CUBE_HALF + 0.005

    def __init__(self, name, instruction, *, obj, row=("blue_cube", "green_cube")):
        super().__init__(name, instruction)
        self.obj, self.row = obj, tuple(row)

    def sample_layout(self, rng):
        lay = empty_layout(gripper=_gripper_start(rng))
        y0 = rng.uniform(-0.06, 0.06)
        x0 = rng.uniform(-0.17, -0.12)
        set_layout_object(lay, self.obj, (x0, y0, object_half_height(self.obj)), 0.0)
        for k, name in enumerate(self.row):
            set_layout_object(lay, name, (x0 + (k + 1) * self._spacing, y0,
                                          object_half_height(name)), 0.0)
        zx, zy = x0 + rng.uniform(0.2, 0.4), y0 + rng.uniform(-0.015, 0.015)
        set_layout_fixture(lay, "zone", (zx, zy, 0.0005))
        return lay, 0

    def feasible_modes(self, layout, variant):
        return np.ones(len(self.modes), dtype=bool)

    def success(self, states):
        return _in_zone(states, self.obj)

    def frame(self, layout):
        return _frame_toward(layout, self.obj, "zone")
