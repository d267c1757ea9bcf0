"""The embedded LIBERO-like MuJoCo suite: four LIBERO-named suites of multimodal tasks.

* :mod:`.scene`, :mod:`.layout`: the MuJoCo scene and the init-state / state vectors;
* :mod:`.tasks`, :mod:`.suites`: the task families and the suites with their fixed
  init states;
* :mod:`.sim`: :class:`~.sim.BatchedSim`, N simulations stepped together;
* :mod:`.env`: :class:`~.env.LiberoLikeEnv`, the batched TorchRL env, and its spec;
* :mod:`.experts`, :mod:`.demos`: the scripted multimodal experts and demo generation;
* :mod:`.gym_registry`: one simulation as a gymnasium env, registered per task.

The public names are exported by :mod:`torchrl_extoken.envs`.
"""
