"""torchrl_extoken.analysis on real numbers; the cell runner and make_results on real files."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest
import torch

from torchrl_extoken.analysis import (
    bootstrap_seeds,
    convex_hull_volume,
    curve_bands,
    farthest_point_subset,
    hull_volume_per_group,
    interactions_ratio,
    interactions_to_threshold,
    mean_ci,
    mean_pairwise_similarity,
    mode_entropy,
    paired_bootstrap,
    plot_token_scatter,
    random_subset,
)

# ---------------------------------------------------------------- stats


@pytest.mark.parametrize("seed", range(5))
def test_mean_ci_contains_the_mean_and_matches_the_t_formula(seed):
    x = np.random.default_rng(seed).normal(0.5, 0.1, size=7)
    m = mean_ci(x)
    assert m.lo < m.mean < m.hi and m.n == 7
    assert m.mean == pytest.approx(x.mean())
    # t_{0.975, 6} = 2.446911...
    assert m.hi - m.mean == pytest.approx(2.446911851 * x.std(ddof=1) / math.sqrt(7), rel=1e-6)
    assert mean_ci(x, confidence=0.5).hi < m.hi  # a lower coverage is narrower


def test_mean_ci_edge_cases():
    assert mean_ci(torch.tensor([0.3], dtype=torch.float64)) == (0.3, 0.3, 0.3, 1)  # one seed: degenerate
    assert mean_ci([0.2, 0.2, 0.2])[1:3] == pytest.approx((0.2, 0.2))
    with pytest.raises(ValueError, match="at least 1"):
        mean_ci([])
    with pytest.raises(ValueError, match="NaN"):
        mean_ci([0.1, float("nan")])
    with pytest.raises(ValueError, match="confidence"):
        mean_ci([0.1, 0.2], confidence=95)


def test_curve_bands_interpolate_on_the_shared_range():
    band = curve_bands([[0, 10, 20, 30], [5, 15, 25]], [[0, 1, 2, 3], [0.5, 1.5, 2.5]])
    # shared range [5, 25]; both curves are y = x / 10 there
    assert band.x.tolist() == [5, 10, 15, 20, 25]
    assert band.mean == pytest.approx(band.x / 10)
    assert band.lo == pytest.approx(band.mean) and band.hi == pytest.approx(band.mean)
    assert band.n == 2
    spread = curve_bands([[0, 1], [0, 1]], [[0, 0], [0, 1]], num_points=3)
    assert spread.x.tolist() == [0, 0.5, 1]
    assert (spread.lo <= spread.mean).all() and (spread.mean <= spread.hi).all()
    assert spread.hi[2] > spread.lo[2]
    with pytest.raises(ValueError, match="share no x range"):
        curve_bands([[0, 1], [2, 3]], [[0, 0], [0, 0]])
    with pytest.raises(ValueError, match="strictly increasing"):
        curve_bands([[1, 0]], [[0, 0]])


def test_interactions_to_threshold_on_a_known_curve():
    x = np.arange(0, 1001, 100)  # 0, 100, ..., 1000
    y = x / 1000  # success rises linearly to 1
    assert interactions_to_threshold(x, y, 0.5) == 500.0
    assert interactions_to_threshold(x, y, 0.0) == 0.0
    assert interactions_to_threshold(x, y, 1.01) is None
    # trailing mean of 3: (0.4 + 0.5 + 0.6) / 3 = 0.5 is first reached at x = 600
    assert interactions_to_threshold(x, y, 0.5, window=3) == 600.0
    # a lone spike counts raw, not smoothed
    spike = [0, 1, 0, 0, 0]
    assert interactions_to_threshold(range(5), spike, 0.9) == 1.0
    assert interactions_to_threshold(range(5), spike, 0.9, window=2) is None
    with pytest.raises(ValueError, match="same length"):
        interactions_to_threshold([0, 1], [0], 0.5)


def test_interactions_ratio():
    assert interactions_ratio(600.0, 200.0) == 3.0
    assert interactions_ratio(None, 200.0) is None and interactions_ratio(600.0, None) is None
    assert interactions_ratio(100.0, 0.0) == math.inf
    with pytest.raises(ValueError, match="reference"):
        interactions_ratio(-1.0, 2.0)


# ---------------------------------------------------------------- diversity


def _clustered(seed: int, n_groups: int = 4, per_cluster: int = 10, clusters: int = 4, dim: int = 8):
    """Per group: ``clusters`` tight clusters of uneven size around random directions."""
    rng = np.random.default_rng(seed)
    rows, groups = [], []
    for g in range(n_groups):
        centres = rng.normal(size=(clusters, dim))
        sizes = [per_cluster * 3] + [per_cluster // 2] * (clusters - 1)  # one dominant mode
        for c, size in zip(centres, sizes):
            rows.append(c + 0.05 * rng.normal(size=(size, dim)))
            groups += [g] * size
    return np.concatenate(rows), np.array(groups)


@pytest.mark.parametrize("seed", range(3))
def test_farthest_point_subset_is_more_diverse_than_a_random_one(seed):
    emb, groups = _clustered(seed)
    k = 4
    fps = farthest_point_subset(emb, k, groups=groups, seed=seed)
    rnd = random_subset(emb, k, groups=groups, seed=seed)
    assert fps.shape == rnd.shape == (4 * k,)
    for idx in (fps, rnd):  # k rows of each group, no repeats
        assert np.bincount(groups[idx.numpy()]).tolist() == [k] * 4
        assert idx.unique().numel() == idx.numel()
    sim_fps = mean_pairwise_similarity(emb[fps.numpy()], groups[fps.numpy()])
    sim_rnd = mean_pairwise_similarity(emb[rnd.numpy()], groups[rnd.numpy()])
    assert sim_fps < sim_rnd - 0.1, (sim_fps, sim_rnd)
    # one row per cluster: the farthest-point subset spans every mode of each group
    assert sim_fps < mean_pairwise_similarity(emb, groups)
    # deterministic
    assert torch.equal(fps, farthest_point_subset(emb, k, groups=groups, seed=seed))


def test_similarity_and_entropy_values():
    e = torch.tensor([[1.0, 0.0], [2.0, 0.0], [0.0, 3.0]])
    # pairs (0,1): 1, (0,2): 0, (1,2): 0
    assert mean_pairwise_similarity(e) == pytest.approx(1 / 3)
    assert mean_pairwise_similarity(e, groups=[0, 0, 1]) == pytest.approx(1.0)  # singleton left out
    with pytest.raises(ValueError, match="two rows"):
        mean_pairwise_similarity(e, groups=[0, 1, 2])
    with pytest.raises(ValueError, match="zero vectors"):
        mean_pairwise_similarity([[0.0, 0.0], [1.0, 0.0]])
    assert mode_entropy([0, 1, 2, 3]) == pytest.approx(math.log(4))
    assert mode_entropy([0, 1, 2, 3], unit="bits") == pytest.approx(2.0)
    assert mode_entropy(torch.tensor([[5], [5], [1], [2]]), groups=[0, 0, 1, 1]) == pytest.approx(
        math.log(2) / 2)
    with pytest.raises(ValueError, match="unit"):
        mode_entropy([0], unit="dits")
    with pytest.raises(TypeError, match="integers"):
        mode_entropy([0.5, 1.0])
    with pytest.raises(ValueError, match="more than the rows"):
        farthest_point_subset(np.eye(3), 2, groups=[0, 0, 1])


# ---------------------------------------------------------------- coverage


def test_convex_hull_volume():
    cube = np.array(list(itertools.product([0.0, 1.0], repeat=3)))
    assert convex_hull_volume(cube) == pytest.approx(1.0)
    assert convex_hull_volume(torch.tensor(cube * 2)) == pytest.approx(8.0)
    inner = np.random.default_rng(0).uniform(0.1, 0.9, size=(50, 3))
    assert convex_hull_volume(np.concatenate([cube, inner])) == pytest.approx(1.0)
    # degenerate: documented as 0, not an error
    assert convex_hull_volume(cube[:3]) == 0.0  # fewer than D + 1 points
    assert convex_hull_volume(cube[[0, 1, 2, 3]]) == 0.0  # a face: flat in 3-D
    assert convex_hull_volume([[1.0, 2.0, 3.0]] * 10) == 0.0  # one repeated point
    assert convex_hull_volume([[0.0], [2.0], [0.5]]) == 2.0
    assert hull_volume_per_group(np.concatenate([cube, cube * 3]), [0] * 8 + [1] * 8) == {
        0: pytest.approx(1.0), 1: pytest.approx(27.0)}
    with pytest.raises(ValueError, match="2-D"):
        convex_hull_volume(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        convex_hull_volume([[0.0, float("inf")]])


def test_plot_token_scatter_writes_a_png_atomically(tmp_path):
    rng = np.random.default_rng(0)
    path = plot_token_scatter({1: rng.normal(size=(30, 3)), 0: rng.normal(size=(30, 3))},
                              tmp_path / "plots" / "scatter.png", title="tokens")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in path.parent.iterdir()] == ["scatter.png"]  # no temp file left
    with pytest.raises(ValueError, match="3-D"):
        plot_token_scatter({0: np.zeros((3, 2))}, tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


# ---------------------------------------------------------------- cell runner

import importlib.util  # noqa: E402
from pathlib import Path  # noqa: E402

from torchrl_extoken.recipes.cells import CELL_SCHEMA, Grid, load_cells, parse_shard, run_cells  # noqa: E402


def _files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_cell_runner_writes_records_and_skips_finished_cells(tmp_path):
    grid = Grid("demo", {"method": ["a", "b"], "seed": [0, 1]}, {"steps": 2})
    calls = []

    def cell_fn(cell):
        calls.append(cell.name)
        return {"x": np.float32(cell.seed) + 0.5, "v": torch.arange(2)}

    records = run_cells(grid, cell_fn, tmp_path, scale="small", argv=["bench.py"],
                        progress=False)
    assert calls == ["method=a__seed=0", "method=a__seed=1", "method=b__seed=0",
                     "method=b__seed=1"]
    assert _files(tmp_path / "cells") == [f"{n}.json" for n in calls]
    rec = json.loads((tmp_path / "cells" / "method=b__seed=1.json").read_text())
    assert rec["schema"] == CELL_SCHEMA and rec["seed"] == 1 and rec["scale"] == "small"
    assert rec["params"] == {"method": "b", "seed": 1} and rec["settings"] == {"steps": 2}
    assert rec["result"] == {"x": 1.5, "v": [0, 1]}
    assert rec["provenance"]["command"] == "python bench.py"
    assert {"torch", "torchrl"} <= set(rec["provenance"]["versions"])
    assert len(rec["provenance"]["source_fingerprint"]) == 12
    assert rec["wall_time_s"] >= 0 and "cpu_count" in rec["provenance"]["machine"]
    assert records[-1] == rec
    # a rerun runs nothing and returns the same records
    calls.clear()
    assert run_cells(grid, cell_fn, tmp_path, progress=False) == records and calls == []
    assert load_cells(tmp_path) == records
    # a record from other settings is refused, not mixed in
    with pytest.raises(ValueError, match="other parameters or settings"):
        run_cells(Grid("demo", grid.axes, {"steps": 3}), cell_fn, tmp_path, progress=False)


@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
def test_a_crash_mid_cell_leaves_no_cell_file_and_a_rerun_resumes(tmp_path, error):
    grid = Grid("demo", {"seed": [0, 1, 2]})
    calls = []

    def crashing(cell):
        calls.append(cell.seed)
        if cell.seed == 1:
            raise error("cut")
        return {"x": cell.seed}

    with pytest.raises(error, match="cut"):
        run_cells(grid, crashing, tmp_path, progress=False)
    assert calls == [0, 1]
    assert _files(tmp_path / "cells") == ["seed=0.json"]  # no cell 1, no temp file
    # a temp file a killed writer left is not a cell, and the rerun clears it
    (tmp_path / "cells" / ".seed=1.json.abc123.tmp").write_text("{")
    calls.clear()
    records = run_cells(grid, lambda c: calls.append(c.seed) or {"x": c.seed}, tmp_path,
                        progress=False)
    assert calls == [1, 2] and [r["result"]["x"] for r in records] == [0, 1, 2]
    assert _files(tmp_path / "cells") == ["seed=0.json", "seed=1.json", "seed=2.json"]


def test_shards_split_a_grid_and_leave_each_others_files_alone(tmp_path):
    grid = Grid("demo", {"seed": [0, 1, 2, 3, 4]})
    calls = []
    # another shard's writer is mid-write: its temporary file must survive this shard's start
    (tmp_path / "cells").mkdir()
    (tmp_path / "cells" / ".seed=1.json.abc.tmp").write_text("{")
    (tmp_path / "cells" / ".seed=2.json.abc.tmp").write_text("{")
    first = run_cells(grid, lambda c: calls.append(c.seed) or {"x": c.seed}, tmp_path,
                      progress=False, shard=(0, 2))
    assert calls == [0, 2, 4] and [r["result"]["x"] for r in first] == [0, 2, 4]
    assert (tmp_path / "cells" / ".seed=1.json.abc.tmp").exists()
    assert not (tmp_path / "cells" / ".seed=2.json.abc.tmp").exists()
    calls.clear()
    second = run_cells(grid, lambda c: calls.append(c.seed) or {"x": c.seed}, tmp_path,
                       progress=False, shard=(1, 2))
    assert calls == [1, 3] and [r["result"]["x"] for r in second] == [0, 1, 2, 3, 4]
    assert parse_shard("1/2") == (1, 2) and parse_shard(None) is None
    for bad in ("2/2", "a/b", "1"):
        with pytest.raises(ValueError, match="I/N|index < count"):
            parse_shard(bad)
    with pytest.raises(ValueError, match=r"shard must be \(index, count\)"):
        run_cells(grid, lambda c: {}, tmp_path, progress=False, shard=(0, 0))


def test_cell_runner_bad_input(tmp_path):
    with pytest.raises(ValueError, match="non-empty list"):
        Grid("demo", {"seed": []})
    with pytest.raises(TypeError, match="str, int, float or bool"):
        Grid("demo", {"seed": [[0]]})
    with pytest.raises(ValueError, match="collide"):
        Grid("demo", {"m": ["a b", "a-b"]}).cells("small", tmp_path)
    with pytest.raises(ValueError, match="scale"):
        run_cells(Grid("demo", {"seed": [0]}), lambda c: {}, tmp_path, scale="huge")
    with pytest.raises(TypeError, match="must return a dict"):
        run_cells(Grid("demo", {"seed": [0]}), lambda c: 1.0, tmp_path, progress=False)
    assert _files(tmp_path / "cells") == []
    (tmp_path / "cells" / "junk.json").write_text("[1]")
    with pytest.raises(ValueError, match="not a cell record"):
        load_cells(tmp_path)


# ---------------------------------------------------------------- make_results


def _make_results():
    path = Path(__file__).parents[1] / "benchmarks" / "make_results.py"
    spec = importlib.util.spec_from_file_location("make_results", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _record_all_benchmarks(results: Path) -> None:
    """Small real grids of every reported benchmark, through the cell runner."""
    x = [0, 100, 200, 300, 400]

    def sample_efficiency(c):
        speed = {"grpo": 1.0, "extoken": 2.0}[c.params["method"]] * c.params["budget"] / 8
        y = [min(1.0, speed * xi / 800 + 0.02 * c.seed) for xi in x]
        return {"final_success": y[-1], "curve": {"interactions": x, "success": y}}

    def diversity(c):
        level = {"B": 0.8, "diverse_B": 0.4, "2B": 0.6}[c.params["method"]]
        return {"final_success": 0.5 + 0.01 * c.seed, "mode_entropy_unit": "nats",
                "curve": {"interactions": x, "similarity": [level + 0.01 * c.seed] * 5,
                          "mode_entropy": [1 - level] * 5}}

    def coverage(c):
        rng = np.random.default_rng(c.seed)
        pts = {0: rng.normal(size=(20, 3)), 1: rng.normal(size=(20, 3)) + 2}
        return {"hull_volume": convex_hull_volume(np.concatenate(list(pts.values()))),
                "hull_volume_per_token": {str(t): convex_hull_volume(p) for t, p in pts.items()},
                "points_by_token": {str(t): p for t, p in pts.items()}}

    def k_ablation(c):
        return {"final_success": 0.1 * c.params["K"] + 0.01 * c.seed,
                "oracle_success": 0.15 * c.params["K"]}

    def selector_learning(c):
        # 2 tasks x 2 layouts; the selector moves from token 0 to token 1 everywhere
        tokens0, tokens1 = [[0, 0], [0, 0]], [[1, 1], [1, 1]]
        return {"evals": [{"step": 0, "success": 0.25, "tokens": tokens0},
                          {"step": 5, "success": 0.75, "tokens": tokens1}],
                "history": [{"step": 5, "train/token_entropy": 0.5}],
                "policy_bit_identical": True}

    def recap(c):
        # 2 tasks x 10 eval states; recap_tokens succeeds on 8, recap on 6, grpo on 4 of 10
        level = {"recap_tokens": 8, "recap": 6, "grpo": 4}[c.params["method"]]
        episodes = [[1] * level + [0] * (10 - level)] * 2
        res = {"final_success": level / 10, "initial_success": 0.4, "episodes": 64,
               "curve": {"interactions": x, "success": [0.4, 0.4, 0.5, 0.5, level / 10]},
               "final": {"success": level / 10, "episodes": {"success": episodes}}}
        if c.params["method"] != "grpo":
            res["recap_history"] = {"data/rows": [100, 200], "data/positive": [0.3, 0.3],
                                    "value/mae": [0.2, 0.1], "sft/loss_bc": [1.0, 0.9]}
        return res

    # greedy: token 0 succeeds on 1 of 4 layouts, token 1 on 3; sampled p: 0.25 and 0.75
    # everywhere, so the reachable value is 0.75 and the selector closes the whole gap
    reference = {"K": 2, "sampled_rollouts": 2,
                 "greedy": [[[1, 0], [0, 0]], [[1, 1], [1, 0]]],
                 "sampled": [[[[1, 0], [0, 0]], [[1, 1], [1, 0]]],
                             [[[0, 0], [0, 1]], [[1, 0], [1, 1]]]],
                 "baseline_greedy": [[0, 1], [0, 0]],
                 "summary": {"reachable_naive": 0.75, "reachable_held_out": 0.75,
                             "best_token_per_task": 0.75, "uniform_token": 0.5,
                             "greedy_oracle": 0.75, "greedy_uniform": 0.5}}
    (results / "selector_learning" / "small").mkdir(parents=True)
    (results / "selector_learning" / "small" / "reference.json").write_text(
        json.dumps(reference))
    run = {"gap_closed": 0.5, "start": 0.25, "end": 0.5, "worst_dip": 0.0}
    replay = {"protocol": {"seeds": [0, 1], "steps": 2, "budget": 16, "group_size": 8,
                           "learn_score_split": "1/1 eval layouts per task",
                           "outcomes": "Bernoulli(p_k(s))"},
              "variants": {"paper": {"gap_closed_mean": 0.5, "gap_closed_se": 0.1,
                                     "p_sel_gain_mean": 0.25, "worst_dip": -0.125,
                                     "seeds_below_start": 1, "runs": [run, run]}},
              "full_information_fit": {"gap_closed_mean": 0.8, "gap_closed_se": None,
                                       "p_sel_gain_mean": 0.4, "worst_dip": 0.0,
                                       "seeds_below_start": 0, "runs": [run]}}
    (results / "selector_learning" / "small" / "replay.json").write_text(json.dumps(replay))
    grids = [(Grid("sample_efficiency", {"method": ["grpo", "extoken"], "budget": [8, 16],
                                         "seed": [0, 1]}), sample_efficiency),
             (Grid("diversity", {"method": ["B", "diverse_B", "2B"], "seed": [0, 1]}), diversity),
             (Grid("coverage", {"method": ["extoken"], "seed": [0, 1]}), coverage),
             (Grid("k_ablation", {"K": [2, 4], "seed": [0]}), k_ablation),
             (Grid("selector_learning", {"variant": ["paper"], "seed": [0, 1]}),
              selector_learning),
             (Grid("recap", {"seed": [0, 1, 2], "method": ["recap_tokens", "recap", "grpo"]}),
              recap)]
    for grid, fn in grids:
        run_cells(grid, fn, results / grid.benchmark / "small", argv=["x.py"], progress=False)

    def rl_climb(c):
        # v1 climbs 0.60 -> 0.63 in 60 steps, "fast" to 0.80 (+ 0.01 per seed); per step 30 s
        top = {"v1": 0.63, "fast": 0.80}[c.params["lever"]] + 0.01 * c.seed
        steps = [0, 20] if c.scale == "small" else [0, 20, 40, 60]
        succ = [0.60 + (top - 0.60) * s / steps[-1] for s in steps]
        hist = {"losses/approx_kl": [0.01] * steps[-1], "losses/clipfrac": [0.03] * steps[-1],
                "losses/grad_norm": [7.0] * steps[-1], "train/groups_kept": [30] * steps[-1]}
        return {"curve": {"interactions": [s * 1000 for s in steps], "steps": steps,
                          "success": succ},
                "initial_success": succ[0], "final_success": succ[-1], "stopped_at": None,
                "initial_per_task": {"red_on_blue": 0.2}, "final_per_task": {"red_on_blue": top - 0.4},
                "history": hist, "step_seconds": 30.0,
                "lever_changes": {} if c.params["lever"] == "v1" else {"lr": 1e-4}}

    for scale, axes in (("small", {"protocol": ["held_out"], "lever": ["v1", "fast"],
                                   "seed": [0]}),
                        ("medium", {"suite": ["spatial"], "start": ["recipe"],
                                    "protocol": ["held_out"], "lever": ["v1", "fast"],
                                    "seed": [0, 1, 2]})):
        run_cells(Grid("rl_climb", axes, {"budget": 512}), rl_climb,
                  results / "rl_climb" / scale, scale=scale, argv=["x.py"], progress=False)


def test_make_results_is_deterministic_and_reads_only_the_records(tmp_path):
    make_results = _make_results()
    results = tmp_path / "results"
    _record_all_benchmarks(results)
    out = tmp_path / "bench" / "RESULTS.md"
    argv = ["--results", str(results), "--out", str(out), "--threshold", "0.5"]
    make_results.main(argv)
    first = out.read_bytes()
    pngs = {p.name: p.read_bytes() for p in (out.parent / "plots").iterdir()}
    assert sorted(pngs) == ["coverage_extoken.png", "diversity.png", "k_ablation.png",
                            "recap.png", "rl_climb.png", "sample_efficiency.png",
                            "selector_learning.png"]
    make_results.main(argv)
    assert out.read_bytes() == first
    assert {p.name: p.read_bytes() for p in (out.parent / "plots").iterdir()} == pngs
    page = first.decode()
    assert "No results yet" not in page
    # RL that climbs: its first line sums it up; the rule picks "fast" (0.81 vs 0.64 at 60)
    climb = page.split("## RL that climbs (`rl_climb`)\n\n", 1)[1]
    assert climb.startswith("**T1: greedy 0.810 (lowest seed 0.800) at step 60; T2: not "
                            "measured yet (0 of 3 seeds); T3: not measured yet**")
    assert "the rule chose `fast`" in page
    assert "Its best two, for the confirmation: `fast`." in page
    assert 'RECIPE_GRPO = `{"epochs": 4, ' in page and '"lr": 0.0001' in page
    for name in pngs:
        assert f"](plots/{name})" in page
    # extoken learns twice as fast: threshold 0.5 at x=400 (grpo, budget 8) vs 200
    assert "| extoken | 8 | 200 | 2/2 | 2.00 |" in page
    assert "| grpo | 8 | 400 | 2/2 | 1.00 |" in page
    # the k-ablation means and intervals: K=2 -> 0.200, one seed -> degenerate
    assert "| 2 | 0.200 [0.200, 0.200] (n=1) |" in page
    # selector learning: greedy 0.25 -> 0.75 by lookup (= the recorded evals), p_sel
    # 0.25 -> 0.75, the whole gap to the reachable 0.75 closed
    row = next(line for line in page.splitlines() if line.startswith("| paper |"))
    assert "| 1.000 [1.000, 1.000] (n=2) | 0/2 |" in row and "| 2/2 | 2/2 |" in row
    # the offline replay's table, from replay.json
    assert "| `paper` | 0.50 (0.10) | 0.250 | -0.125 | 1/2 |" in page
    assert "| full-information fit | 0.80 | 0.400 | 0.000 | 0/1 |" in page
    assert "| 0.500 [0.500, 0.500] (n=2) |" in row  # paired greedy end - start
    # recap: paired differences over the 20 states of each of 3 seeds, and their verdicts
    rows = {line.split(" | ")[0]: line for line in page.splitlines() if " - `" in line}
    assert rows["| `recap_tokens` - `grpo`"].startswith("| `recap_tokens` - `grpo` | 0.800 - "
                                                     "0.400 | +0.400 [")
    assert rows["| `recap_tokens` - `grpo`"].endswith("| 3 | 20 | `recap_tokens` beats `grpo` |")
    assert rows["| `recap` - `grpo`"].endswith("`recap` beats `grpo` |")
    assert "| `recap_tokens` - `recap` | 0.800 - 0.600 | +0.200 [" in page


def test_make_results_skips_absent_sections(tmp_path):
    make_results = _make_results()
    results = tmp_path / "results"
    run_cells(Grid("k_ablation", {"K": [2], "seed": [0, 1]}),
              lambda c: {"final_success": 0.25 + 0.1 * c.seed}, results / "k" / "small",
              progress=False)
    out = tmp_path / "RESULTS.md"
    (tmp_path / "plots").mkdir()
    (tmp_path / "plots" / "diversity.png").write_bytes(b"old")  # from records now gone
    make_results.main(["--results", str(results), "--out", str(out)])
    page = out.read_text()
    for bench in ("rl_climb", "sample_efficiency", "diversity", "coverage", "recap"):
        assert f"No results yet: no `{bench}` cell records." in page
    assert "| 2 | 0.300 [" in page and "(n=2) | n/a |" in page  # no oracle recorded
    assert _files(tmp_path / "plots") == ["k_ablation.png"]
    # nothing at all: every section says so
    make_results.main(["--results", str(tmp_path / "none"), "--out", str(out)])
    assert out.read_text().count("No results yet") == 7


def test_default_threshold_is_reached_by_the_reference_itself(tmp_path):
    """Seeds whose curves end at different interaction counts: the band stops at the earliest
    end, and the default threshold is the band's last value, so the reference reaches it."""
    make_results = _make_results()
    results = tmp_path / "results"

    def cell(c):
        end = 400 + 100 * c.seed  # seed 1 runs longer episodes
        x = [0, end / 2, end]
        y = [0.2, 0.3 + 0.05 * c.seed, 0.4 + 0.1 * c.seed]
        return {"final_success": y[-1], "curve": {"interactions": x, "success": y}}

    run_cells(Grid("sample_efficiency", {"method": ["grpo"], "budget": [8], "seed": [0, 1]}),
              cell, results / "se" / "small", progress=False)
    out = tmp_path / "RESULTS.md"
    make_results.main(["--results", str(results), "--out", str(out)])
    page = out.read_text()
    assert "| grpo | 8 | 400 | 1/2 | 1.00 |" in page, page


