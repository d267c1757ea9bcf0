"""The tabletop scene shared by every task of the embedded suite.

One MuJoCo model holds every object any task can use. A task activates some of them
and parks the rest off the table, so one ``MjModel`` serves a whole suite and a batch
of ``MjData`` can mix tasks freely.

Layout of the scene (metres, table top at ``z = 0``):

* a gripper on ``x``/``y``/``z`` slide joints, driven by position actuators and
  gravity-compensated, with two finger slides (one position actuator each);
* four free objects: ``red_cube``, ``blue_cube``, ``green_cube`` and
  ``yellow_cylinder``;
* kinematic (mocap) fixtures that tasks move per init state: a ``plate`` (a flat
  disc objects can rest on), a ``zone`` (a visual target square, no collision), a
  ``wall`` (a tall obstacle whose height is set by sinking it into the table), a
  ``bump`` (a low ridge that blocks pushing) and a ``bridge`` (an overhead bar that
  blocks high carrying).
"""

from __future__ import annotations

import dataclasses
import warnings
from functools import lru_cache

import mujoco
import numpy as np

# Importing dm_control probes a rendering backend, GLFW first, whose init warns that
# DISPLAY is missing on every headless machine. Nothing here renders through dm_control
# (see .rendering), so that warning is noise.
with warnings.catch_warnings():
    warnings.filterwarnings("ignore", module="glfw")
    from dm_control import mjcf

__all__ = [
    "OBJECTS",
    "FIXTURES",
    "SceneConfig",
    "build_scene_xml",
    "build_model",
    "SceneIndex",
    "PARK_POSITIONS",
    "WORKSPACE_LOW",
    "WORKSPACE_HIGH",
    "FINGER_MAX_OPEN",
]

#: free objects, in the order they appear in the state vector
OBJECTS: tuple[str, ...] = ("red_cube", "blue_cube", "green_cube", "yellow_cylinder")
#: kinematic fixtures, in the order they appear in the state vector
FIXTURES: tuple[str, ...] = ("plate", "zone", "wall", "bump", "bridge")

CUBE_HALF = 0.02
CYL_RADIUS = 0.02
CYL_HALF_HEIGHT = 0.02
PLATE_RADIUS = 0.065
PLATE_HALF_HEIGHT = 0.003
ZONE_HALF = 0.06
WALL_HALF = (0.012, 0.30, 0.10)
BUMP_HALF = (0.012, 0.16, 0.018)
BRIDGE_HALF = (0.05, 0.40, 0.04)
#: gripper slide ranges (the reachable workspace of the fingertip point)
WORKSPACE_LOW = np.array([-0.30, -0.30, 0.0])
WORKSPACE_HIGH = np.array([0.30, 0.30, 0.20])
#: fingertip-point offset below the gripper body origin
FINGER_LENGTH = 0.06
FINGER_MAX_OPEN = 0.045

