"""Init states of the embedded suite: where every object and fixture starts.

An init state is a flat float vector (``LAYOUT_DIM`` numbers), so a task's whole init
set is one ``[n, LAYOUT_DIM]`` array that can be hashed, saved and compared. The
vector holds:

* the gripper's fingertip position (3);
* per free object, ``x, y, z, yaw`` (4 each, in :data:`~.scene.OBJECTS` order);
* per fixture, ``x, y, z`` (3 each, in :data:`~.scene.FIXTURES` order).

Inactive entities hold their :data:`~.scene.PARK_POSITIONS`.
"""

from __future__ import annotations

import mujoco
import numpy as np

from ..user_demos import StateLayout
from .scene import FINGER_MAX_OPEN, FIXTURES, OBJECTS, PARK_POSITIONS, SceneIndex

__all__ = [
    "LAYOUT_DIM",
    "STATE_DIM",
    "empty_layout",
    "layout_object",
    "layout_fixture",
    "set_layout_object",
    "set_layout_fixture",
    "apply_layout",
    "read_states",
    "state_object",
    "state_fixture",
    "EE_OFFSET",
]

LAYOUT_DIM = 3 + 4 * len(OBJECTS) + 3 * len(FIXTURES)
#: see docs/CONTRACTS.md for the state layout
STATE_DIM = 3 + 1 + 3 * len(OBJECTS) + 3 * len(FIXTURES)
#: the state's demo layout (end effector 0:3, gripper 3, each object's xyz; the fixtures
#: after them are not objects), for demos of the suite written to and read from files
SUITE_STATE_LAYOUT = StateLayout(ee=slice(0, 3), gripper=slice(3, 4),
                                 objects=[slice(4 + 3 * i, 7 + 3 * i) for i in range(len(OBJECTS))])
#: fingertip point (site "ee") relative to the slide joints' zero, world frame
EE_OFFSET = np.array([0.0, 0.0, 0.015])

_OBJ0 = 3
_FIX0 = 3 + 4 * len(OBJECTS)
_SOBJ0 = 4
_SFIX0 = 4 + 3 * len(OBJECTS)


def empty_layout(gripper=(0.0, 0.0, 0.15)) -> np.ndarray:
    """A layout with every object and fixture parked and the gripper at ``gripper``.

    Args:
        gripper: fingertip position.

    Example:
        >>> empty_layout().shape
        (34,)
    """
    vec = np.zeros(LAYOUT_DIM)
    vec[:3] = gripper
    for i, name in enumerate(OBJECTS):
        vec[_OBJ0 + 4 * i : _OBJ0 + 4 * i + 3] = PARK_POSITIONS[name]
    for i, name in enumerate(FIXTURES):
        vec[_FIX0 + 3 * i : _FIX0 + 3 * i + 3] = PARK_POSITIONS[name]
    return vec


def _obj_slice(name: str) -> slice:
    i = OBJECTS.index(name)
    return slice(_OBJ0 + 4 * i, _OBJ0 + 4 * i + 4)


def _fix_slice(name: str) -> slice:
    i = FIXTURES.index(name)
    return slice(_FIX0 + 3 * i, _FIX0 + 3 * i + 3)


def layout_object(layout: np.ndarray, name: str) -> np.ndarray:
    """``x, y, z, yaw`` of object ``name`` in ``layout``.

    Example:
        >>> layout_object(empty_layout(), "red_cube")[:2]
        array([1., 0.])
    """
    return layout[..., _obj_slice(name)]


def layout_fixture(layout: np.ndarray, name: str) -> np.ndarray:
    """``x, y, z`` of fixture ``name`` in ``layout``.

    Example:
        >>> float(layout_fixture(empty_layout(), "wall")[2])
        -1.0
    """
    return layout[..., _fix_slice(name)]


def set_layout_object(layout: np.ndarray, name: str, xyz, yaw: float = 0.0) -> None:
    """Places object ``name`` at ``xyz`` with heading ``yaw`` (in place).

    Example:
        >>> lay = empty_layout(); set_layout_object(lay, "red_cube", (0.1, 0.0, 0.02))
        >>> float(layout_object(lay, "red_cube")[0])
        0.1
    """
    layout[_obj_slice(name)] = (*xyz, yaw)


