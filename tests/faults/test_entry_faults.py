"""The public entry points of the README and the examples, given bad arguments.

Each entry point has a table of its arguments' kinds and documented ranges; the cases
are generated from it (:func:`fault_battery.cases_of`), plus the cases only that entry
point has (a demo of the wrong width, an env whose episodes outrun its spec, an env
whose action bounds outrun the policy's bins). Every call uses tiny inputs, and a bad
argument must be named before any work starts.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest
import torch
from fault_battery import (
    INF,
    NAN,
    Choice,
    Count,
    Fault,
    Flag,
    Real,
    Tasks,
    Text,
    cases_of,
    expect_fault,
)

from torchrl_extoken.envs import GRPOEnvSpec, LiberoLikeEnv, env_spec
from torchrl_extoken.envs.user_demos import StateLayout, demos_from_trajectories
from torchrl_extoken.evaluation import evaluate
from torchrl_extoken.modules import ExTokenActor
from torchrl_extoken.recipes import make_env, prepare_rl
from torchrl_extoken.tokens import fit_tokens
from torchrl_extoken.training import chunk_dataset, warmup
from torchrl_extoken.transforms import ExplorationTokenTransform


def table(entry: str, kinds: dict, extra: list[Fault] = ()) -> list[Fault]:
    """The generated cases of every argument in ``kinds``, then the entry's own ``extra``."""
    out = []
    for name, kind in kinds.items():
        out += [dataclasses.replace(c, id=f"{entry}-{c.id}", extra={"arg": name})
                for c in cases_of(name, kind)]
    return out + [dataclasses.replace(c, id=f"{entry}-{c.id}") for c in extra]


def ids(cases):
    return [c.id for c in cases]


def call_with(case: Fault, fn, **base):
    """``fn(**base, arg=value)`` for a generated case, ``fn(**base, **value)`` for an extra."""
    kwargs = {case.extra["arg"]: case.value} if "arg" in case.extra else dict(case.value)
    return fn(**{**base, **kwargs})


# ----------------------------------------------------------------------------- ExTokenActor
ACTOR_ARGS = {
    "num_tokens": Count(0), "chunk_size": Count(1), "state_dim": Count(1),
    "action_dim": Count(1), "num_bins": Count(1), "d_model": Count(1), "num_layers": Count(1),
    "num_heads": Count(1), "num_tasks": Count(1, optional=True), "text_buckets": Count(1),
    "temperature": Real(0, low_open=True), "noise_std": Real(0, low_open=True),
    "noise_correlation": Real(0, 1, high_open=True), "seed": Count(None, optional=True),
    "decoding": Choice(("argmax", "mean")), "sampling": Choice(("bins", "gaussian")),
    "log_prob_level": Choice(("chunk", "element")),
    "action_head": Choice(("bins", "continuous")),
    "trunk": Choice(("transformer", "mlp")),
    "instruction": Choice(("hash", "task_id", "none")),
    "return_dist_params": Flag(),
}
ACTOR_CASES = table("ExTokenActor", ACTOR_ARGS, [
    Fault("low-above-high", dict(low=1.0, high=-1.0), ("low", "high", "1.0", "-1.0")),
    Fault("low-nan", dict(low=NAN), ("low", "nan")),
    Fault("high-inf", dict(high=INF), ("high", "inf")),
])


@pytest.mark.parametrize("case", ACTOR_CASES, ids=ids(ACTOR_CASES))
def test_actor_faults(case):
    expect_fault("ExTokenActor", case, lambda: call_with(
        case, ExTokenActor, num_tokens=2, chunk_size=4, d_model=8, num_layers=1, num_heads=1))


# ----------------------------------------------------------------- ExplorationTokenTransform
TRANSFORM_ARGS = {
    "num_tokens": Count(1), "source": Choice(("uniform", "fixed", "selector")),
    "assignment": Choice(("per_rollout", "per_group")), "seed": Count(None, optional=True),
    "group_memory": Count(1),
}
TRANSFORM_CASES = table("ExplorationTokenTransform", TRANSFORM_ARGS, [
    Fault("fixed-out-of-range", dict(source="fixed", fixed_token=3), ("fixed_token", "3", "[0, 3)")),
    Fault("fixed-float", dict(source="fixed", fixed_token=1.5), ("fixed_token", "1.5")),
    Fault("fixed-missing", dict(source="fixed"), ("fixed_token", "source='fixed'")),
    Fault("selector-missing", dict(source="selector"), ("selector", "source='selector'")),
    Fault("mask-width", dict(token_mask=torch.ones(2, 2, dtype=torch.bool)),
          ("token_mask", "[num_tasks, 3]", "[2, 2]")),
    Fault("mask-float", dict(token_mask=torch.ones(2, 3)), ("token_mask", "bool", "float32"),
          error=TypeError),
])


