"""GRPO learns, by a margin no CPU can erase, and a sign-flipped update visibly does not.

**What is measured.** Sampled success (the collection distribution, ``sampling="bins"``)
on ONE train init state of spatial task 0, before and after 10 GRPO steps of 64
rollouts from that state. One state is the cleanest learning problem GRPO has: every
group starts there, so every kept group pushes the same decisions, and the gain is large.
An earlier design on 4 init states gained only 0.01-0.04 on 2 of 6 seeds.

**The start is defined by measurement, not by a step count.** A warm-up's float path
differs between CPUs (their vector kernels): 800 SFT steps once gave a sampled success of
0.12 on one machine and 0.31 on another. Here the warm-up runs in rounds of ``ROUND``
steps and stops at the first round whose sampled success reaches ``START_FLOOR`` (GRPO
then has signal: with 8 groups of 8 a step, P(a group is kept) = 1 - (1 - p)^8 >= 0.34
at p = 0.05). The start's own success is then measured on ``EPISODES`` episodes.

**Power.** ``before`` and ``after`` are each the mean of ``EPISODES`` = 400 Bernoulli
episodes, so the standard error of the gain is at most sqrt(2 * 0.25 / 400) = 0.035
(the worst case, p = 0.5 on both sides). The test asserts ``gain > MIN_GAIN`` = 0.10.
A run whose true gain is ``g`` passes with probability Phi((g - 0.10) / 0.035): >= 99.9 %
for g >= 0.21 (3 standard errors). On 10 seeds (``EXTOKEN_LEARNING_SEED`` 0-9, standing
in for 10 machines; ``benchmarks/learning_test_seeds.sh``, log in
``results/learning_test_seeds.log``) every run passed, and the smallest GRPO gain was
0.320 (0.292 -> 0.613, 6.6 of its own standard errors above 0.10). The sign-flipped run
(the same start, the same steps, ``advantage -> -advantage``) drives success to ~0, so
its gain is <= 0 and it would need a +0.10 swing (> 2.8 standard errors) to pass: the
assertion tells a broken update from a working one.
"""

from __future__ import annotations

import copy
import os

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_extoken.envs import generate_demos
from torchrl_extoken.modules import ExTokenActor
from torchrl_extoken.training import GRPOConfig, chunk_dataset, train_grpo, warmup
from torchrl_extoken.training.grpo_collection import make_grpo_collector, trajectory_summary

#: sampled success (``PROBE_EPISODES`` episodes) that ends the warm-up
START_FLOOR = 0.05
#: SFT steps per warm-up round, and the most the warm-up may take
ROUND, MAX_WARMUP_STEPS = 100, 4000
PROBE_EPISODES = 48
#: sampled episodes of the before / after measurement
EPISODES = 400
MIN_GAIN = 0.10
GROUP_SIZE = 8
#: the seed of the run; ``EXTOKEN_LEARNING_SEED`` reruns it as if on another machine
SEED = int(os.environ.get("EXTOKEN_LEARNING_SEED", "0"))


def _config(**kwargs) -> GRPOConfig:
    """Spatial task 0, its first train init state only, sampled bins."""
    base = dict(tasks=[0], train_init_states=1, group_size=GROUP_SIZE, collector="single",
                sampling="bins", progress=False)
    return GRPOConfig(**{**base, **kwargs})


def _sampled_success(actor, episodes: int, seed: int) -> float:
    """Mean success of ``episodes`` sampled rollouts from the train init state.

    It uses the GRPO collector itself (one batch of whole episodes), so the measured
    distribution is exactly the one GRPO collects from."""
    collector, _ = make_grpo_collector(_config(rollouts_per_step=episodes, seed=seed), actor)
    try:
        collector.set_seed(seed)
        torch.manual_seed(seed)
        with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
            batch = next(iter(collector)).reshape(-1)
    finally:
        collector.shutdown()
    success = trajectory_summary(batch)["success"]
    assert len(success) == episodes, (len(success), episodes)
    return float(success.mean())


