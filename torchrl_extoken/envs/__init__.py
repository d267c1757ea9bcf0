"""The embedded LIBERO-like MuJoCo suite: scene, tasks, batched TorchRL env, experts, demos."""

from .batched_env import LiberoLikeEnv
from .contract import GRPOEnvContractError, check_grpo_env
from .demos import DemoDataset, generate_demos, load_demos
from .experts import ScriptedExpert
from .layout import LAYOUT_DIM, STATE_DIM
from .sim import ACTION_DIM, BatchedSim
from .suites import SPLITS, SUITES, Suite, get_suite, get_task, init_states

__all__ = [
    "check_grpo_env",
    "GRPOEnvContractError",
    "LiberoLikeEnv",
    "DemoDataset",
    "generate_demos",
    "load_demos",
    "ScriptedExpert",
    "BatchedSim",
    "Suite",
    "get_suite",
    "get_task",
    "init_states",
    "SUITES",
    "SPLITS",
    "STATE_DIM",
    "LAYOUT_DIM",
    "ACTION_DIM",
]

from .gym_env import LiberoLikeGymEnv, gym_id, register_envs  # noqa: E402

register_envs()
__all__ += ["LiberoLikeGymEnv", "gym_id", "register_envs"]
