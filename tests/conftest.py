import os

# offscreen rendering on headless machines; must be set before mujoco/dm_control import
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("RL_WARNINGS", "0")