def test_paired_bootstrap_covers_a_known_difference_and_checks_its_input():
    rng = np.random.default_rng(0)
    # 3 seeds x 400 states; a succeeds with p = 0.7, b with 0.5
    a = (rng.random((3, 400)) < 0.7).astype(int)
    b = (rng.random((3, 400)) < 0.5).astype(int)
    m = paired_bootstrap(a, b, n_boot=2000)
    d = (a - b).ravel()
    assert m.n == 3 and m.mean == pytest.approx(d.mean()) and m.lo < m.mean < m.hi
    # the states' standard error, widened a little by the seed level: not a t interval
    # on 3 seeds (which would be ~4x wider), not a degenerate one
    half, se = (m.hi - m.lo) / 2, d.std(ddof=1) / math.sqrt(d.size)
    assert 1.96 * se * 0.7 < half < 1.96 * se * 2.0 and m.lo > 0
    assert paired_bootstrap(a, b, n_boot=2000) == m  # seeded
    same = paired_bootstrap(a, a, n_boot=500)
    assert same.mean == same.lo == same.hi == 0.0
    with pytest.raises(ValueError, match=r"one shape \[seeds, init_states\]"):
        paired_bootstrap(a, b[:, :10])
    point, lo, hi, ok = bootstrap_seeds(lambda x: None, [[1, 2]], n_boot=50)
    assert point is None and lo is None and ok == 0.0