# Inactive objects and fixtures wait here: off the table for free objects (resting on
# the floor, out of reach of the gripper), under the table for fixtures.
PARK_POSITIONS: dict[str, np.ndarray] = {
    "red_cube": np.array([1.0, 0.0, CUBE_HALF]),
    "blue_cube": np.array([1.0, 0.3, CUBE_HALF]),
    "green_cube": np.array([1.0, 0.6, CUBE_HALF]),
    "yellow_cylinder": np.array([1.0, 0.9, CYL_HALF_HEIGHT]),
    "plate": np.array([0.0, 0.0, -1.0]),
    "zone": np.array([0.0, 0.0, -1.0]),
    "wall": np.array([0.0, 0.0, -1.0]),
    "bump": np.array([0.0, 0.0, -1.0]),
    "bridge": np.array([0.0, 0.0, -1.0]),
}


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Physics settings of the scene.

    Args:
        timestep: MuJoCo integration step, in seconds.
        frame_skip: MuJoCo steps per environment step (the control period is
            ``timestep * frame_skip``).
        image_size: side of the square offscreen camera, in pixels.

    Example:
        >>> SceneConfig().control_dt
        0.02
    """

    timestep: float = 0.002
    frame_skip: int = 10
    image_size: int = 64

    @property
    def control_dt(self) -> float:
        return round(self.timestep * self.frame_skip, 10)


def _rgba(name: str) -> list[float]:
    return {
        "red_cube": [0.85, 0.15, 0.15, 1],
        "blue_cube": [0.15, 0.3, 0.85, 1],
        "green_cube": [0.2, 0.7, 0.25, 1],
        "yellow_cylinder": [0.9, 0.8, 0.1, 1],
        "plate": [0.92, 0.92, 0.92, 1],
        "zone": [0.2, 0.8, 0.9, 0.35],
        "wall": [0.45, 0.35, 0.3, 1],
        "bump": [0.5, 0.5, 0.5, 1],
        "bridge": [0.35, 0.35, 0.45, 1],
    }[name]


def build_scene_xml(config: SceneConfig = SceneConfig()) -> str:
    """Builds the scene's MJCF with ``dm_control.mjcf`` and returns it as XML text.

    Args:
        config: the physics settings.

    Returns:
        The MJCF document, ready for ``mujoco.MjModel.from_xml_string``.

    Example:
        >>> xml = build_scene_xml()
        >>> "red_cube" in xml
        True
    """
    root = mjcf.RootElement(model="extoken_tabletop")
    root.compiler.angle = "radian"
    root.option.timestep = config.timestep
    root.option.cone = "elliptic"
    root.option.impratio = 5
    root.visual.quality.shadowsize = 0
    getattr(root.visual, "global").offwidth = max(config.image_size, 64)
    getattr(root.visual, "global").offheight = max(config.image_size, 64)
    root.default.geom.friction = [1.0, 0.01, 0.001]
    root.default.geom.solref = [0.01, 1]

    wb = root.worldbody
    wb.add("light", pos=[0, 0, 1.5], dir=[0, 0, -1], directional=True)
    # The floor is the table top: free objects rest on it everywhere, which is what lets
    # inactive objects wait off the table without falling.
    wb.add("geom", name="table", type="plane", size=[2, 2, 0.05], rgba=[0.6, 0.5, 0.4, 1])
    wb.add(
        "camera", name="agentview", pos=[0.0, -0.55, 0.55], xyaxes=[1, 0, 0, 0, 0.7, 0.7]
    )

    # gripper: the body origin sits FINGER_LENGTH above the fingertip point
    gripper = wb.add("body", name="gripper", pos=[0, 0, FINGER_LENGTH], gravcomp=1)
    for axis, vec in zip("xyz", np.eye(3)):
        lo, hi = WORKSPACE_LOW["xyz".index(axis)], WORKSPACE_HIGH["xyz".index(axis)]
        gripper.add(
            "joint",
            name=f"slide_{axis}",
            type="slide",
            axis=vec.tolist(),
            range=[lo, hi],
            limited=True,
            damping=40,
            armature=0.1,
        )
    gripper.add(
        "geom", name="palm", type="box", size=[0.02, 0.055, 0.012], pos=[0, 0, 0.012],
        mass=0.3, rgba=[0.2, 0.2, 0.2, 1],
    )
    gripper.add("site", name="ee", pos=[0, 0, -FINGER_LENGTH + 0.015], size=[0.005])
    for side, sign in (("left", 1.0), ("right", -1.0)):
        finger = gripper.add("body", name=f"finger_{side}", pos=[0, 0, 0], gravcomp=1)
        finger.add(
            "joint", name=f"finger_{side}", type="slide", axis=[0, sign, 0],
            range=[0.0, FINGER_MAX_OPEN], limited=True, damping=5, armature=0.01,
        )
        finger.add(
            "geom", name=f"finger_{side}_pad", type="box", size=[0.012, 0.006, 0.03],
            pos=[0, sign * 0.008, -FINGER_LENGTH + 0.03], mass=0.05,
            friction=[2.0, 0.02, 0.002], rgba=[0.25, 0.25, 0.25, 1],
            condim=4,
        )

    act_kp = 2000.0
    for axis in "xyz":
        root.actuator.add(
            "position", name=f"act_{axis}", joint=f"slide_{axis}", kp=act_kp,
            kv=120.0, ctrlrange=[-1, 1], forcerange=[-60, 60],
        )
    for side in ("left", "right"):
        root.actuator.add(
            "position", name=f"act_finger_{side}", joint=f"finger_{side}", kp=300.0,
            kv=10.0, ctrlrange=[0, FINGER_MAX_OPEN], forcerange=[-12, 12],
        )

    for name in OBJECTS:
        body = wb.add("body", name=name, pos=PARK_POSITIONS[name].tolist())
        body.add("freejoint", name=name)
        if name.endswith("cube"):
            body.add(
                "geom", name=name, type="box", size=[CUBE_HALF] * 3, mass=0.05,
                rgba=_rgba(name), condim=4, friction=[1.0, 0.01, 0.001],
            )
        else:
            body.add(
                "geom", name=name, type="cylinder", size=[CYL_RADIUS, CYL_HALF_HEIGHT],
                mass=0.05, rgba=_rgba(name), condim=4,
            )

    fixtures = {
        "plate": dict(type="cylinder", size=[PLATE_RADIUS, PLATE_HALF_HEIGHT]),
        "zone": dict(type="box", size=[ZONE_HALF, ZONE_HALF, 0.0005], contype=0, conaffinity=0),
        "wall": dict(type="box", size=list(WALL_HALF)),
        "bump": dict(type="box", size=list(BUMP_HALF)),
        "bridge": dict(type="box", size=list(BRIDGE_HALF)),
    }
    for name, geom_kwargs in fixtures.items():
        body = wb.add("body", name=name, mocap=True, pos=PARK_POSITIONS[name].tolist())
        body.add("geom", name=name, rgba=_rgba(name), **geom_kwargs)
    return root.to_xml_string()


@lru_cache(maxsize=8)
def build_model(config: SceneConfig = SceneConfig()) -> mujoco.MjModel:
    """Compiles the scene into an ``MjModel`` (cached per config).

    Args:
        config: the physics settings.

    Example:
        >>> model = build_model()
        >>> model.nu
        5
    """
    return mujoco.MjModel.from_xml_string(build_scene_xml(config))


class SceneIndex:
    """Address book of the compiled model: qpos/qvel/mocap slots for every entity.

    Looked up once per model so the simulation loop never searches by name.

    Args:
        model: a model built by :func:`build_model`.

    Example:
        >>> index = SceneIndex(build_model())
        >>> index.object_qpos["red_cube"].stop - index.object_qpos["red_cube"].start
        7
    """

    def __init__(self, model: mujoco.MjModel):
        def jnt(name):
            return model.joint(name)

        self.gripper_qpos = np.array([jnt(f"slide_{a}").qposadr[0] for a in "xyz"])
        self.gripper_qvel = np.array([jnt(f"slide_{a}").dofadr[0] for a in "xyz"])
        self.finger_qpos = np.array(
            [jnt("finger_left").qposadr[0], jnt("finger_right").qposadr[0]]
        )
        self.object_qpos = {}
        self.object_qvel = {}
        for name in OBJECTS:
            adr = int(jnt(name).qposadr[0])
            dadr = int(jnt(name).dofadr[0])
            self.object_qpos[name] = slice(adr, adr + 7)
            self.object_qvel[name] = slice(dadr, dadr + 6)
        self.mocap = {name: int(model.body(name).mocapid[0]) for name in FIXTURES}
        self.ee_site = int(model.site("ee").id)
        self.gripper_body_z0 = float(model.body("gripper").pos[2])
        self.object_geoms = {name: int(model.geom(name).id) for name in OBJECTS}
        self.finger_geoms = {
            int(model.geom("finger_left_pad").id),
            int(model.geom("finger_right_pad").id),
        }
