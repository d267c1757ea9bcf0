"""The task registry: four suites named after LIBERO's, with fixed init-state sets.

=========  ===========================================  ==========  =========
suite      what varies (after LIBERO)                    families    max steps
=========  ===========================================  ==========  =========
spatial    where things are; one skill (carry past wall)  route       110
object     which object, and how it is moved              push_pick,  140
                                                          which
goal       the goal, in a shared set of objects           mixed       150
long       two chained sub-goals                          chain       260
=========  ===========================================  ==========  =========

Max steps follow LIBERO's 220/280/300/520 at half the count: our gripper covers the
table in about half the steps LIBERO's arm needs at its 20 Hz control rate.

Init states are fixed per task and split: the ``train`` and ``eval`` sets are drawn
from different seeds, and checked to be disjoint. Environments use ``train`` unless
told otherwise, so evaluation states cannot leak into training by default.
"""

from __future__ import annotations

import dataclasses
import zlib
from functools import cache

import numpy as np

from ...validation import check_one_of
from ..spec import N_INIT_STATES, SPLITS
from .tasks import ApproachPushTask, ChainTask, PushPickTask, RouteTask, TaskFamily, WhichTask

__all__ = ["Suite", "SUITES", "HELD_OUT_SUITES", "get_suite", "get_task", "init_states"]


@dataclasses.dataclass(frozen=True)
class Suite:
    """A named list of tasks sharing an episode length.

    Args:
        name: suite name (``spatial``, ``object``, ``goal`` or ``long``).
        tasks: the tasks, indexed by ``task_id``.
        max_steps: truncation horizon in environment steps.
        warmup_per_cluster: ExToken's warm-up demos per token for this suite (the paper
            uses 2, and 6 for long-horizon tasks).

    Example:
        >>> s = get_suite("long"); s.max_steps, len(s.tasks) >= 5
        (260, True)
    """

    name: str
    tasks: tuple[TaskFamily, ...]
    max_steps: int
    warmup_per_cluster: int = 2

    @property
    def task_names(self) -> list[str]:
        return [t.name for t in self.tasks]

    @property
    def instructions(self) -> list[str]:
        return [t.instruction for t in self.tasks]

    def task_id(self, name: str) -> int:
        if name not in self.task_names:
            raise ValueError(
                f"Unknown task {name!r} in suite {self.name!r}; expected one of {self.task_names}."
            )
        return self.task_names.index(name)

    def resolve_task(self, task: int | str) -> int:
        """The task id of ``task``, given by id or by name, checked against this suite.

        Example:
            >>> get_suite("spatial").resolve_task("blue_cube_to_plate")
            1
        """
        if isinstance(task, str):
            return self.task_id(task)
        if not 0 <= int(task) < len(self.tasks):
            raise ValueError(
                f"Task id {task} out of range for suite {self.name!r}: "
                f"expected 0 <= id < {len(self.tasks)}."
            )
        return int(task)


def _spatial() -> Suite:
    return Suite(
        "spatial",
        (
            RouteTask("red_cube_to_plate", "pick up the red cube and place it on the plate",
                      obj="red_cube"),
            RouteTask("blue_cube_to_plate", "pick up the blue cube and place it on the plate",
                      obj="blue_cube", distractors=("green_cube",)),
            RouteTask("green_cube_to_zone", "carry the green cube past the wall into the zone",
                      obj="green_cube", onto="zone"),
            RouteTask("cylinder_to_plate", "put the yellow cylinder on the plate",
                      obj="yellow_cylinder", distractors=("red_cube",)),
            RouteTask("red_cube_to_zone", "move the red cube behind the wall into the zone",
                      obj="red_cube", onto="zone", distractors=("blue_cube", "green_cube")),
            RouteTask("red_on_blue", "stack the red cube on the blue cube",
                      obj="red_cube", onto="blue_cube"),
            RouteTask("blue_cube_to_zone", "carry the blue cube around the wall into the zone",
                      obj="blue_cube", onto="zone", distractors=("red_cube",)),
            RouteTask("green_cube_to_plate", "pick up the green cube and place it on the plate",
                      obj="green_cube", distractors=("yellow_cylinder", "blue_cube")),
            RouteTask("cylinder_to_zone", "put the yellow cylinder in the zone behind the wall",
                      obj="yellow_cylinder", onto="zone", distractors=("green_cube",)),
            RouteTask("blue_on_red", "stack the blue cube on the red cube",
                      obj="blue_cube", onto="red_cube", distractors=("yellow_cylinder",)),
        ),
        max_steps=110,
    )


def _object() -> Suite:
    return Suite(
        "object",
        (
            PushPickTask("red_cube_to_zone", "move the red cube into the zone", obj="red_cube"),
            PushPickTask("blue_cube_to_zone", "move the blue cube into the zone",
                         obj="blue_cube", distractors=("red_cube",)),
            PushPickTask("cylinder_to_zone", "move the yellow cylinder into the zone",
                         obj="yellow_cylinder"),
            PushPickTask("green_cube_to_zone", "move the green cube into the zone",
                         obj="green_cube", distractors=("yellow_cylinder", "red_cube")),
            WhichTask("any_cube_to_plate", "put a cube on the plate"),
            WhichTask("any_cube_to_zone", "put any one of the cubes in the zone", onto="zone"),
        ),
        max_steps=140,
    )


