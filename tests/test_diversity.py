"""Rollout filters, GRPO with candidates, and benchmarks/diversity.py end to end at a tiny scale."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_extoken.analysis import mean_pairwise_similarity, random_subset
from torchrl_extoken.modules import ExTokenActor
from torchrl_extoken.recipes import make_book, make_demos
from torchrl_extoken.tokens import StatePathEncoder, book_encoder
from torchrl_extoken.training.grpo import (
    GRPOConfig,
    make_grpo_collector,
    train_grpo,
    trajectory_summary,
)
from torchrl_extoken.training.rollout_filter import (
    DiverseRolloutFilter,
    RandomRolloutFilter,
    collected_trajectories,
    trajectory_rows,
)

ROOT = Path(__file__).resolve().parents[1]


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def _actor():
    return ExTokenActor(instruction="task_id", num_tasks=10, seed=0, use_token=False)


@pytest.fixture(scope="module")
def book():
    return make_book(make_demos("spatial", 6, tasks=[0, 1], progress=False), K=2)


@pytest.fixture(scope="module")
def batch():
    """A real collected batch: 2 groups of 8 whole trajectories (the sampled bin head)."""
    config = GRPOConfig(rollouts_per_step=16, group_size=8, tasks=[0, 1], collector="single")
    collector, env = make_grpo_collector(config, _actor())
    env.base_env.max_steps = 40  # shorter episodes: the filter only needs the paths
    collector.set_seed(0)
    torch.manual_seed(0)
    with set_exploration_type(ExplorationType.RANDOM):
        out = next(iter(collector)).reshape(-1)
    collector.shutdown()
    return out


@pytest.mark.parametrize("make_filter", [lambda book: DiverseRolloutFilter(book),
                                         lambda book: RandomRolloutFilter()])
def test_filters_keep_exactly_keep_whole_trajectories_per_group(batch, book, make_filter):
    rows = trajectory_rows(batch)
    torch.manual_seed(1)
    kept = make_filter(book)(batch, 3)
    summary = trajectory_summary(kept)
    groups, counts = summary["group"].unique(return_counts=True)
    assert groups.tolist() == rows["group"].unique().tolist() and counts.tolist() == [3, 3]
    # whole trajectories: every kept one is a contiguous copy of a collected one
    done = kept["next", "done"].reshape(-1)
    assert bool(done[-1]) and int(done.sum()) == 6
    lengths = (rows["end"] - rows["start"] + 1).tolist()
    assert all(d in lengths for d in summary["decisions"].tolist())


def test_diverse_subset_is_more_diverse_than_random_subsets(batch, book):
    flt = DiverseRolloutFilter(book)
    rows = trajectory_rows(batch)
    emb, groups = flt.embed(batch, rows), rows["group"]
    torch.manual_seed(0)
    diverse = flt.indices(batch, 3, rows)
    sim_diverse = mean_pairwise_similarity(emb[diverse], groups[diverse])
    sim_random = [mean_pairwise_similarity(emb[i], groups[i]) for i in
                  (random_subset(len(groups), 3, groups=groups, seed=s) for s in range(8))]
    assert sim_diverse < sum(sim_random) / len(sim_random)
    assert sim_diverse < mean_pairwise_similarity(emb, groups)


@pytest.mark.parametrize("resample", ["time", "arc_length"])
def test_the_filter_rebuilds_the_encoder_a_book_was_fitted_with(resample):
    """A book of the earlier time-resampling encoder (its config has no "resample") must not
    be read with today's default arc-length encoder: that mismatch is refused outright."""
    demos = make_demos("spatial", 6, tasks=[0], progress=False)
    book = make_book(demos, K=2, encoder=StatePathEncoder(resample=resample))
    encoder = DiverseRolloutFilter(book).encoder
    assert encoder.resample == resample
    assert bool((book.assign(encoder(demos.td), 0) == book.labels).all())
    assert book_encoder(book).config == encoder.config


def test_collected_trajectories_are_in_the_demo_layout(batch, book):
    td = collected_trajectories(batch, "spatial")
    rows = trajectory_rows(batch)
    assert td.batch_size[0] == rows["start"].numel() == 16
    assert (td["steps", "mask"].sum(-1) == td["length"] + 1).all()
    # the first point is the reset state of the trajectory
    first = batch["observation", "state"][rows["start"]]
    assert torch.equal(td["steps", "observation", "state"][:, 0], first)
    assert torch.isfinite(td["frame_origin"]).all()


class _Recorder(RandomRolloutFilter):
    """A custom filter that remembers what it was given and what it kept."""

    name = "custom"

    def __call__(self, batch, keep):
        self.seen = trajectory_summary(batch)
        out = super().__call__(batch, keep)
        self.kept = trajectory_summary(out)
        return out


def test_trainer_step_with_candidates_counts_every_collected_interaction():
    config = GRPOConfig(rollouts_per_step=8, group_size=4, candidates_per_group=8,
                        rollout_filter="custom", steps=1, tasks=[0], eval_init_states=1,
                        eval_every=0, collector="single", progress=False,
                        keep_return_bounds=None)
    recorder = _Recorder()
    result = train_grpo(config, _actor(), rollout_filter=recorder)
    row = result.history[-1]
    assert recorder.seen["success"].numel() == 2 * 8  # 2 init states x C candidates
    assert recorder.kept["success"].numel() == 2 * 4  # x G kept
    assert row["charts/interactions"] == int(recorder.seen["env_steps"].sum())
    assert row["train/decisions_kept"] == int(recorder.kept["decisions"].sum())
    assert "train/success_kept" in row


