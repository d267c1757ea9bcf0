"""torchrl-extoken: ExToken structured exploration for RL fine-tuning of VLA policies.

A TorchRL plugin: the :class:`~torchrl_extoken.transforms.ExplorationTokenTransform`,
token-conditioned policies and losses, exploration tokens from demonstrations, and an
embedded LIBERO-like MuJoCo suite (:mod:`torchrl_extoken.envs`) for CPU iteration.
"""

__version__ = "0.1.0"
