"""The embedded LIBERO-like MuJoCo suite (scene, tasks, batched TorchRL env, experts, demos),
the GRPO env contract, and the foreign envs that meet it: any gymnasium env
(:class:`GymGRPOEnv`), Meta-World (extra ``[metaworld]``) and real LIBERO scenes
(:class:`RealLiberoEnv`, extra ``[libero]``). Neither extra is imported here: their
packages load when an env is built."""

from .batched_env import LiberoLikeEnv
from .contract import GRPOEnvContractError, check_grpo_env
from .demos import DemoDataset, generate_demos, load_demos
from .experts import ScriptedExpert
from .gym_contract import GymGRPOEnv, TaskSwitchingGymEnv
from .layout import LAYOUT_DIM, STATE_DIM
from .libero import RealLiberoEnv, libero_available
from .metaworld import make_metaworld_env, metaworld_demos, metaworld_env_spec
from .sim import ACTION_DIM, BatchedSim
from .spec import GRPOEnvSpec, env_sizes, env_spec, suite_env_spec
from .suites import HELD_OUT_SUITES, SPLITS, SUITES, Suite, get_suite, get_task, init_states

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
    "HELD_OUT_SUITES",
    "SPLITS",
    "STATE_DIM",
    "LAYOUT_DIM",
    "ACTION_DIM",
    "GymGRPOEnv",
    "TaskSwitchingGymEnv",
    "RealLiberoEnv",
    "libero_available",
    "make_metaworld_env",
    "metaworld_demos",
    "metaworld_env_spec",
    "GRPOEnvSpec",
    "env_spec",
    "suite_env_spec",
    "env_sizes",
]

from .gym_env import LiberoLikeGymEnv, gym_id, register_envs  # noqa: E402

register_envs()
__all__ += ["LiberoLikeGymEnv", "gym_id", "register_envs"]