def _verdict_grid(results: Path, ext_gain: float, seeds=(0, 1, 2), design_gain=None) -> None:
    """sample_efficiency cells with final paired evals: extoken@256 succeeds on a fraction
    ``0.5 + ext_gain`` of 100 states, grpo@256 on 0.5, grpo@512 on 0.6 (and, with
    ``design_gain``, the design change extoken_per_rollout@256 on ``0.5 + design_gain``)."""
    p_of = {("extoken", 256): 0.5 + ext_gain, ("grpo", 256): 0.5, ("grpo", 512): 0.6}
    methods = ["grpo", "extoken"]
    if design_gain is not None:
        p_of[("extoken_per_rollout", 256)] = 0.5 + design_gain
        methods.append("extoken_per_rollout")

    def cell(c):
        p = p_of[(c.params["method"], c.params["budget"])]
        rng = np.random.default_rng(c.seed)
        states = (rng.random((2, 50)) < p).astype(int)
        x = [0, 100 * c.params["budget"], 200 * c.params["budget"]]
        y = [0.4, (0.4 + p) / 2, p]
        return {"final_success": float(states.mean()), "curve": {"interactions": x, "success": y},
                "final": {"success": float(states.mean()),
                          "episodes": {"success": states.tolist()}}}

    grid = Grid("sample_efficiency", {"method": methods, "budget": [256, 512],
                                      "seed": list(seeds)},
                where=lambda p: p["method"] == "grpo" or p["budget"] == 256)
    run_cells(grid, cell, results / "se" / "medium", scale="medium", progress=False)