def test_candidate_settings_errors():
    with pytest.raises(ValueError, match="candidates_per_group must be > group_size"):
        GRPOConfig(group_size=8, candidates_per_group=8, rollout_filter="random").validate()
    with pytest.raises(ValueError, match="needs rollout_filter"):
        GRPOConfig(group_size=8, candidates_per_group=16).validate()
    with pytest.raises(ValueError, match="filters candidates"):
        GRPOConfig(rollout_filter="diverse").validate()
    cfg = GRPOConfig(rollouts_per_step=8, group_size=4, candidates_per_group=8,
                     rollout_filter="diverse", steps=1, tasks=[0], collector="single",
                     progress=False)
    with pytest.raises(ValueError, match="needs the filter"):
        train_grpo(cfg, _actor())
    with pytest.raises(ValueError, match="must agree"):
        train_grpo(cfg, _actor(), rollout_filter=RandomRolloutFilter())
    with pytest.raises(ValueError, match="candidates_per_group is None"):
        train_grpo(GRPOConfig(steps=1, tasks=[0], progress=False), _actor(),
                   rollout_filter=RandomRolloutFilter())
    with pytest.raises(ValueError, match="needs the suite"):
        DiverseRolloutFilter(lambda td: td["length"][:, None].float())


TINY = dict(suite="spatial", tasks=[0], demos_per_task=6, K=2, warmup_steps=5,
            selector_warmup_steps=3, budget=8, group_size=4, steps=2, measure_every=1,
            measure_init_states=2, measure_seeds=2, eval_init_states=1, seeds=[0],
            coverage_init_states=2, coverage_seeds=2)


@pytest.mark.slow
def test_diversity_benchmark_end_to_end_tiny(tmp_path):
    bench = _load("diversity")
    methods = ["extoken", "2B", "diverse_B"]
    records = bench.run(TINY, tmp_path, methods=methods, argv=["tiny"], progress=False)
    div = {r["params"]["method"]: r for r in records["diversity"]}
    assert sorted(div) == sorted(methods)
    assert sorted(p.name for p in (tmp_path / "cells").iterdir()) == sorted(
        f"method={m}__seed=0.json" for m in methods)
    for method, r in div.items():
        res = r["result"]
        curve = res["curve"]
        assert curve["steps"] == [0, 1, 2]
        x = curve["interactions"]
        assert x[0] == 0 and all(a < b for a, b in zip(x, x[1:]))
        # budget: every collected rollout counts, and none runs past the horizon
        collected = res["arm"]["collected_per_step"]
        assert collected == {"extoken": 8, "2B": 16, "diverse_B": 16}[method]
        assert x[-1] <= TINY["steps"] * collected * 110
        assert all(-1 <= s <= 1 for s in curve["similarity"])
        assert all(h >= 0 for h in curve["mode_entropy"])
        assert 0 <= res["final_success"] <= 1 and curve["success"][-1] == res["final_success"]
    # the diverse arm trains on G = 4 of 8 candidates, the 2B arm on all 8
    assert div["diverse_B"]["result"]["arm"]["group_size"] == 4
    assert div["2B"]["result"]["arm"]["group_size"] == 8
    cov = {r["params"]["method"]: r["result"] for r in records["coverage"]}
    assert sorted(cov) == ["baseline", "uniform"]
    for res in cov.values():
        assert res["hull_volume"] >= 0 and res["mean_hull_volume_per_init_state"] >= 0
        assert all(v >= 0 for v in res["hull_volume_per_token"].values())
        assert sum(len(p) for p in res["points_by_token"].values()) <= res["n_points"]
    assert list(cov["baseline"]["hull_volume_per_token"]) == ["none"]
    assert (tmp_path / "plots" / "coverage_uniform__seed=0.png").read_bytes()[:4] == b"\x89PNG"
    # a rerun skips finished cells (same records, nothing recomputed)
    again = bench.run(TINY, tmp_path, methods=methods, argv=["tiny"], progress=False)
    assert [r["provenance"]["finished_at"] for r in again["diversity"]] == \
        [r["provenance"]["finished_at"] for r in records["diversity"]]
    assert json.loads((tmp_path / "cells" / "method=2B__seed=0.json").read_text())["benchmark"] \
        == "diversity"


def test_rollout_diversity_falls_as_the_sampling_noise_grows_and_counts_every_episode():
    from torchrl_extoken.analysis import rollout_diversity

    ds = make_demos("spatial", 6, tasks=[0, 3], seed=0, progress=False)
    book = make_book(ds, 2, seed=0)
    actor = ExTokenActor(instruction="task_id", num_tasks=10, chunk_size=8, use_token=False,
                         seed=0)
    measured = {}
    for std in (0.01, 0.5):
        actor.set_distribution(sampling="gaussian", noise_std=std)
        measured[std] = rollout_diversity(actor, "spatial", book, ds, tasks=[0, 3],
                                          n_init_states=2, repeats=3)
    quiet, loud = measured[0.01], measured[0.5]
    assert quiet["episodes"] == loud["episodes"] == 2 * 2 * 3
    # the same state rolled out with near-zero noise gives near-identical paths
    assert quiet["similarity"] > 0.99 and loud["similarity"] < quiet["similarity"]
    assert sum(m["episodes"] for m in loud["success_per_mode"].values()) == 12
    # an untrained policy never succeeds: no successful pair to compare
    assert loud["successful"] == {"similarity": None, "mode_entropy": None, "episodes": 0,
                                  "states": 0}
