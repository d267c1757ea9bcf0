"""The learner's ``device``: its setting, the collecting copy's weights, device-free checkpoints."""

import copy
import importlib.util

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_extoken.checkpoint import load_checkpoint, save_checkpoint
from torchrl_extoken.modules import ExTokenActor
from torchrl_extoken.training import GRPOConfig, train_grpo
from torchrl_extoken.training.device import (
    collecting_policy,
    place_learner,
    resolve_device,
    sync_policy_weights,
)
from torchrl_extoken.training.grpo_collection import make_grpo_collector, seed_step
from torchrl_extoken.training.grpo_config import config_record
from torchrl_extoken.training.recap import RecapConfig
from torchrl_extoken.training.run_common import check_same_run, configure_actor

G = 4
CUDA = pytest.mark.skipif(not torch.cuda.is_available(),
                          reason="needs a CUDA GPU (none is visible to torch here)")


def _actor():
    return ExTokenActor(instruction="task_id", num_tasks=10, seed=0)


def _tiny(**kw):
    return dict(rollouts_per_step=8, group_size=G, tasks=[0], eval_init_states=1,
                eval_every=0, progress=False, keep_return_bounds=None, lr=1e-3,
                checkpoint_every=1, **kw)


def _metrics(history):
    # wall times differ run to run; an interrupted run also evaluates where it stopped
    return [{k: v for k, v in row.items() if not k.startswith(("time/", "eval/"))}
            for row in history]


# ---------------------------------------------------------------- the setting
def test_device_defaults_to_cpu_and_auto_resolves_here():
    assert GRPOConfig().device == "cpu" and RecapConfig().device == "cpu"
    assert GRPOConfig().torch_device == torch.device("cpu")
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert resolve_device("auto").type == expected
    assert GRPOConfig(device="auto").validate().torch_device.type == expected


@pytest.mark.parametrize("bad", ["tpu", "gpu", "cuda:x", "", 3.5])
def test_bad_device_strings_raise_naming_the_value(bad):
    with pytest.raises(ValueError, match="device=" + repr(bad).replace("(", r"\(")):
        GRPOConfig(device=bad).validate()
    with pytest.raises(ValueError, match="is not a device"):
        RecapConfig(device=bad).validate()


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error of a machine with no GPU")
@pytest.mark.parametrize("name", ["cuda", "cuda:0", "cuda:1"])
def test_cuda_without_a_gpu_raises_naming_the_device(name):
    with pytest.raises(ValueError, match=f"device='{name}' but no CUDA GPU"):
        GRPOConfig(device=name).validate()
    with pytest.raises(ValueError, match=f"device='{name}' but no CUDA GPU"):
        RecapConfig(device=name).validate()
    from torchrl_extoken.training.warmup import warmup

    with pytest.raises(ValueError, match=f"device='{name}'"):
        warmup(_actor(), TensorDict({"x": torch.zeros(2)}, [2]), steps=0, device=name)


def test_device_is_free_to_change_on_resume():
    saved = config_record(GRPOConfig(device="cpu"))
    check_same_run("c.pt", saved, GRPOConfig(device="auto"))
    # a checkpoint written before the field existed ran on the CPU
    saved.pop("device")
    check_same_run("c.pt", saved, GRPOConfig(device="cuda:1"))
    with pytest.raises(ValueError, match="other settings"):
        check_same_run("c.pt", saved, GRPOConfig(device="cuda", seed=3))


def test_on_the_cpu_the_collecting_policy_is_the_learner():
    actor = _actor()
    assert collecting_policy(actor, place_learner("cpu", actor)) is actor


# ---------------------------------------------------------------- the collecting copy
def _perturb(actor, seed):
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=gen))


def _log_prob_gap(learner, batch) -> float:
    """How far the batch's recorded log-probs are from the learner's, on its actions."""
    with torch.no_grad():
        dist = learner.get_dist(batch.copy())
        lp = dist.log_prob(batch.get("action"))
    return float((lp - batch.get("action_log_prob")).abs().max())


@pytest.mark.parametrize("collector_kind", [
    "single", pytest.param("multisync", marks=pytest.mark.slow),
    pytest.param("ray", marks=[pytest.mark.slow, pytest.mark.skipif(
        importlib.util.find_spec("ray") is None, reason="needs the [ray] extra")])])