@pytest.mark.parametrize("gain, word", [(0.3, "beats"), (-0.3, "trails")])
def test_make_results_states_the_verdict_from_paired_final_evals(tmp_path, gain, word):
    make_results = _make_results()
    results = tmp_path / "results"
    _verdict_grid(results, gain)
    out = tmp_path / "RESULTS.md"
    make_results.main(["--results", str(results), "--out", str(out)])
    page = out.read_text()
    assert "fixed before the medium grid ran" in page
    verdict = next(line for line in page.splitlines() if line.startswith("**Verdict:"))
    assert f"ExToken@256 {word} GRPO@256" in verdict, verdict
    assert "| extoken@256 - grpo@256 |" in page and "| 3 | 100 |" in page
    assert "Secondary: interactions to reach grpo@512" in page
    # the README's headline block carries the same verdict; the rest of the README stays
    readme = tmp_path / "README.md"
    readme.write_text("# x\n<!-- headline:start -->\nold\n<!-- headline:end -->\nafter\n")
    make_results.main(["--results", str(results), "--out", str(out), "--readme", str(readme)])
    text = readme.read_text()
    assert verdict in text and "old" not in text and text.endswith("<!-- headline:end -->\nafter\n")
    # the few-shot verdict (#33) opens the block: pending while it has no cells
    assert text.startswith("# x\n<!-- headline:start -->\nFew-shot verdict (#33): no "
                           "`sample_efficiency` cells at scale `fewshot` yet.\n\n"
                           "`sample_efficiency` at scale `medium`")