def set_layout_fixture(layout: np.ndarray, name: str, xyz) -> None:
    """Places fixture ``name`` at ``xyz`` (in place).

    Example:
        >>> lay = empty_layout(); set_layout_fixture(lay, "plate", (0.2, 0.0, 0.003))
        >>> float(layout_fixture(lay, "plate")[0])
        0.2
    """
    layout[_fix_slice(name)] = xyz


def apply_layout(
    model: mujoco.MjModel, data: mujoco.MjData, index: SceneIndex, layout: np.ndarray
) -> None:
    """Resets ``data`` to the init state ``layout`` (positions, zero velocity, open gripper).

    Args:
        model: the scene model.
        data: the simulation instance to reset.
        index: the model's :class:`~.scene.SceneIndex`.
        layout: one init-state vector.

    Example:
        >>> from torchrl_extoken.envs.suite.scene import build_model
        >>> m = build_model(); d = mujoco.MjData(m); apply_layout(m, d, SceneIndex(m), empty_layout())
    """
    mujoco.mj_resetData(model, data)
    q = layout[:3] - EE_OFFSET
    data.qpos[index.gripper_qpos] = q
    data.qpos[index.finger_qpos] = FINGER_MAX_OPEN
    for name in OBJECTS:
        x, y, z, yaw = layout[_obj_slice(name)]
        sl = index.object_qpos[name]
        data.qpos[sl] = (x, y, z, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
    for name in FIXTURES:
        data.mocap_pos[index.mocap[name]] = layout[_fix_slice(name)]
    data.ctrl[:3] = q
    data.ctrl[3:5] = FINGER_MAX_OPEN
    mujoco.mj_forward(model, data)


def read_states(datas, index: SceneIndex, out: np.ndarray | None = None) -> np.ndarray:
    """Reads the ``[len(datas), STATE_DIM]`` state matrix (docs/CONTRACTS.md).

    Args:
        datas: sequence of ``MjData``.
        index: the model's :class:`~.scene.SceneIndex`.
        out: optional preallocated output.

    Example:
        >>> from torchrl_extoken.envs.suite.scene import build_model
        >>> m = build_model(); d = mujoco.MjData(m); i = SceneIndex(m)
        >>> apply_layout(m, d, i, empty_layout()); read_states([d], i).shape
        (1, 31)
    """
    n = len(datas)
    if out is None:
        out = np.empty((n, STATE_DIM))
    for j, d in enumerate(datas):
        qpos = d.qpos
        out[j, 0:3] = d.site_xpos[index.ee_site]
        out[j, 3] = (qpos[index.finger_qpos[0]] + qpos[index.finger_qpos[1]]) / (
            2 * FINGER_MAX_OPEN
        )
        for i, name in enumerate(OBJECTS):
            out[j, _SOBJ0 + 3 * i : _SOBJ0 + 3 * i + 3] = qpos[index.object_qpos[name]][:3]
        out[j, _SFIX0:] = d.mocap_pos.reshape(-1)[: 3 * len(FIXTURES)]
    return out


def _xyz_slice(start: int, names: tuple[str, ...], name: str) -> slice:
    # the state vector holds one xyz triple per object, then one per fixture
    i = names.index(name)
    return slice(start + 3 * i, start + 3 * i + 3)


def state_object(states: np.ndarray, name: str) -> np.ndarray:
    """Object ``name``'s xyz columns of a state matrix ``[..., STATE_DIM]``.

    Example:
        >>> state_object(np.zeros((2, 31)), "blue_cube").shape
        (2, 3)
    """
    return states[..., _xyz_slice(_SOBJ0, OBJECTS, name)]


def state_fixture(states: np.ndarray, name: str) -> np.ndarray:
    """Fixture ``name``'s xyz columns of a state matrix ``[..., STATE_DIM]``.

    Example:
        >>> state_fixture(np.zeros((2, 31)), "plate").shape
        (2, 3)
    """
    return states[..., _xyz_slice(_SFIX0, FIXTURES, name)]