def _measured_start(seed: int, checkpoint) -> tuple[ExTokenActor, int, list[float]]:
    """A weak warm-up: rounds of SFT until sampled success reaches ``START_FLOOR``.

    Each round resumes the same SFT run from its checkpoint (constant learning rate), so
    ``n`` rounds give the weights of one ``n * ROUND``-step run."""
    demos = generate_demos("spatial", 20, seed=seed, tasks=[0], progress=False)
    data = chunk_dataset(demos, 8)
    actor = ExTokenActor(instruction="task_id", num_tasks=10, seed=seed, use_token=False)
    steps, probes = 0, []
    while steps < MAX_WARMUP_STEPS:
        steps += ROUND
        warmup(actor, data, steps=steps, batch_size=64, lr=1e-3, seed=seed, progress=False,
               checkpoint=checkpoint, checkpoint_every=ROUND)
        probes.append(_sampled_success(actor, PROBE_EPISODES, seed=10_000 + steps))
        if probes[-1] >= START_FLOOR:
            return actor, steps, probes
    pytest.fail(f"the warm-up never reached sampled success {START_FLOOR} in "
                f"{MAX_WARMUP_STEPS} steps (probes {probes}): SFT itself is broken")


class _FlipAdvantage(torch.nn.Module):
    """Fault injection for the buffer's sampling: GRPO's advantage with its sign flipped."""

    def forward(self, td):
        td.set("advantage", -td.get("advantage"))
        return td


def _grpo(actor, seed: int, monkeypatch, flip: bool) -> list[int]:
    """10 GRPO steps of 64 rollouts from the train init state; the groups kept per step."""
    with monkeypatch.context() as patch:
        if flip:
            import torchrl_extoken.training.grpo as grpo_module

            make_buffer = grpo_module.make_grpo_buffer

            def flipped(*args, **kwargs):
                rb = make_buffer(*args, **kwargs)
                rb.append_transform(_FlipAdvantage())
                return rb

            patch.setattr(grpo_module, "make_grpo_buffer", flipped)
        cfg = _config(rollouts_per_step=64, steps=10, lr=3e-4, epochs=4, minibatch_size=256,
                      eval_every=0, eval_init_states=1, seed=seed)
        result = train_grpo(cfg, actor)
    return [row["train/groups_kept"] for row in result.history]


def _learned(before: float, after: float) -> bool:
    """The test's one criterion, applied alike to the real and the sign-flipped update."""
    return after - before > MIN_GAIN


@pytest.mark.slow
def test_grpo_raises_sampled_success_and_a_sign_flipped_update_does_not(monkeypatch, tmp_path):
    torch.set_num_threads(1)
    start, warm_steps, probes = _measured_start(SEED, tmp_path / "warmup.pt")
    before = _sampled_success(start, EPISODES, seed=0)
    gains = {}
    for flip in (False, True):
        actor = copy.deepcopy(start)
        kept = _grpo(actor, SEED, monkeypatch, flip)
        after = _sampled_success(actor, EPISODES, seed=0)
        gains[flip] = (after, kept)
        # one line per run: the 10-seed log in the closing notes is made of these
        print(f"learning seed {SEED}: warm-up {warm_steps} steps (probes {probes}); sampled "
              f"success {before:.3f} -> {after:.3f}, gain {after - before:+.3f} "
              f"({'sign-flipped' if flip else 'GRPO'}); groups kept {sum(kept)} {kept}")
    (after, kept), (flipped_after, _) = gains[False], gains[True]
    assert sum(kept) >= 10, f"GRPO needs kept groups to learn from, got {kept}"
    assert _learned(before, after), (
        f"GRPO raised sampled success by {after - before:+.3f} ({before:.3f} -> {after:.3f}), "
        f"not more than {MIN_GAIN}")
    assert not _learned(before, flipped_after), (
        f"a sign-flipped advantage also 'learned' ({before:.3f} -> {flipped_after:.3f}): "
        f"the criterion cannot tell a broken update")
