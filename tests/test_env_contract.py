"""The GRPO env contract's checker: LiberoLikeEnv meets it, and every gap of another env is named."""

from __future__ import annotations

import pytest
from torchrl.envs import ExcludeTransform, GymEnv, TransformedEnv

from torchrl_extoken.envs import GRPOEnvContractError, LiberoLikeEnv, check_grpo_env


def test_the_embedded_suite_meets_the_contract_bare_grouped_and_transformed():
    check_grpo_env(LiberoLikeEnv("spatial", 6, tasks=[3, 7], group_repeats=3))
    check_grpo_env(LiberoLikeEnv("long", 2, split="eval"))
    check_grpo_env(TransformedEnv(LiberoLikeEnv("spatial", 4, group_repeats=2)),
                   check_specs=False)


def test_a_missing_success_entry_is_named():
    env = TransformedEnv(LiberoLikeEnv("spatial", 2), ExcludeTransform("success"))
    with pytest.raises(GRPOEnvContractError, match="no 'success' entry") as err:
        check_grpo_env(env, check_specs=False)
    assert len(err.value.problems) == 1


def test_an_unbatched_env_and_every_missing_entry_are_named():
    with pytest.raises(GRPOEnvContractError, match=r"batch_size must be \[N\]"):
        check_grpo_env(GymEnv("Pendulum-v1"))
    env = TransformedEnv(LiberoLikeEnv("spatial", 2), ExcludeTransform("task_id", "init_id"))
    with pytest.raises(GRPOEnvContractError) as err:
        check_grpo_env(env, check_specs=False)
    text = str(err.value)
    assert "no 'task_id' entry" in text and "no 'init_id' entry" in text
    with pytest.raises(GRPOEnvContractError, match="not a TorchRL EnvBase"):
        check_grpo_env(object())