def test_the_collecting_copy_gets_the_learners_weights_after_each_update(collector_kind):
    # a separate collecting copy (what a GPU learner has) on every collector: after each
    # update, the episodes are sampled with the learner's new weights
    config = GRPOConfig(rollouts_per_step=8, group_size=G, tasks=[0, 1] if
                        collector_kind != "single" else [0], collector=collector_kind,
                        num_workers=2, progress=False)
    learner = _actor()
    configure_actor(learner, config)
    collecting = copy.deepcopy(learner)
    collector, _ = make_grpo_collector(config, collecting)
    try:
        iterator = iter(collector)
        for step in range(3):
            if step:
                _perturb(learner, step)
                sync_policy_weights(collector, learner, collecting)
            for a, b in zip(learner.parameters(), collecting.parameters()):
                assert torch.equal(a, b)
            seed_step(collector, config, step)
            with set_exploration_type(ExplorationType.RANDOM):
                batch = next(iterator).reshape(-1)
            assert _log_prob_gap(learner, batch) < 1e-5, step
        # and a stale copy would show: the check above is not vacuous
        _perturb(learner, 99)
        with set_exploration_type(ExplorationType.RANDOM):
            batch = next(iterator).reshape(-1)
        assert _log_prob_gap(learner, batch) > 1e-3
    finally:
        collector.shutdown()


def test_training_on_cpu_collects_with_the_updated_weights():
    # ratio_first is exactly 1 only when each step's episodes came from the current weights
    result = train_grpo(GRPOConfig(steps=3, collector="single", **_tiny()), _actor())
    assert [row["losses/ratio_first"] for row in result.history] == pytest.approx(
        [1.0] * 3, abs=1e-6)


# ---------------------------------------------------------------- runs and resumes
@pytest.mark.slow
def test_device_cpu_and_the_default_give_identical_runs(tmp_path):
    default = train_grpo(GRPOConfig(steps=2, collector="single", out=str(tmp_path / "a"),
                                    **_tiny()), _actor())
    cpu = train_grpo(GRPOConfig(steps=2, collector="single", device="cpu",
                                out=str(tmp_path / "b"), **_tiny()), _actor())
    assert _metrics(default.history) == _metrics(cpu.history)
    assert default.evals == cpu.evals


@pytest.mark.slow
@pytest.mark.parametrize("collector_kind", ["single", "multisync"])
def test_a_resume_on_the_same_device_is_bit_identical(tmp_path, collector_kind):
    base = _tiny(collector=collector_kind, num_workers=2, device="cpu")
    base["tasks"] = [0, 1]
    full_actor = _actor()
    full = train_grpo(GRPOConfig(steps=2, out=str(tmp_path / "a"), **base), full_actor)
    train_grpo(GRPOConfig(steps=1, out=str(tmp_path / "b"), **base), _actor())
    resumed_actor = _actor()
    resumed = train_grpo(GRPOConfig(steps=2, out=str(tmp_path / "b"), **base), resumed_actor)
    assert _metrics(resumed.history) == _metrics(full.history)
    for a, b in zip(full_actor.parameters(), resumed_actor.parameters()):
        assert torch.equal(a, b)


def test_checkpoints_hold_cpu_tensors_only(tmp_path):
    actor = _actor()
    optim = torch.optim.Adam(actor.parameters())
    save_checkpoint(tmp_path / "c.pt", step=0, modules={"policy": actor},
                    optimizers={"optimizer": optim})
    state = torch.load(tmp_path / "c.pt", weights_only=True)
    tensors = [t for t in state["modules"]["policy"].values()]
    assert tensors and all(t.device.type == "cpu" for t in tensors)
    fresh = _actor()
    load_checkpoint(tmp_path / "c.pt", modules={"policy": fresh}, restore_rng=False)
    for a, b in zip(actor.parameters(), fresh.parameters()):
        assert torch.equal(a, b)


