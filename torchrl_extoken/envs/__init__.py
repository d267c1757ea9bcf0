"""Envs by audience: what every env shares, the embedded suite, and the adapters.

* this folder: what every env meets or uses: the GRPO env contract and its checker
  (:func:`check_grpo_env`), the spec the pipeline builds envs from (:class:`GRPOEnvSpec`),
  the starts of the sub-envs (:mod:`.starts`), the base of the batched simulator envs
  (:mod:`.base`), the demo dataset (:class:`DemoDataset`), demos from the user's data
  (:mod:`.user_demos`) and from their demo files (:mod:`.demo_files`: robomimic / LIBERO
  HDF5, extra ``[hdf5]``; LeRobot datasets, extra ``[lerobot]``; loaded when read);
* :mod:`.suite`: the embedded LIBERO-like MuJoCo suite (scene, tasks, :class:`LiberoLikeEnv`,
  experts, demo generation, gymnasium registration);
* :mod:`.adapters`: foreign envs that meet the contract: any gymnasium env
  (:class:`GymGRPOEnv`), Meta-World (extra ``[metaworld]``) and real LIBERO scenes
  (:class:`RealLiberoEnv`, extra ``[libero]``). Neither extra is imported here: their
  packages load when an env is built. No adapter imports the suite.
"""

from .adapters.gym import GymGRPOEnv, TaskSwitchingGymEnv
from .adapters.libero import RealLiberoEnv, libero_available
from .adapters.libero_spec import libero_env_spec
from .adapters.metaworld import (
    make_metaworld_env,
    metaworld_demos,
    metaworld_env_spec,
    metaworld_task_env,
)
from .contract import GRPOEnvContractError, check_grpo_env
from .dataset import DemoDataset, load_demos
from .demo_export import demos_to_hdf5, demos_to_lerobot
from .demo_file_checks import DemoFileError
from .demo_files import demos_from_hdf5
from .lerobot_files import demos_from_lerobot
from .spec import SPLITS, GRPOEnvSpec, env_sizes, env_spec, register_env_names
from .suite.demos import format_success_table, generate_demos
from .suite.env import LiberoLikeEnv, suite_env_spec
from .suite.experts import ScriptedExpert
from .suite.layout import LAYOUT_DIM, STATE_DIM, SUITE_STATE_LAYOUT
from .suite.sim import ACTION_DIM, BatchedSim
from .suite.suites import HELD_OUT_SUITES, SUITES, Suite, get_suite, get_task, init_states
from .user_demos import StateLayout

__all__ = [
    "check_grpo_env",
    "GRPOEnvContractError",
    "LiberoLikeEnv",
    "DemoDataset",
    "generate_demos",
    "load_demos",
    "demos_from_hdf5",
    "demos_from_lerobot",
    "demos_to_hdf5",
    "demos_to_lerobot",
    "DemoFileError",
    "StateLayout",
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
    "SUITE_STATE_LAYOUT",
    "LAYOUT_DIM",
    "ACTION_DIM",
    "GymGRPOEnv",
    "TaskSwitchingGymEnv",
    "RealLiberoEnv",
    "libero_available",
    "libero_env_spec",
    "make_metaworld_env",
    "metaworld_demos",
    "metaworld_env_spec",
    "metaworld_task_env",
    "format_success_table",
    "GRPOEnvSpec",
    "env_spec",
    "suite_env_spec",
    "env_sizes",
]

from .suite.gym_registry import LiberoLikeGymEnv, gym_id, register_envs  # noqa: E402

# the embedded suites' names stand for their specs in every pipeline argument
register_env_names(SUITES + HELD_OUT_SUITES, suite_env_spec)
register_envs()
__all__ += ["LiberoLikeGymEnv", "gym_id", "register_envs"]