def _goal() -> Suite:
    return Suite(
        "goal",
        (
            RouteTask("red_cube_on_plate", "put the red cube on the plate", obj="red_cube",
                      distractors=("blue_cube", "yellow_cylinder")),
            PushPickTask("blue_cube_in_zone", "put the blue cube in the zone", obj="blue_cube",
                         distractors=("red_cube", "yellow_cylinder")),
            RouteTask("green_on_red", "stack the green cube on the red cube", obj="green_cube",
                      onto="red_cube", distractors=("blue_cube",)),
            WhichTask("a_cube_on_plate", "put one cube on the plate"),
            PushPickTask("cylinder_in_zone", "put the yellow cylinder in the zone",
                         obj="yellow_cylinder", distractors=("green_cube", "blue_cube")),
            RouteTask("blue_on_green", "stack the blue cube on the green cube", obj="blue_cube",
                      onto="green_cube", distractors=("red_cube",)),
            PushPickTask("green_cube_in_zone", "put the green cube in the zone",
                         obj="green_cube", distractors=("blue_cube", "red_cube")),
            RouteTask("red_on_green", "stack the red cube on the green cube", obj="red_cube",
                      onto="green_cube", distractors=("yellow_cylinder",)),
            RouteTask("cylinder_on_plate", "put the yellow cylinder on the plate",
                      obj="yellow_cylinder", distractors=("red_cube", "green_cube")),
            WhichTask("a_cube_in_zone", "put one cube in the zone", onto="zone"),
        ),
        max_steps=150,
    )


def _long() -> Suite:
    pairs = [
        ("red_cube", "blue_cube"),
        ("green_cube", "red_cube"),
        ("yellow_cylinder", "blue_cube"),
        ("blue_cube", "green_cube"),
        ("red_cube", "yellow_cylinder"),
        ("green_cube", "blue_cube"),
        ("blue_cube", "red_cube"),
        ("yellow_cylinder", "green_cube"),
        ("green_cube", "yellow_cylinder"),
        ("blue_cube", "yellow_cylinder"),
    ]

    def words(o):
        return o.replace("_", " ")

    tasks = tuple(
        ChainTask(f"{a}_plate_{b}_zone",
                  f"put the {words(a)} on the plate and the {words(b)} in the zone",
                  obj_a=a, obj_b=b)
        for a, b in pairs
    )
    return Suite("long", tasks, max_steps=260, warmup_per_cluster=6)


def _held_out() -> Suite:
    return Suite(
        "held_out",
        (
            ApproachPushTask("push_row_to_zone",
                             "push the row of cubes until the red cube is in the zone",
                             obj="red_cube"),
        ),
        max_steps=140,
    )


_BUILDERS = {"spatial": _spatial, "object": _object, "goal": _goal, "long": _long}
SUITES: tuple[str, ...] = tuple(_BUILDERS)
#: suites outside the LIBERO-like four, for measuring methods on tasks nobody tuned for:
#: ``held_out`` holds one push task whose object paths are the same in every mode
#: (:class:`~.tasks.ApproachPushTask`). :func:`get_suite` knows them; :data:`SUITES`,
#: which benchmarks and the gym registry iterate, does not list them.
HELD_OUT_SUITES: tuple[str, ...] = ("held_out",)
_BUILDERS["held_out"] = _held_out


@cache
def get_suite(name: str) -> Suite:
    """Returns the suite called ``name``.

    Args:
        name: one of :data:`SUITES` or :data:`HELD_OUT_SUITES`.

    Raises:
        ValueError: for an unknown suite name.

    Example:
        >>> get_suite("spatial").tasks[0].instruction
        'pick up the red cube and place it on the plate'
    """
    check_one_of("suite", name, SUITES + HELD_OUT_SUITES)
    return _BUILDERS[name]()


def get_task(suite: str, task: int | str) -> TaskFamily:
    """Returns one task of a suite, by index or by name.

    Args:
        suite: suite name.
        task: task id (index) or task name.

    Example:
        >>> get_task("object", "red_cube_to_zone").modes
        ('push', 'drag', 'pick')
    """
    s = get_suite(suite)
    return s.tasks[s.resolve_task(task)]


@cache
def _init_states(suite: str, task_name: str, split: str, n: int):
    task = get_task(suite, task_name)
    seed = zlib.crc32(f"{suite}/{task_name}/{split}".encode())
    rng = np.random.default_rng(seed)
    layouts, variants = zip(*(task.sample_layout(rng) for _ in range(n)))
    layouts = np.stack(layouts)
    layouts.setflags(write=False)
    variants = np.asarray(variants)
    variants.setflags(write=False)
    return layouts, variants


def init_states(
    suite: str, task: int | str, split: str = "train", n: int = N_INIT_STATES
) -> tuple[np.ndarray, np.ndarray]:
    """The fixed init-state set of one task and split.

    Args:
        suite: suite name.
        task: task id or name.
        split: ``"train"`` or ``"eval"``; the two sets are disjoint.
        n: number of states (the first ``n`` of the split's fixed sequence).

    Returns:
        ``(layouts [n, LAYOUT_DIM], variants [n])``, read-only.

    Example:
        >>> lay, var = init_states("spatial", 0, "eval")
        >>> lay.shape
        (50, 34)
    """
    check_one_of("split", split, SPLITS)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}.")
    name = get_task(suite, task).name
    return _init_states(suite, name, split, int(n))