def test_make_results_judges_the_design_change_by_the_primary_rule(tmp_path):
    """The design change's cells get their own paired rows, against both GRPO references
    and ExToken@256 as it was, and their own verdict sentence in the README headline."""
    make_results = _make_results()
    results = tmp_path / "results"
    _verdict_grid(results, -0.3, design_gain=0.4)
    out, readme = tmp_path / "RESULTS.md", tmp_path / "README.md"
    readme.write_text("<!-- headline:start -->\n<!-- headline:end -->\n")
    make_results.main(["--results", str(results), "--out", str(out), "--readme", str(readme)])
    page = out.read_text()
    assert "Design change, fixed before its cells ran" in page
    for ref in ("grpo@256", "grpo@512", "extoken@256"):
        assert f"| extoken_per_rollout@256 - {ref} |" in page
    design = next(line for line in page.splitlines() if line.startswith("**Design change:"))
    assert "`extoken_per_rollout`@256 beats GRPO@256" in design
    assert "beats ExToken@256" in design
    assert "ExToken@256 trails GRPO@256" in page  # the primary verdict is unchanged by it
    assert design in readme.read_text()


def test_make_results_keeps_the_verdict_pending_until_every_seed_is_in(tmp_path):
    make_results = _make_results()
    results = tmp_path / "results"
    _verdict_grid(results, 0.3, seeds=(0, 1))
    out = tmp_path / "RESULTS.md"
    make_results.main(["--results", str(results), "--out", str(out)])
    page = out.read_text()
    assert "**Verdict pending**" in page and "extoken@256 2/3" in page
    assert "**Verdict:" not in page


