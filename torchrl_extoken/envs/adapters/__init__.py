"""Foreign envs that meet the GRPO env contract.

* :mod:`.gym`: any gymnasium env (:class:`~.gym.GymGRPOEnv`, :class:`~.gym.TaskSwitchingGymEnv`);
* :mod:`.libero`, :mod:`.libero_scenes`: real LIBERO scenes (:class:`~.libero.RealLiberoEnv`,
  extra ``[libero]``);
* :mod:`.metaworld`: Meta-World v3 (extra ``[metaworld]``).

They use only what every env shares (:mod:`torchrl_extoken.envs`' root modules), never the
embedded suite. The public names are exported by :mod:`torchrl_extoken.envs`.
"""