@pytest.mark.parametrize("case", TRANSFORM_CASES, ids=ids(TRANSFORM_CASES))
def test_exploration_token_transform_faults(case):
    base = {} if "num_tokens" == case.extra.get("arg") else {"num_tokens": 3}
    expect_fault("ExplorationTokenTransform", case,
                 lambda: call_with(case, ExplorationTokenTransform, **base))


# ----------------------------------------------------------------------------- make_env
MAKE_ENV_ARGS = {
    "num_envs": Count(1), "group_repeats": Count(1, optional=True),
    "chunk_size": Count(1, optional=True), "num_workers": Count(0),
    "split": Choice(("train", "eval")), "seed": Count(None, optional=True),
}
MAKE_ENV_CASES = table("make_env", MAKE_ENV_ARGS, [
    Fault("suite-unknown", dict(suite="spatail"), ("suite", "'spatail'", "'spatial'")),
    Fault("suite-int", dict(suite=3), ("suite", "3", "'spatial'")),
    Fault("tokens-unknown", dict(tokens="random"), ("tokens", "'random'", "'uniform'")),
    Fault("repeats-not-dividing", dict(num_envs=3, group_repeats=2),
          ("num_envs=3", "group_repeats=2", "multiple")),
])


@pytest.mark.parametrize("case", MAKE_ENV_CASES, ids=ids(MAKE_ENV_CASES))
def test_make_env_faults(case):
    expect_fault("make_env", case, lambda: call_with(case, make_env, suite="spatial"))


# ---------------------------------------------------------------- GRPOEnvSpec and env_spec
def _factory(num_envs, *, max_steps=None, **kwargs):
    return LiberoLikeEnv("spatial", num_envs, max_steps=max_steps)


SPEC_ARGS = {"max_steps": Count(1), "n_init_states": Count(1), "warmup_per_cluster": Count(1),
             "selects_tasks": Flag(), "name": Text(optional=False)}
SPEC_CASES = table("GRPOEnvSpec", SPEC_ARGS, [
    Fault("task_names-empty", dict(task_names=()), ("task_names", "empty")),
    Fault("factory-not-callable", dict(factory=3), ("factory", "callable", "int"),
          error=TypeError),
    Fault("instructions-count", dict(instructions=("a", "b")), ("2 instructions", "1 tasks")),
])


@pytest.mark.parametrize("case", SPEC_CASES, ids=ids(SPEC_CASES))
def test_env_spec_faults(case):
    expect_fault("GRPOEnvSpec", case, lambda: call_with(
        case, GRPOEnvSpec, name="mine", factory=_factory, task_names=("push",), max_steps=8))


SPEC_USE_CASES = [
    Fault("env_spec-unknown", "spatail", ("suite", "'spatail'", "'spatial'")),
    Fault("env_spec-int", 3, ("GRPOEnvSpec", "3"), error=TypeError),
    Fault("task-float", dict(tasks=[0.5]), ("Task id 0.5", "int", "[0, 10)")),
    Fault("task-out-of-range", dict(tasks=[10]), ("Task id 10", "0 <= id < 10")),
    Fault("task-unknown-name", dict(tasks=["nope"]), ("'nope'", "expected one of")),
    Fault("split-unknown", dict(split="test"), ("split", "'test'", "'train'")),
    Fault("n_init_states-above", dict(n_init_states=51), ("n_init_states", "51", "[1, 50]")),
    Fault("episodes-outrun-spec", dict(spec_max_steps=12, max_steps=24),
          ("max_steps=12", "24")),
]