# ---------------------------------------------------------------- on a GPU
@CUDA
def test_cuda_learner_with_cpu_collection_and_resume_across_devices(tmp_path):
    base = _tiny(collector="single")
    # on the GPU: the learner there, the envs and the collecting copy on the CPU
    gpu_actor = _actor()
    gpu = train_grpo(GRPOConfig(steps=2, device="cuda", out=str(tmp_path / "g"), **base),
                     gpu_actor)
    assert next(gpu_actor.parameters()).device.type == "cuda"
    assert [r["losses/ratio_first"] for r in gpu.history] == pytest.approx([1.0] * 2, abs=1e-5)
    cpu_actor = _actor()
    cpu = train_grpo(GRPOConfig(steps=2, device="cpu", out=str(tmp_path / "c"), **base),
                     cpu_actor)
    for a, b in zip(gpu_actor.parameters(), cpu_actor.parameters()):
        torch.testing.assert_close(a.cpu(), b, rtol=1e-4, atol=1e-5)
    # a checkpoint of the GPU run resumes on the CPU, and the reverse
    train_grpo(GRPOConfig(steps=1, device="cuda", out=str(tmp_path / "x"), **base), _actor())
    moved = _actor()
    train_grpo(GRPOConfig(steps=2, device="cpu", out=str(tmp_path / "x"), **base), moved)
    for a, b in zip(moved.parameters(), cpu_actor.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    assert cpu.history[-1]["charts/interactions"] == gpu.history[-1]["charts/interactions"]


@CUDA
def test_cuda_resume_on_the_gpu_is_bit_identical(tmp_path):
    base = _tiny(collector="single", device="cuda")
    full_actor = _actor()
    train_grpo(GRPOConfig(steps=2, out=str(tmp_path / "a"), **base), full_actor)
    train_grpo(GRPOConfig(steps=1, out=str(tmp_path / "b"), **base), _actor())
    resumed_actor = _actor()
    train_grpo(GRPOConfig(steps=2, out=str(tmp_path / "b"), **base), resumed_actor)
    for a, b in zip(full_actor.parameters(), resumed_actor.parameters()):
        assert torch.equal(a, b)


# ---------------------------------------------------------------- warm-up and selector
def _warmup_data():
    from torchrl_extoken.envs import generate_demos
    from torchrl_extoken.training.warmup import chunk_dataset

    demos = generate_demos("spatial", 2, seed=0, tasks=[0], progress=False)
    return chunk_dataset(demos, 8)


def _warmup_actor():
    return ExTokenActor(instruction="task_id", num_tasks=10, use_token=False, seed=0)


def _warmup_twins(device: str):
    """Two seeded actors warmed up alike, the second on ``device``."""
    from torchrl_extoken.training.warmup import warmup

    data = _warmup_data()
    a, b = _warmup_actor(), _warmup_actor()
    warmup(a, data, steps=5, batch_size=16, progress=False)
    warmup(b, data, steps=5, batch_size=16, progress=False, device=device)
    return a, b


def test_warmup_on_cpu_matches_the_default():
    a, b = _warmup_twins("cpu")
    for pa, pb in zip(a.parameters(), b.parameters()):
        assert torch.equal(pa, pb)


def _selector_and_records():
    from torchrl_extoken.modules import TokenSelector

    selector = TokenSelector(num_tokens=3, instruction="task_id", num_tasks=2, seed=0)
    obs = TensorDict({("observation", "state"): torch.randn(4, selector.net.state_dim),
                      "task_id": torch.tensor([[0], [1], [0], [1]])}, [4])
    rec = selector(obs).select(("observation", "state"), "task_id", "exploration_token")
    rec["reward"] = torch.tensor([[1.0], [0.0], [0.5], [0.0]])
    return selector, rec


def test_selector_trainer_on_cpu_trains_the_selector_itself():
    from torchrl_extoken.training import SelectorTrainer

    selector, rec = _selector_and_records()
    trainer = SelectorTrainer(selector, update_every=1, lr=0.1, num_tasks=2, device="cpu")
    assert trainer.learner is selector
    with pytest.raises(ValueError, match="device='npu'"):
        SelectorTrainer(selector, num_tasks=2, device="npu")


@CUDA
def test_cuda_warmup_and_selector_trainer_match_the_cpu():
    from torchrl_extoken.training import SelectorTrainer

    a, b = _warmup_twins("cuda")
    for pa, pb in zip(a.parameters(), b.parameters()):
        torch.testing.assert_close(pa, pb.cpu(), rtol=1e-4, atol=1e-5)
    selector, rec = _selector_and_records()
    twin = copy.deepcopy(selector)
    cpu = SelectorTrainer(selector, update_every=1, lr=0.1, num_tasks=2)
    gpu = SelectorTrainer(twin, update_every=1, lr=0.1, num_tasks=2, device="cuda")
    for trainer in (cpu, gpu):
        trainer.add_records(rec)
        trainer.step(0)
    # the CPU selector that draws the tokens got the GPU learner's weights
    for pa, pb in zip(selector.parameters(), twin.parameters()):
        assert pb.device.type == "cpu"
        torch.testing.assert_close(pa, pb, rtol=1e-4, atol=1e-5)
