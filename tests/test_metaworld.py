"""Meta-World through the GRPO env contract, and demos from its scripted policies.

Needs the ``[metaworld]`` extra; every test but the lazy-import one is skipped without it.
"""

from __future__ import annotations

import importlib
import sys

import pytest
import torch

from torchrl_extoken.envs import check_grpo_env, load_demos


@pytest.fixture(scope="module")
def mw():
    pytest.importorskip("metaworld")
    import torchrl_extoken.envs.adapters.metaworld as module

    return module


@pytest.fixture(scope="module")
def push_demos(mw):
    """5 noiseless scripted push demos (init states 0..4 of the train split)."""
    return mw.metaworld_demos(["push-v3"], 5, action_noise=0.0, num_envs=5)


def states(td):
    return td["observation", "state"]


def test_two_tasks_pass_the_contract(mw):
    env = mw.make_metaworld_env(["reach-v3", "push-v3"], 4, group_repeats=2)
    try:
        check_grpo_env(env)
        assert env.task_names == ["reach-v3", "push-v3"] and env.split == "train"
        assert env.observation_spec["observation", "state"].shape == (4, mw.STATE_DIM)
        assert env.action_spec.shape == (4, mw.ACTION_DIM)
    finally:
        env.close()


def test_init_states_are_seeds_and_splits_are_disjoint(mw):
    train = mw.make_metaworld_env(["push-v3"], 2, n_init_states=10)
    evals = mw.make_metaworld_env(["push-v3"], 2, n_init_states=10, split="eval")
    try:
        assert train.seeds.tolist() == list(range(10))
        assert evals.seeds.tolist() == list(range(1_000_000, 1_000_010))
        for env in (train, evals):
            env.set_reset_targets([0, 0], [4, 4])
        a, b = states(train.reset()), states(evals.reset())
        assert torch.equal(a[0], a[1])
        assert not torch.allclose(a[0, 4:7], b[0, 4:7])  # other object start
        train.set_reset_targets([0, 0], [4, 5])
        again = states(train.reset())
        assert torch.equal(again[0], a[0]) and not torch.equal(again[1], a[1])
        # the start of init k is the gym env's own reset(seed=k)
        raw, _ = mw.metaworld_task_env("push-v3").reset(seed=4)
        assert torch.equal(a[0], torch.as_tensor(raw, dtype=torch.float32))
    finally:
        train.close()
        evals.close()


def test_raw_metaworld_ignores_the_seed_and_is_rejected(mw):
    # Meta-World's own reset ignores seed=: each instance keeps the start it drew when it
    # was built, so the members of a group start apart (SeededMetaWorldEnv fixes it)
    import metaworld.env_dict

    from torchrl_extoken.envs import GRPOEnvContractError
    from torchrl_extoken.envs.adapters.gym import GymGRPOEnv

    raw = metaworld.env_dict.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE["push-v3-goal-observable"]
    env = GymGRPOEnv(raw, 4, group_repeats=2, max_steps=20)
    try:
        with pytest.raises(GRPOEnvContractError, match="members of a group"):
            check_grpo_env(env, check_specs=False)
    finally:
        env.close()


def test_the_scripted_push_policy_succeeds_through_the_env(push_demos):
    success = push_demos.td["success"]
    assert int(success.sum()) >= 4, f"scripted push succeeded {success.tolist()}"
    # success ends the episode: the length is the step of the first success
    assert (push_demos.td["length"][success] < 500).all()


def test_demos_have_the_documented_layout(mw, push_demos, tmp_path):
    td, meta = push_demos.td, push_demos.meta
    D, T1 = 5, 501
    assert td.batch_size == (D,) and td["steps"].batch_size == (D, T1)
    assert td["task_id"].tolist() == [0] * D and td["init_id"].tolist() == [0, 1, 2, 3, 4]
    assert td["mode"].tolist() == [-1] * D and meta["mode_names"] == [[]]
    assert push_demos.mode_name(0) == "unknown"
    assert td["success"].dtype == torch.bool and td["length"].dtype == torch.int64
    assert td["frame_origin"].shape == (D, 3) and td["frame_yaw"].shape == (D,)
    steps = td["steps"]
    obs = steps["observation", "state"]
    assert obs.shape == (D, T1, 39) and steps["action"].shape == (D, T1, 4)
    assert torch.equal(steps["ee_pos"], obs[..., 0:3])
    assert torch.equal(steps["gripper"], obs[..., 3:4])
    assert torch.equal(steps["object_pos"], obs[..., 4:7].unsqueeze(-2))
    assert torch.equal(td["frame_origin"], obs[:, 0, 4:7])
    length = td["length"]
    assert steps["mask"].sum(-1).tolist() == (length + 1).tolist()
    i, n = 0, int(length[0])
    assert torch.equal(obs[i, n + 1], obs[i, n]) and not steps["action"][i, n:].any()
    assert meta["suite"] == "metaworld" and meta["task_names"] == ["push-v3"]
    assert meta["instructions"] == ["push"] and meta["state_dim"] == 39
    # written and read back like the embedded suite's datasets
    back = load_demos(push_demos.save(tmp_path / "mw").path)
    assert torch.equal(back.td["steps", "observation", "state"], obs)


def test_noisy_demos_are_seeded(mw):
    a = mw.metaworld_demos("reach-v3", 2, action_noise=0.3, seed=1, max_steps=60)
    b = mw.metaworld_demos("reach-v3", 2, action_noise=0.3, seed=1, max_steps=60)
    assert torch.equal(a.td["steps", "action"], b.td["steps", "action"])
    assert a.meta["noise"] == 0.3


def test_bad_arguments_are_named(mw):
    with pytest.raises(ValueError, match=r"Unknown Meta-World task\(s\) \['push-v2'\]"):
        mw.make_metaworld_env(["push-v2"])
    with pytest.raises(ValueError, match="max_steps must be in"):
        mw.make_metaworld_env(["push-v3"], max_steps=501)
    with pytest.raises(ValueError, match="split"):
        mw.make_metaworld_env(["push-v3"], split="test")
    assert mw.resolve_metaworld_tasks("MT10") == list(mw.MT10_TASKS)


def test_the_module_imports_without_metaworld_and_names_the_extra(monkeypatch):
    # None in sys.modules makes `import metaworld` raise ImportError
    for name in [m for m in sys.modules if m == "metaworld" or m.startswith("metaworld.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "metaworld", None)
    monkeypatch.delitem(sys.modules, "torchrl_extoken.envs.adapters.metaworld", raising=False)
    import torchrl_extoken.envs.adapters as adapters  # the re-import below rebinds adapters.metaworld

    monkeypatch.setattr(adapters, "metaworld", getattr(adapters, "metaworld", None), raising=False)
    module = importlib.import_module("torchrl_extoken.envs.adapters.metaworld")
    with pytest.raises(ImportError, match=r'pip install -e "\.\[metaworld\]"'):
        module.make_metaworld_env(["push-v3"])
    with pytest.raises(ImportError, match=r'pip install -e "\.\[metaworld\]"'):
        module.metaworld_demos(["push-v3"], 1)