@pytest.mark.parametrize("case", SPEC_USE_CASES, ids=ids(SPEC_USE_CASES))
def test_env_spec_use_faults(case):
    if not isinstance(case.value, dict):
        expect_fault("env_spec", case, lambda: env_spec(case.value))
        return
    kwargs = dict(case.value)
    if "spec_max_steps" in kwargs:
        # the factory builds episodes of its own length, ignoring the one asked for
        spec = GRPOEnvSpec("mine", functools.partial(_fixed_length, kwargs.pop("max_steps")),
                           env_spec("spatial").task_names, max_steps=kwargs.pop("spec_max_steps"))
        expect_fault("env_spec", case, lambda: spec.make(2))
        return
    expect_fault("env_spec", case, lambda: env_spec("spatial").make(1, **kwargs))


def _fixed_length(length, num_envs, *, max_steps=None, **kwargs):
    return LiberoLikeEnv("spatial", num_envs, max_steps=length)


# --------------------------------------------------------------------- demos_from_trajectories
LAYOUT = StateLayout(ee=slice(0, 3), gripper=slice(3, 4), objects=[slice(4, 7)])


def _traj(T=5, S=7, A=4, **over):
    return {"observation": torch.rand(T + 1, S), "action": torch.rand(T, A), "task_id": 0,
            "success": True, **over}


DEMO_CASES = table("demos_from_trajectories", {"max_steps": Count(1, optional=True)}, [
    Fault("empty", dict(trajectories=[]), ("trajectories", "empty")),
    Fault("task-float", dict(trajectories=[_traj(task_id=0.5)]), ("task_id", "0.5", "[0, 1)")),
    Fault("task-float-tensor", dict(trajectories=[_traj(task_id=torch.tensor(0.0))]),
          ("task_id", "tensor(0.)", "[0, 1)")),
    Fault("task-out-of-range", dict(trajectories=[_traj(task_id=1)]), ("task_id", "1", "[0, 1)")),
    Fault("task-missing", dict(trajectories=[{k: v for k, v in _traj().items()
                                              if k != "task_id"}]), ("task_id", "None")),
    Fault("init-float", dict(trajectories=[_traj(init_id=2.5)]), ("init_id", "2.5", ">= -1")),
    Fault("mode-str", dict(trajectories=[_traj(mode="a")]), ("mode", "'a'", ">= -1")),
    Fault("state-nan", dict(trajectories=[_traj(observation=torch.full((6, 7), NAN))]),
          ("Trajectory 0", "non-finite")),
    Fault("action-inf", dict(trajectories=[_traj(action=torch.full((5, 4), INF))]),
          ("Trajectory 0", "non-finite")),
    Fault("length-mismatch", dict(trajectories=[_traj(action=torch.rand(6, 4))]),
          ("[T + 1, S]", "[6, 7]", "[6, 4]")),
    Fault("action-1d", dict(trajectories=[_traj(action=torch.rand(5))]), ("[T, A]", "[5]")),
    Fault("no-action", dict(trajectories=[{"observation": torch.rand(6, 7), "task_id": 0}]),
          ("'action'",)),
    Fault("width-mismatch", dict(trajectories=[_traj(), _traj(S=8)]),
          ("Trajectory 1", "S=8", "S=7")),
    Fault("state-narrower-than-layout", dict(trajectories=[_traj(S=5)]), ("5",)),
    Fault("max_steps-short", dict(max_steps=3), ("max_steps=3", "5 actions")),
    Fault("task_names-empty", dict(task_names=[]), ("task_names", "empty")),
    Fault("instructions-count", dict(instructions=["a", "b"]), ("2 instructions", "1 tasks")),
])


@pytest.mark.parametrize("case", DEMO_CASES, ids=ids(DEMO_CASES))
def test_demos_from_trajectories_faults(case):
    expect_fault("demos_from_trajectories", case, lambda: call_with(
        case, demos_from_trajectories, trajectories=[_traj()], layout=LAYOUT,
        task_names=["push"]))


# ------------------------------------------------------------------------ fit_tokens, warmup
@functools.cache
def _demos(S=31, A=4, n=4, T=8, tasks=1):
    trajs = [_traj(T=T, S=S, A=A, task_id=i % tasks, init_id=i) for i in range(n)]
    return demos_from_trajectories(trajs, LAYOUT, task_names=[f"t{i}" for i in range(tasks)])


FIT_ARGS = {"per_task": Flag(), "seed": Count(None), "success_only": Flag(),
            "n_init": Count(1), "n_reference": Count(1, integral_ok=True)}