def _fewshot_grid(results: Path, arm_gain: float, seeds: int, arm_speed: float = 2.0,
                  grpo512_gain: float = 0.0, peer: bool = False) -> None:
    """Few-shot cells: on 500 eval states per seed GRPO@256 succeeds on a base set, the
    ExToken arm@256 on that set plus a share ``arm_gain`` of the rest (so the paired
    difference is tight), GRPO@512 on the base set; the arm's curve rises ``arm_speed``
    times as fast per interaction as GRPO@512's and ends at its final success."""
    def cell(c):
        arm = (c.params["method"], c.params["budget"])
        rng = np.random.default_rng(c.seed)
        base = rng.random(500) < 0.4 + 0.01 * c.seed
        gain = {("extoken_recipe", 256): arm_gain, ("grpo", 512): grpo512_gain,
                ("grpo_peer", 512): 0.5}.get(arm, 0.0)
        states = base | (np.random.default_rng(100 + c.seed).random(500) < gain)
        steps = [0, 20, 40, 60]
        x = [s * arm[1] * 50 for s in steps]
        final = float(states.mean())
        if arm == ("extoken_recipe", 256):
            y = [0.2, min(final, 0.2 + arm_speed * 0.1), final, final]
        else:
            y = [0.2, 0.3, 0.35, final]
        return {"final_success": final, "initial_success": 0.2,
                "wall_time": {"collect": 60 * 20.0 * arm[1] / 512, "update": 60 * 5.0, "eval": 99.0},
                "curve": {"interactions": x, "success": y, "steps": steps},
                "final": {"success": final, "episodes": {"success": [states.astype(int).tolist()]}}}

    primary = [("grpo", 256), ("grpo", 512), ("extoken_recipe", 256)]
    peers = [("grpo_peer", 512)] if peer else []
    grid = Grid("sample_efficiency", {"method": ["grpo", "extoken_recipe", "grpo_peer"],
                                      "budget": [256, 512], "seed": list(range(seeds))},
                settings={"steps": 60}, where=lambda p: (p["method"], p["budget"]) in primary
                or ((p["method"], p["budget"]) in peers and p["seed"] == 0))
    run_cells(grid, cell, results / "se" / "fewshot", scale="fewshot", progress=False)


def test_fewshot_section_waits_for_the_power_estimates_seeds_then_states_the_verdict(tmp_path):
    make_results = _make_results()
    results, out = tmp_path / "results", tmp_path / "RESULTS.md"
    _fewshot_grid(results, 0.3, seeds=2)
    make_results.main(["--results", str(results), "--out", str(out)])
    page = out.read_text()
    assert "fixed before the grid's first cell" in page
    assert "Power estimate from the pilot" in page and "seeds used: 5" in page
    assert "**Few-shot verdict pending**" in page and "extoken_recipe@256 2/5" in page
    assert "Provisional, not the verdict" in page and "Few-shot verdict: (a)" not in page
    # the medium section is still there, on its own
    assert "## Sample efficiency (`sample_efficiency`)" in page

    _fewshot_grid(results, 0.3, seeds=5)
    readme = tmp_path / "README.md"
    readme.write_text("<!-- headline:start -->\n<!-- headline:end -->\n")
    make_results.main(["--results", str(results), "--out", str(out), "--readme", str(readme)])
    page = out.read_text()
    summary = next(line for line in page.splitlines() if line.startswith("Few-shot verdict: (a)"))
    assert "seeds 5" in summary and "machine hours" in summary
    sentence = next(line for line in page.splitlines() if line.startswith("**The ExToken arm@256"))
    assert "beats GRPO@256" in sentence and "with fewer interactions" in sentence
    assert sentence in readme.read_text() and summary in readme.read_text()
    assert "sample_efficiency_fewshot.png" in page
    # the cost target scales by the B=512 step timed in the grid's own GRPO@512 cells
    assert "25.0 s per B=512 step (the mean of this grid's GRPO@512 cells" in page


def _fewshot_page(tmp_path: Path, arm_gain: float, seeds: int, **grid) -> str:
    """RESULTS.md after the few-shot cells of :func:`_fewshot_grid` (added to those before)."""
    results, out = tmp_path / "results", tmp_path / "RESULTS.md"
    _fewshot_grid(results, arm_gain, seeds, **grid)
    _make_results().main(["--results", str(results), "--out", str(out)])
    return out.read_text()


def test_fewshot_peer_protocol_sits_apart_beside_its_held_out_twin(tmp_path):
    without = _fewshot_page(tmp_path, 0.3, seeds=5)
    page = _fewshot_page(tmp_path, 0.3, seeds=5, peer=True)
    table = page.split("The peer protocol, once (seed 0;", 1)[1].split("\n\n", 2)[1]
    rows = [r.split(" | ") for r in table.splitlines()[2:]]
    assert [(r[0].lstrip("| "), r[1]) for r in rows] == [("grpo_peer@512", "peer"),
                                                        ("grpo@512", "held-out")]
    assert float(rows[0][-1].rstrip(" |")) > float(rows[1][-1].rstrip(" |"))  # its 0.5 gain
    # the verdict, the curve areas and the curves read the held-out cells only
    verdict = next(x for x in page.splitlines() if x.startswith("Few-shot verdict: (a)"))
    assert verdict.split("; grid")[0] in without
    areas = page.split("Curve areas (mean periodic", 1)[1].split("\n\n", 2)[1]
    assert "grpo@512" in areas and "grpo_peer" not in areas
    # the peer cells count in where the grid's time went, and so in its cost
    assert "| grpo_peer@512 | 1 |" in page.split("Where this grid's time went", 1)[1]


def test_grid_time_names_the_cell_whose_phase_ran_far_slower_than_its_arm():
    _make_results()  # puts benchmarks/ on sys.path
    from report.grid_time import outliers, phase_rows, time_lines

    def cell(seed, evals):
        return {"name": f"seed={seed}", "params": {"method": "grpo", "budget": 256},
                "settings": {"steps": 10}, "wall_time_s": 600.0,
                "result": {"wall_time": {"collect": 100.0 + seed, "update": 20.0, "eval": evals}}}

    cells = [cell(0, 60.0), cell(1, 3000.0), cell(2, 70.0)]
    rows = phase_rows(cells)
    assert rows[("grpo", 256)][0]["collect"] == 10.0  # seconds per RL step
    assert outliers(rows) == ["`seed=1`: eval 3000.0 s against its arm's median 70.0"]
    lines = time_lines(cells, "a grid")
    assert "| grpo@256 | 3 | 10.1 [10.0, 10.2] | 2.0 [2.0, 2.0] | 70.0 [60.0, 3000.0] | 0.50 |" in lines
    assert outliers(phase_rows(cells[::2])) == []


