"""The env contract of the GRPO / ExToken pipeline, and :func:`check_grpo_env`, its checker.

What the trainer, the evaluation and the demo tools need from an env, and nothing more
(docs/CONTRACTS.md, "The GRPO env contract"):

1. a batched TorchRL env: ``batch_size == [N]``, and TorchRL's own
   :func:`~torchrl.envs.utils.check_env_specs` passes;
2. **reset onto given (task, init-state) pairs**: ``set_reset_targets(task_ids, init_ids)``
   before a reset, after which the env reports those ids;
3. **groups of G identical starts** (``group_repeats=G``): the sub-envs of a block of ``G``
   start from the same state and carry the same ``group_id``;
4. a ``"success"`` entry (bool ``[N, 1]``), which equals success at any time of the
   episode (the env terminates on success);
5. a ``"task_id"`` (int64 ``[N, 1]``) or an instruction entry;
6. the observation keys the policy reads (default ``("observation", "state")``);
7. a bounded action spec (the policy's bins span it).

:class:`~torchrl_extoken.envs.LiberoLikeEnv` meets it natively.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import NestedKey
from torchrl.data import Bounded
from torchrl.envs import EnvBase
from torchrl.envs.utils import check_env_specs

__all__ = ["check_grpo_env", "GRPOEnvContractError", "REQUIRED_OBSERVATIONS", "RESET_TARGETS",
           "require_reset_targets"]

#: the observation entries every GRPO env reports, beside the policy's own inputs
REQUIRED_OBSERVATIONS = ("task_id", "init_id", "group_id", "success")


class GRPOEnvContractError(ValueError):
    """An env misses parts of the GRPO env contract; ``problems`` lists each one."""

    def __init__(self, env, problems: list[str]):
        self.problems = list(problems)
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"{type(env).__name__} does not meet the GRPO env contract "
                         f"(docs/CONTRACTS.md, 'The GRPO env contract'):\n{lines}")


def _has(spec, key) -> bool:
    try:
        return spec[key] is not None
    except KeyError:
        return False


def check_grpo_env(
    env: EnvBase,
    *,
    observation_keys: Sequence[NestedKey] = (("observation", "state"),),
    instruction_key: NestedKey | None = None,
    check_specs: bool = True,
    distinct_init_states: bool = True,
) -> None:
    """Checks that ``env`` meets the GRPO env contract; raises one error naming every gap.

    The env is reset and stepped: a full reset onto chosen (task, init) ids, a second
    reset onto the same ids (a group's members, and reruns, must start identically), and
    one random step.

    Args:
        env (EnvBase): the env, with ``group_repeats`` set if it runs GRPO groups.

    Keyword Args:
        observation_keys (sequence of keys): the entries the policy reads. Defaults to
            ``[("observation", "state")]``.
        instruction_key (key, optional): an instruction entry that may stand in for
            ``"task_id"``.
        check_specs (bool): also run TorchRL's ``check_env_specs``. Defaults to ``True``.
        distinct_init_states (bool): also require that init ids 0 and 1 of one task give
            different starts, so an env that ignores the id and always starts alike is
            caught (the reproducibility check alone passes it). Set ``False`` for an env
            whose init states may coincide. Defaults to ``True``.

    Raises:
        GRPOEnvContractError: listing every part of the contract the env misses.

    Example:
        >>> from torchrl_extoken.envs import LiberoLikeEnv
        >>> check_grpo_env(LiberoLikeEnv("spatial", 4, tasks=[0, 1], group_repeats=2))
    """
    problems: list[str] = []
    if not isinstance(env, EnvBase):
        raise GRPOEnvContractError(env, [f"it is a {type(env).__name__}, not a TorchRL EnvBase"])
    if len(env.batch_size) != 1:
        problems.append(f"batch_size must be [N] (one batch dim of sub-envs), got "
                        f"{list(env.batch_size)}")
        raise GRPOEnvContractError(env, problems)
    n = env.batch_size[0]
    if check_specs:
        try:
            check_env_specs(env)
        except Exception as err:  # noqa: BLE001 - reported as a contract gap
            problems.append(f"TorchRL's check_env_specs fails: {err}")
    obs = env.observation_spec
    for key in observation_keys:
        if not _has(obs, key):
            problems.append(f"no observation entry {key!r} (the policy's input)")
    for key in REQUIRED_OBSERVATIONS:
        if key == "task_id" and instruction_key is not None and _has(obs, instruction_key):
            continue
        if not _has(obs, key):
            problems.append(f"no {key!r} entry in the observation spec"
                            + (" (or pass instruction_key=)" if key == "task_id" else ""))
    if _has(obs, "success") and obs["success"].dtype != torch.bool:
        problems.append(f"'success' must be bool, got {obs['success'].dtype}")
    if not isinstance(env.action_spec, Bounded):
        problems.append(f"the action spec must be Bounded (the policy's bins span it), got "
                        f"{type(env.action_spec).__name__}")
    setter = getattr(env, "set_reset_targets", None)
    if not callable(setter):
        problems.append("no set_reset_targets(task_ids, init_ids): the trainer resets each "
                        "sub-env onto a chosen (task, init state)")
    if problems:
        raise GRPOEnvContractError(env, problems)

    G = getattr(env, "group_repeats", None) or 1
    if n % G:
        raise GRPOEnvContractError(env, [f"group_repeats={G} does not divide the {n} sub-envs"])
    # targets among the tasks the env itself draws, and init ids 1, 0, 1, ... per group
    seen = env.reset()["task_id"].reshape(n).unique()
    block = torch.arange(n) // G
    tasks = seen[block % len(seen)]
    n_init = getattr(getattr(obs["init_id"], "space", None), "n", 2)
    inits = (block + 1) % min(int(n_init), 2)
    setter(tasks, inits)
    first = env.reset()
    setter(tasks, inits)
    again = env.reset()
    got_task, got_init = first["task_id"].reshape(n), first["init_id"].reshape(n)
    if not torch.equal(got_task, tasks) or not torch.equal(got_init, inits):
        problems.append(f"after set_reset_targets(task_ids={tasks.tolist()}, init_ids="
                        f"{inits.tolist()}) the env reported task_id {got_task.tolist()} and "
                        f"init_id {got_init.tolist()}")
    for key in observation_keys:
        a, b = first.get(key), again.get(key)
        if not torch.equal(a, b):
            problems.append(f"two resets onto the same (task, init) ids gave different {key!r}: "
                            "starts must be reproducible (GRPO compares rollouts of one start)")
        if G > 1:
            blocks = a.reshape(n // G, G, -1)
            if not torch.equal(blocks, blocks[:, :1].expand_as(blocks)):
                problems.append(f"the {G} members of a group (group_repeats={G}) start from "
                                f"different {key!r}")
    if distinct_init_states and int(n_init) >= 2:
        # every sub-env onto init 0, then onto init 1, of one task
        one_task = tasks[:1].expand(n).clone()
        setter(one_task, torch.zeros(n, dtype=torch.long))
        at_0 = env.reset()
        setter(one_task, torch.ones(n, dtype=torch.long))
        at_1 = env.reset()
        if all(torch.equal(at_0.get(key), at_1.get(key)) for key in observation_keys):
            problems.append(f"init ids 0 and 1 of task {int(one_task[0])} gave the same "
                            f"{list(observation_keys)}: resets ignore the init-state id "
                            "(pass distinct_init_states=False if its init states may coincide)")
    groups = first["group_id"].reshape(n // G, G)
    if not torch.equal(groups, groups[:, :1].expand_as(groups)):
        problems.append(f"the members of a group carry different group_ids: {groups.tolist()}")
    step = env.rand_step(first)
    success = step.get(("next", "success"), None)
    if success is None or success.dtype != torch.bool or success.shape != (n, 1):
        problems.append("a step must report ('next', 'success'), bool [N, 1]")
    if problems:
        raise GRPOEnvContractError(env, problems)


#: what the pipeline calls on a built env besides TorchRL's API, and what it is for
RESET_TARGETS = ("set_reset_targets(task_ids, init_ids)",
                 "the trainer, the evaluation and the demo tools reset each sub-env onto a "
                 "chosen (task, init state)")


def require_reset_targets(env, *, who: str, attributes: Sequence[str] = ()) -> None:
    """Raises unless ``env`` offers ``set_reset_targets`` and each of ``attributes``.

    A cheap part of :func:`check_grpo_env`, for the places that receive a built env: an
    env that lacks the method (a plain ``GymEnv`` or ``TransformedEnv``, whose attribute
    lookup ends in the gymnasium wrapper's ``AttributeError``) is named there, with what
    the pipeline needs and how to get it, instead of failing at its first reset.

    Args:
        env (EnvBase): the built env.

    Keyword Args:
        who (str): what received it, for the message (e.g. ``"collect_demos(env=...)"``).
        attributes (sequence of str): other attributes it must have (e.g. ``"num_envs"``).

    Raises:
        GRPOEnvContractError: naming each missing part.

    Example:
        >>> from torchrl.envs import GymEnv
        >>> require_reset_targets(GymEnv("Pendulum-v1"),
        ...                       who="collect_demos(env=...)")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_extoken.envs.contract.GRPOEnvContractError: GymEnv does not meet ...
    """
    problems = []
    if not callable(getattr(env, "set_reset_targets", None)):
        problems.append(f"{who} got an env with no {RESET_TARGETS[0]}: {RESET_TARGETS[1]}. "
                        "Wrap a gymnasium env in GymGRPOEnv (or give its GRPOEnvSpec), or add "
                        "the method; check_grpo_env lists every part of the contract")
    for name in attributes:
        if not hasattr(env, name):
            problems.append(f"{who} got an env with no {name!r} attribute (give it, or pass "
                            "the matching argument)")
    if problems:
        raise GRPOEnvContractError(env, problems)