FIT_CASES = table("fit_tokens", FIT_ARGS, [
    Fault("K-zero", dict(K=0), ("K", "0", ">= 1")),
    Fault("K-float", dict(K=2.5), ("K", "2.5")),
    Fault("K-str", dict(K="many"), ("K", "'many'", "'auto'")),
    Fault("K-nan", dict(K=NAN), ("K", "nan")),
    Fault("K-above-demos", dict(K=9), ("K=9", "4 demos", "using K=4"), error=None),
    Fault("dataset-not-demos", dict(dataset=[1, 2]), ("dataset", "DemoDataset", "list"),
          error=TypeError),
    Fault("tasks-unknown", dict(tasks=[5]), ("task", "5")),
    *[dataclasses.replace(c, value={"K": "auto", "K_max": c.value})
      for c in cases_of("K_max", Count(2, optional=True, integral_ok=True))],
    *[Fault(f"features-{tag}", dict(features=value), ("features", shown, "'auto'"))
      for tag, value, shown in (("misspelt", "atuo", "'atuo'"), ("upper", "AUTO", "'AUTO'"),
                                ("empty", "", "''"), ("int", 3, "3"), ("true", True, "True"),
                                ("nan", NAN, "nan"), ("list", ["ee"], "['ee']"),
                                ("dict", {"ee": 1.0}, "{'ee': 1.0}"),
                                ("tensor", torch.ones(2), "tensor([1., 1.])"),
                                ("array", np.ones(2), "array([1., 1.])"))],
    Fault("features-auto-global", dict(features="auto", per_task=False),
          ("features='auto'", "per task")),
    Fault("features-auto-pca", dict(features="auto", encoder="pca"),
          ("features='auto'", "PCA", "pca_dim")),
    Fault("features-auto-precomputed", dict(features="auto", encoder="precomputed"),
          ("features='auto'", "PrecomputedEncoder", "StatePathEncoder")),
])


def _encoder(name):
    from torchrl_extoken.tokens import PrecomputedEncoder, StatePathEncoder

    return (StatePathEncoder(pca_dim=2) if name == "pca" else
            PrecomputedEncoder())


@pytest.mark.parametrize("case", FIT_CASES, ids=ids(FIT_CASES))
def test_fit_tokens_faults(case):
    if isinstance(case.value, dict) and isinstance(case.value.get("encoder"), str):
        case = dataclasses.replace(case, value={**case.value,
                                                "encoder": _encoder(case.value["encoder"])})
    expect_fault("fit_tokens", case, lambda: call_with(case, fit_tokens, dataset=_demos(), K=2))


WARMUP_ARGS = {"steps": Count(0), "batch_size": Count(1), "lr": Real(0, low_open=True),
               "lr_schedule": Choice(("constant", "cosine")), "lr_floor": Real(0, 1),
               "weight_decay": Real(0), "max_grad_norm": Real(0, low_open=True, optional=True),
               "seed": Count(None), "checkpoint_every": Count(1), "resume": Flag(),
               "log_every": Count(1), "val_every": Count(1),
               "patience": Count(1, optional=True)}
WARMUP_CASES = table("warmup", WARMUP_ARGS, [
    Fault("data-not-td", dict(data=[1, 2]), ("data", "list"), error=TypeError),
])


@functools.cache
def _chunks():
    return chunk_dataset(_demos(), chunk_size=4)


@pytest.mark.parametrize("case", WARMUP_CASES, ids=ids(WARMUP_CASES))
def test_warmup_faults(case):
    actor = ExTokenActor(num_tokens=0, chunk_size=4, d_model=8, num_layers=1, num_heads=1,
                         instruction="none")
    expect_fault("warmup", case, lambda: call_with(case, warmup, policy=actor, data=_chunks(),
                                                  steps=1, progress=False))


# ----------------------------------------------------------------------------- evaluate
EVAL_ARGS = {"n_init_states": Count(1), "split": Choice(("train", "eval")), "seed": Count(None),
             "num_envs": Count(1, optional=True), "max_steps": Count(1, optional=True),
             "deterministic": Flag(), "record_paths": Flag(), "tasks": Tasks(10)}
