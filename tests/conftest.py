import os

# offscreen rendering on headless machines; must be set before mujoco/dm_control import
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("RL_WARNINGS", "0")

import torch  # noqa: E402

# Two intra-op threads on two shared cores make the small models here ~10x slower.
torch.set_num_threads(1)
