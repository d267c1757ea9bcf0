"""torchrl-extoken: ExToken structured exploration for RL fine-tuning of VLA policies.

A TorchRL plugin: the :class:`~torchrl_extoken.transforms.ExplorationTokenTransform`,
token-conditioned policies and losses, exploration tokens from demonstrations, and an
embedded LIBERO-like MuJoCo suite (:mod:`torchrl_extoken.envs`) for CPU iteration.
"""

import os as _os

# MuJoCo picks its GL backend when it is first imported (TorchRL may import it before
# us). Headless machines have no display, so default to OSMesa, the software renderer
# that works on any CPU machine; MUJOCO_GL=egl is faster where a GPU EGL device exists.
_os.environ.setdefault("MUJOCO_GL", "osmesa")

__version__ = "0.1.0"