EVAL_CASES = table("evaluate", EVAL_ARGS, [
    Fault("n_init_states-above", dict(n_init_states=51), ("n_init_states", "51", "50")),
    Fault("tasks-repeated", dict(tasks=[0, 0]), ("tasks", "distinct", "[0, 0]")),
    Fault("token-out-of-range", dict(tokens=5), ("5", "[0, 2)")),
    Fault("tokens-unknown", dict(tokens="random"), ("tokens", "'random'")),
    Fault("suite-unknown", dict(suite="spatail"), ("suite", "'spatail'")),
    Fault("wide-env-bounds", dict(suite="wide"), ("[-1, 1]", "[-2, 2]", "unreachable"),
          error=None),
])


def _wide_factory(num_envs, **kwargs):
    env = LiberoLikeEnv("spatial", num_envs, **{k: v for k, v in kwargs.items()
                                                 if k in ("tasks", "split", "n_init_states",
                                                          "init_state_mode", "max_steps")})
    env.action_spec = env.action_spec.__class__(-2.0, 2.0, shape=env.action_spec.shape)
    return env


@pytest.mark.parametrize("case", EVAL_CASES, ids=ids(EVAL_CASES))
def test_evaluate_faults(case):
    actor = ExTokenActor(num_tokens=2, chunk_size=8, d_model=8, num_layers=1, num_heads=1,
                         instruction="task_id", num_tasks=10, seed=0)
    base = dict(actor=actor, suite="spatial", tasks=[0], n_init_states=1, max_steps=8,
                progress=False)
    if case.value == dict(suite="wide"):
        spatial = env_spec("spatial")
        base["suite"] = GRPOEnvSpec("wide", _wide_factory, spatial.task_names, max_steps=8)
        expect_fault("evaluate", case, lambda: evaluate(**{**base, "tokens": 0}))
        return
    expect_fault("evaluate", case, lambda: call_with(case, evaluate, **base))


# ----------------------------------------------------------------------------- prepare_rl
PREPARE_ARGS = {"K": Count(1), "warmup_steps": Count(0), "selector_warmup_steps": Count(0),
                "demos_per_task": Count(1), "seed": Count(None),
                "demo_modes": Choice(("sample", "all")),
                "blocked_tokens": Choice(("none", "fallback")),
                "demos_used": Choice(("all", "subset")),
                "per_cluster": Count(1, optional=True),
                "selector_label_smoothing": Real(0, 1, high_open=True)}
PREPARE_CASES = table("prepare_rl", PREPARE_ARGS, [
    Fault("demos-state-width", dict(demos="S=12"), ("state_dim=12", "state_dim=31")),
    Fault("demos-action-width", dict(demos="A=7"), ("action_dim=7", "action_dim=4")),
    Fault("demos-not-dataset", dict(demos=[1]), ("demos", "DemoDataset", "list"),
          error=TypeError),
    Fault("spec-without-demos", dict(suite="mine"), ("demos=", "'mine'")),
])


@pytest.mark.parametrize("case", PREPARE_CASES, ids=ids(PREPARE_CASES))
def test_prepare_rl_faults(case):
    base = dict(suite="spatial", demos=_demos(), K=2, warmup_steps=1, selector_warmup_steps=1,
                progress=False)
    value = case.value
    if isinstance(value, dict) and isinstance(value.get("demos"), str):
        key, width = value["demos"].split("=")
        value = {"demos": _demos(**{key: int(width)})}
    elif value == dict(suite="mine"):
        value = {"suite": GRPOEnvSpec("mine", _factory, ("push",), max_steps=8), "demos": None}
    case = dataclasses.replace(case, value=value)
    expect_fault("prepare_rl", case, lambda: call_with(case, prepare_rl, **base))


# ----------------------------------------------------------------------------- train_grpo
def test_train_grpo_names_an_episode_longer_than_its_spec():
    """A spec of 12 steps over an env of 24 once made train_grpo wait forever."""
    from torchrl_extoken.training import GRPOConfig, train_grpo

    spec = GRPOEnvSpec("mine", functools.partial(_fixed_length, 24),
                       env_spec("spatial").task_names, max_steps=12)
    actor = ExTokenActor(num_tokens=0, chunk_size=4, d_model=8, num_layers=1, num_heads=1,
                         instruction="task_id", num_tasks=10, seed=0)
    config = GRPOConfig(suite=spec, tasks=[0], steps=1, rollouts_per_step=4, group_size=2,
                        collector="single", eval_init_states=1, progress=False)
    case = Fault("episodes-outrun-spec", None, ("max_steps=12", "24", "'mine'"))
    expect_fault("train_grpo", case, lambda: train_grpo(config, actor))