def test_fewshot_projection_prices_missing_cells_by_their_arm_or_their_budget():
    _make_results()  # puts benchmarks/ on sys.path
    from report.fewshot import planned_cells, projected_hours

    def cell(method, budget, seed, hours):
        return {"params": {"method": method, "budget": budget}, "seed": seed,
                "wall_time_s": hours * 3600}

    assert sum(planned_cells(6).values()) == 3 * 6 + 2 * 3 + 2
    assert projected_hours({}, 6) == (0, 26, None)
    groups = {("grpo", 256): [cell("grpo", 256, 0, 1.0), cell("grpo", 256, 1, 1.0)],
              ("grpo", 512): [cell("grpo", 512, 0, 4.0)]}
    done, planned, hours = projected_hours(groups, 6)
    # grpo@256: 6 x 1 h; grpo@512: 6 x 4 h; every other arm at the finished cells' median
    # hours per rollout (1/256 h) times its budget: extoken_recipe@256 6 x 1, @512 3 x 2,
    # uniform@256 3 x 1, the two peer arms at 512 2 x 2; over 2 shards
    assert (done, planned) == (3, 26)
    assert hours == pytest.approx((6 + 24 + 6 + 6 + 3 + 4) / 2)


def test_fewshot_ratio_counts_an_arm_that_never_reaches_as_zero(tmp_path):
    page = _fewshot_page(tmp_path, 0.0, seeds=5, grpo512_gain=0.2)  # the arm ends below GRPO@512
    summary = next(line for line in page.splitlines()
                   if line.startswith("Few-shot verdict: (a)") or
                   line.startswith("Provisional"))
    assert "(a) 0.00 [0.00, 0.00]" in summary


# ---------------------------------------------------------------- make_results: Stacks


def _stacks(page: str) -> str:
    return page.split("## Stacks\n\n", 1)[1]


def _write_json(path: Path, payload: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload))


def _device_payload(rows: list[dict], gpu=None) -> dict:
    return {"config": {"B": 64, "G": 8, "collector": "multi_sync", "num_workers": 2,
                       "epochs": 4, "minibatch_size": 256},
            "cuda": gpu is not None, "gpu": gpu, "rows": rows,
            "command": "python benchmarks/device.py --B 64", "fingerprint": "abc123"}


def _device_row(device: str, collect: float) -> dict:
    return {"device": device, "collect_s": collect, "update_s": 2.25, "sync_s": 0.0625,
            "step_s": collect + 2.3125, "decisions": 1500}


def _stacks_results(results: Path) -> None:
    """Small result files of the four Stacks benchmarks, and two hf_actor cells."""
    _write_json(results / "device" / "device.json", _device_payload([_device_row("cpu", 10.5)]))
    rows = [{"suite": "spatial", "format": fmt, "demos": 300, "tasks": 10,
             "write_s": None if fmt == "in memory" else 0.5,
             "read_s": None if fmt == "in memory" else 0.75, "modes_equal": True,
             "frame_equal": fmt == "in memory", "nmi": {"K=3": 1.0, "auto": 0.875},
             "labels_equal": {"K=3": True, "auto": fmt != "lerobot v3.0"}}
            for fmt in ("in memory", "hdf5 (LIBERO)", "lerobot v3.0")]
    _write_json(results / "demo_files" / "demo_files.json",
                {"command": "python benchmarks/demo_files.py", "source_sha1": "def456",
                 "config": {"suites": ["spatial"], "demos_per_task": 30, "seed": 0,
                            "methods": {"K=3": {"K": 3}, "auto": {"K": "auto"}}},
                 "rows": rows})

    def scored(k3: float, auto: float, tasks: int) -> dict:
        return {"K=3": {"nmi": k3, "per_task": dict.fromkeys(map(str, range(tasks)))},
                "auto": {"nmi": auto, "per_task": dict.fromkeys(map(str, range(tasks)))}}

    _write_json(results / "auto_tokens" / "auto_tokens.json",
                {"command": "python benchmarks/auto_tokens.py", "source_sha1": "789abc",
                 "config": {"suites": ["spatial", "held_out"], "demos_per_task": 30, "seed": 0,
                            "K_max": 6}, "tolerance": 0.02,
                 "targets": {"spatial": {"auto": 0.5, "K=3": 0.75, "met": False}},
                 "results": {"spatial": scored(0.75, 0.5, 10), "held_out": scored(0.625, 1.0, 1)},
                 "held_out_task": {"name": "push, 3 approaches",
                                   "results": scored(0.8125, 0.875, 1)}})
    settings = {"suite": "spatial", "tasks": [0, 1], "num_layers": 2, "hidden_size": 32,
                "warmup_steps": 20, "demos_per_task": 4, "rl_steps": 1, "B": 8,
                "eval_init_states": 2, "step_B": 8}

    def hf_cell(c):
        step = {"device": "cpu", "collect_s": 1.0, "update_s": 0.5, "sync_s": 0.0}
        return {"success_before": 0.25 + 0.25 * c.seed, "success_after": 0.5 + 0.25 * c.seed,
                "parameters": 12345,
                "step": {"hf": {**step, "step_s": 1.5}, "extoken": {**step, "step_s": 0.75}}}

    out = results / "hf_actor" / "small"
    records = run_cells(Grid("hf_actor", {"seed": [0, 1]}, settings), hf_cell, out,
                        argv=["benchmarks/hf_actor.py"], progress=False)
    _write_json(out / "hf_actor.json", {"records": records})


def test_make_results_stacks_section_reads_the_result_files(tmp_path):
    make_results = _make_results()
    results, out = tmp_path / "results", tmp_path / "RESULTS.md"
    _stacks_results(results)
    argv = ["--results", str(results), "--out", str(out)]
    make_results.main(argv)
    first = out.read_bytes()
    make_results.main(argv)
    assert out.read_bytes() == first  # deterministic
    page = first.decode()
    stacks = _stacks(page)
    assert "Not measured yet" not in stacks and "## Other records" not in page
    # the device table: the file's CPU row; no CUDA row in the file: not run
    assert "this file holds B=64" in stacks
    assert "| cpu | 10.50 | 2.25 | 0.062 | 12.81 | 1500 |" in stacks
    assert "| cuda | not run: no GPU was lent | n/a | n/a | n/a | n/a |" in stacks
    # demo files: one row per suite and format, with the file's numbers
    assert ("| spatial | hdf5 (LIBERO) | 300 | 10 | 0.75 | yes | no | 1.000 | 0.875 | yes "
            "| yes |") in stacks
    assert "| spatial | lerobot v3.0 | 300 | 10 | 0.75 | yes | no | 1.000 | 0.875 | yes | no |" \
        in stacks
    assert "| spatial | in memory | 300 | 10 | n/a | yes | yes |" in stacks
    # the HF actor: success before and after RL per seed, both step times, the mean
    assert "Scale `small`" in stacks
    assert "| 0 | 0.250 | 0.500 | 1.50 | 0.75 | 12345 | cpu |" in stacks
    assert "| 1 | 0.500 | 0.750 | 1.50 | 0.75 | 12345 | cpu |" in stacks
    assert "| mean [95% t] | 0.375 [" in stacks
    # the auto rule beside K=3, per suite and on the held-out task
    assert "| spatial | 10 | 0.750 | 0.500 | -0.250 | missed |" in stacks
    assert "| held_out | 1 | 0.625 | 1.000 | 0.375 | n/a |" in stacks
    assert "| push, 3 approaches (not ours, not tuned on) | 1 | 0.812 | 0.875 | 0.062 | n/a |" \
        in stacks
    # a CUDA run fills its row in
    _write_json(results / "device" / "device.json", _device_payload(
        [_device_row("cpu", 10.5), _device_row("cuda:0", 4.5)], gpu="NVIDIA H100"))
    make_results.main(argv)
    stacks = _stacks(out.read_text())
    assert "| cuda:0 (NVIDIA H100) | 4.50 | 2.25 | 0.062 | 6.81 | 1500 |" in stacks
    assert "not run" not in stacks


