"""N MuJoCo simulations of the tabletop scene, stepped together in one process.

This is the numpy core under :class:`~.env.LiberoLikeEnv`. Keeping it free of
torch makes it usable from the scripted experts and the gymnasium wrapper, and keeps
the per-step Python work to a minimum (one ``mj_step(nstep=frame_skip)`` call and a few
array copies per simulation).
"""

from __future__ import annotations

import mujoco
import numpy as np

from ..rendering import make_renderer
from .layout import EE_OFFSET, apply_layout, read_states
from .scene import (
    FINGER_MAX_OPEN,
    WORKSPACE_HIGH,
    WORKSPACE_LOW,
    SceneConfig,
    SceneIndex,
    build_model,
)

__all__ = ["BatchedSim", "set_control", "ACTION_DIM", "ACTION_SCALE"]

ACTION_DIM = 4
#: metres between the fingertip and its commanded target at full action
ACTION_SCALE = 0.05
_BAD_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
)
# a state beyond these bounds means the integrator blew up
_DIVERGED_QPOS = 10.0
_DIVERGED_QVEL = 100.0


def set_control(data: mujoco.MjData, ee_site: int, action: np.ndarray) -> None:
    """Writes one action ``[4]`` into ``data.ctrl``: the suite's control law.

    The fingertip target is the fingertip's current position plus ``ACTION_SCALE``
    times the xyz action, clipped to the workspace; the gripper command maps ``[-1, 1]``
    to fully open .. closed.

    Args:
        data: the simulation.
        ee_site: id of the fingertip site (``SceneIndex.ee_site``).
        action: ``(dx, dy, dz, gripper)`` in ``[-1, 1]``.

    Example:
        >>> from torchrl_extoken.envs.suite.layout import empty_layout
        >>> sim = BatchedSim(1); sim.reset([0], [empty_layout()])
        >>> set_control(sim.datas[0], sim.index.ee_site, np.array([0.0, 0.0, 0.0, 1.0]))
        >>> float(sim.datas[0].ctrl[3])
        0.0
    """
    # Targets are relative to where the fingertip is, not to the last target, so a
    # blocked gripper does not wind up a large hidden offset.
    target = data.site_xpos[ee_site] + action[:3] * ACTION_SCALE
    data.ctrl[:3] = np.clip(target, WORKSPACE_LOW, WORKSPACE_HIGH) - EE_OFFSET
    data.ctrl[3] = data.ctrl[4] = (1.0 - action[3]) * (0.5 * FINGER_MAX_OPEN)


class BatchedSim:
    """``n`` simulations of one scene model.

    Args:
        n: number of simulations.
        config: physics settings.

    Example:
        >>> from torchrl_extoken.envs.suite.layout import empty_layout
        >>> sim = BatchedSim(2)
        >>> sim.reset([0, 1], [empty_layout(), empty_layout()])
        >>> states, diverged = sim.step(np.zeros((2, 4)))
        >>> states.shape, diverged.tolist()
        ((2, 31), [False, False])
    """

    def __init__(self, n: int, config: SceneConfig = SceneConfig()):
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}.")
        self.config = config
        self.model = build_model(config)
        self.index = SceneIndex(self.model)
        self.datas = [mujoco.MjData(self.model) for _ in range(n)]
        self.n = n
        self._renderer = None

    def reset(self, ids, layouts) -> None:
        """Resets simulations ``ids`` to the given init-state vectors."""
        for i, layout in zip(ids, layouts):
            apply_layout(self.model, self.datas[i], self.index, np.asarray(layout))

    def states(self) -> np.ndarray:
        """Current ``[n, STATE_DIM]`` state matrix (a fresh copy)."""
        return read_states(self.datas, self.index)

    def step(
        self, actions: np.ndarray, active: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Applies ``actions [n, 4]`` for ``frame_skip`` physics steps.

        Args:
            actions: one action per simulation.
            active: optional boolean ``[n]``; inactive simulations are not stepped.

        Returns:
            ``(states [n, STATE_DIM], diverged [n] bool)``. A diverged simulation is
            left as it is; the caller ends its episode and resets it.
        """
        m, skip = self.model, self.config.frame_skip
        ee_site = self.index.ee_site
        diverged = np.zeros(self.n, dtype=bool)
        for i, d in enumerate(self.datas):
            if active is not None and not active[i]:
                continue
            set_control(d, ee_site, actions[i])
            mujoco.mj_step(m, d, nstep=skip)
            # MuJoCo resets a simulation whose qpos/qvel/qacc went bad and counts a
            # warning, so the counters catch blow-ups the finite check no longer sees
            if (
                any(d.warning[w].number for w in _BAD_WARNINGS)
                or not np.isfinite(d.qpos).all()
                or np.abs(d.qpos).max() > _DIVERGED_QPOS
                or np.abs(d.qvel).max() > _DIVERGED_QVEL
            ):
                diverged[i] = True
        return self.states(), diverged

    def render(self, ids=None) -> np.ndarray:
        """Offscreen RGB frames ``[len(ids), 3, H, W]`` uint8 from the ``agentview`` camera.

        The first call picks the GL backend (:func:`~..rendering.make_renderer`: the
        user's ``MUJOCO_GL``, else EGL or OSMesa, whichever works) and raises
        :class:`~..rendering.RenderingUnavailableError` when there is none.
        """
        if self._renderer is None:
            size = self.config.image_size
            self._renderer = make_renderer(self.model, height=size, width=size)
        ids = range(self.n) if ids is None else ids
        frames = []
        for i in ids:
            self._renderer.update_scene(self.datas[i], camera="agentview")
            frames.append(self._renderer.render().transpose(2, 0, 1))
        return np.stack(frames) if frames else np.zeros((0, 3, 1, 1), np.uint8)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