# ----------------------------------------------------------------------------- collect_demos
def _nan_policy(observation, task_id):
    return [float("nan")] * 4


def _short_policy(observation, task_id):
    return [0.0, 0.0]


COLLECT_CASES = [
    Fault("policy-nan", _nan_policy, ("task_id=0", "4 finite action values", "nan")),
    Fault("policy-short", _short_policy, ("task_id=0", "4 finite action values", "[0.0, 0.0]")),
]


@pytest.mark.parametrize("case", COLLECT_CASES, ids=ids(COLLECT_CASES))
def test_collect_demos_faults(case):
    from torchrl_extoken.envs.user_demos import collect_demos

    layout = StateLayout(ee=slice(0, 3), gripper=slice(3, 4), objects=[slice(4, 7)])
    expect_fault("collect_demos", case, lambda: collect_demos(
        "spatial", case.value, layout, demos_per_task=1, tasks=[0], max_steps=4, num_envs=1,
        progress=False))



# ------------------------------------------------------------ a built env without reset targets
def _gym_env(**kwargs):
    from torchrl.envs import GymEnv, StepCounter, TransformedEnv

    return TransformedEnv(GymEnv("Pendulum-v1"), StepCounter(max_steps=8))


def _gym_factory(num_envs, **kwargs):
    return _gym_env()


def _gym_spec():
    return GRPOEnvSpec("gym", _gym_factory, ("swing",), max_steps=8)


#: what each place that receives a built env must say of one without set_reset_targets
_NO_TARGETS = ("set_reset_targets(task_ids, init_ids)", "GymGRPOEnv", "GRPO env contract")


def _built_env_calls():
    from torchrl_extoken.envs.user_demos import collect_demos
    from torchrl_extoken.training import GRPOConfig, train_grpo

    hold = lambda observation, task_id: [0.0]  # noqa: E731
    layout = LAYOUT
    actor = ExTokenActor(num_tokens=0, chunk_size=4, d_model=8, num_layers=1, num_heads=1,
                         instruction="task_id", num_tasks=1, action_dim=1, state_dim=3, seed=0)
    return {
        "collect_demos-gym": (lambda: collect_demos(
            _gym_env(), hold, layout, demos_per_task=1, tasks=[0], n_init_states=1,
            max_steps=4), ("collect_demos(env=...)",)),
        "collect_demos-gym-no-args": (lambda: collect_demos(
            _gym_env(), hold, layout, demos_per_task=1),
            ("collect_demos(env=...)", "'task_ids'", "'n_init_states'", "'max_steps'")),
        "spec-make": (lambda: _gym_spec().make(2), ("GRPOEnvSpec 'gym'",)),
        "evaluate": (lambda: evaluate(actor, _gym_spec(), tokens=None, tasks=[0],
                                      n_init_states=1, progress=False),
                     ("GRPOEnvSpec 'gym'",)),
        "train_grpo": (lambda: train_grpo(GRPOConfig(
            suite=_gym_spec(), tasks=[0], steps=1, rollouts_per_step=4, group_size=2,
            collector="single", eval_init_states=1, progress=False), actor),
            ("GRPOEnvSpec 'gym'",)),
        "prepare_rl": (lambda: prepare_rl(_gym_spec(), demos=_demos(), K=2, warmup_steps=1,
                                          selector_warmup_steps=1, progress=False),
                       ("GRPOEnvSpec 'gym'",)),
    }


BUILT_ENV_CASES = ["collect_demos-gym", "collect_demos-gym-no-args", "spec-make", "evaluate",
                   "train_grpo", "prepare_rl"]


@pytest.mark.parametrize("entry", BUILT_ENV_CASES)
def test_a_built_env_without_reset_targets_is_named(entry):
    from torchrl_extoken.envs import GRPOEnvContractError

    call, names = _built_env_calls()[entry]
    case = Fault(entry, None, (*names, *_NO_TARGETS), error=GRPOEnvContractError)
    expect_fault("built env without reset targets", case, call)