def test_make_results_stacks_section_without_files(tmp_path):
    make_results = _make_results()
    out = tmp_path / "RESULTS.md"
    none = tmp_path / "none"
    make_results.main(["--results", str(none), "--out", str(out)])
    stacks = _stacks(out.read_text())
    for file in ("device/device.json", "demo_files/demo_files.json",
                 "hf_actor/<scale>/hf_actor.json", "auto_tokens/auto_tokens.json"):
        assert f"Not measured yet: no `{none.as_posix()}/{file}`" in stacks
    assert stacks.count("Not measured yet") == 4


def test_make_results_stacks_section_names_a_bad_file(tmp_path):
    make_results = _make_results()
    results, out = tmp_path / "results", tmp_path / "RESULTS.md"
    _write_json(results / "device" / "device.json", {"rows": []})
    with pytest.raises(ValueError, match=r"device/device\.json has no entry 'config'"):
        make_results.main(["--results", str(results), "--out", str(out)])
    (results / "device" / "device.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"device/device\.json: not a JSON result file"):
        make_results.main(["--results", str(results), "--out", str(out)])
    assert not out.exists()  # nothing half-written


@pytest.mark.slow
def test_demo_files_benchmark_output_renders_in_the_stacks_section(tmp_path):
    """benchmarks/demo_files.py at a tiny size: its real file, rendered by make_results."""
    pytest.importorskip("h5py", reason="extra [hdf5] (h5py) is not installed")
    pytest.importorskip("pyarrow", reason="extra [lerobot] (pyarrow) is not installed")
    path = Path(__file__).parents[1] / "benchmarks" / "demo_files.py"
    spec = importlib.util.spec_from_file_location("demo_files_benchmark", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    results = tmp_path / "results"
    payload = bench.main(["--suites", "spatial", "--demos-per-task", "4",
                          "--out", str(results / "demo_files")])
    rows = {r["format"]: r for r in payload["rows"]}
    assert list(rows) == ["in memory", *bench.FORMATS]
    first = rows[bench.FORMATS[0]]
    for fmt in bench.FORMATS:  # every format holds the same demos: the same tokens
        assert rows[fmt]["demos"] == 40 and rows[fmt]["tasks"] == 10 and rows[fmt]["modes_equal"]
        assert rows[fmt]["nmi"] == first["nmi"] and rows[fmt]["labels_equal"] == \
            first["labels_equal"], fmt
        assert 0.0 <= rows[fmt]["nmi"]["K=3"] <= 1.0 and rows[fmt]["read_s"] > 0
    assert (results / "demo_files" / "demo_files.md").is_file()
    out = tmp_path / "RESULTS.md"
    _make_results().main(["--results", str(results), "--out", str(out)])
    stacks = _stacks(out.read_text())
    k3 = f"{rows['lerobot v3.0']['nmi']['K=3']:.3f}"
    assert f"| spatial | lerobot v3.0 | 40 | 10 | {rows['lerobot v3.0']['read_s']:.2f} | yes " \
           f"| no | {k3} |" in stacks


def test_seeds_for_power_gives_the_power_it_promises_in_simulation():
    from scipy import stats as st

    from torchrl_extoken.analysis import seeds_for_power

    rng = np.random.default_rng(0)
    # a pilot whose two seeds' mean differences are 0.04 apart, on 500 paired states
    a = (rng.random((2, 500)) < 0.55).astype(float)
    b = (rng.random((2, 500)) < 0.50).astype(float)
    est = seeds_for_power(a, b, delta=0.03)
    n, sd = est.seeds, est.sd_seed_difference
    assert est.pilot_seeds == 2 and 2 <= n < 100

    def rejection_rate(n_seeds, trials=4000):
        d = rng.normal(0.03, sd, size=(trials, n_seeds))
        return float((st.ttest_1samp(d, 0.0, axis=1).pvalue < 0.05).mean())

    # the promised count reaches 80% power; one seed fewer falls short (MC margin 2.5 pts)
    assert rejection_rate(n) >= 0.775
    assert rejection_rate(n - 1) < 0.80 + 0.025 or n == 2


def test_seeds_for_power_never_trusts_two_agreeing_seeds_below_the_eval_noise():
    from torchrl_extoken.analysis import seeds_for_power

    rng = np.random.default_rng(1)
    a = (rng.random((1, 500)) < 0.6).astype(float)
    b = (rng.random((1, 500)) < 0.5).astype(float)
    twin = seeds_for_power(np.vstack([a, a]), np.vstack([b, b]), delta=0.03)
    assert twin.between == 0.0 and twin.sd_seed_difference == twin.within > 0
    # eval noise alone on 500 states (~0.031 per seed) needs several seeds for 3 points
    assert twin.seeds >= 5
    # a larger effect needs fewer seeds; a smaller one more
    assert seeds_for_power(np.vstack([a, a]), np.vstack([b, b]), delta=0.1).seeds < twin.seeds
    assert seeds_for_power(np.vstack([a, a]), np.vstack([b, b]), delta=0.01).seeds > twin.seeds


@pytest.mark.parametrize("kwargs, match", [
    (dict(a=np.ones((1, 5)), b=np.ones((1, 5)), delta=0.03), r"\[1, 5\]|seeds >= 2"),
    (dict(a=np.ones((2, 5)), b=np.ones((2, 4)), delta=0.03), r"\(2, 5\) and \(2, 4\)"),
    (dict(a=np.full((2, 5), np.nan), b=np.ones((2, 5)), delta=0.03), "finite"),
    (dict(a=np.ones((2, 5)), b=np.ones((2, 5)), delta=0.0), r"delta .*\(0.0, inf\).*0.0"),
    (dict(a=np.ones((2, 5)), b=np.ones((2, 5)), delta=0.03, power=1.5), r"power .*1.5"),
])
def test_seeds_for_power_names_a_bad_pilot_or_target(kwargs, match):
    from torchrl_extoken.analysis import seeds_for_power

    with pytest.raises(ValueError, match=match):
        seeds_for_power(**kwargs)
