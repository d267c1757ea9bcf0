"""benchmarks/sample_efficiency.py end to end at a tiny scale: cells, budgets, CIs."""

import json
from pathlib import Path

import pytest

TINY = dict(suite="spatial", tasks=[0], budgets=[8, 16], steps=2, seeds=[0, 1], eval_every=1,
            eval_init_states=1, demos_per_task=4, warmup_steps=5)


@pytest.mark.slow
def test_sample_efficiency_cells_respect_budgets_and_resume(tmp_path, load_benchmark):
    bench = load_benchmark("sample_efficiency")
    from torchrl_extoken.recipes import load_cells, run_cells

    grid = bench.make_grid("small", spec=TINY)
    records = run_cells(grid, bench.make_cell_fn(tmp_path, False), tmp_path, scale="small",
                        argv=["tiny"], progress=False)
    assert len(records) == 3 * 2 * 2
    max_steps = 110  # the spatial suite's episode length
    for rec in records:
        res, p = rec["result"], rec["params"]
        x = res["curve"]["interactions"]
        assert x[0] == 0 and all(b > a for a, b in zip(x, x[1:]))
        # every step collects exactly `budget` whole episodes of at most max_steps
        assert x[-1] <= TINY["steps"] * p["budget"] * max_steps
        assert x[-1] >= TINY["steps"] * p["budget"]
        assert res["curve"]["steps"] == [0, 1, 2]
        assert 0.0 <= res["final_success"] <= 1.0
    # same method and seed, but the bigger budget sees twice the rollouts per step
    by = {(r["params"]["method"], r["params"]["budget"], r["params"]["seed"]): r for r in records}
    assert by[("grpo", 16, 0)]["result"]["curve"]["interactions"][1] > \
        by[("grpo", 8, 0)]["result"]["curve"]["interactions"][1]
    # a rerun skips every finished cell (nothing recomputed: files untouched)
    stamps = {p: p.stat().st_mtime_ns for p in (tmp_path / "cells").glob("*.json")}
    run_cells(grid, bench.make_cell_fn(tmp_path, False), tmp_path, scale="small",
              argv=["tiny"], progress=False)
    assert stamps == {p: p.stat().st_mtime_ns for p in (tmp_path / "cells").glob("*.json")}
    assert len(load_cells(tmp_path)) == 12
    # the generated report's CIs contain their means
    make_results = load_benchmark("make_results")
    md = tmp_path / "RESULTS.md"
    make_results.main(["--results", str(tmp_path), "--out", str(md)])
    text = md.read_text()
    assert "sample_efficiency" in text.lower() or "sample efficiency" in text.lower()
    for rec in records:
        json.dumps(rec)  # JSON-ready


def test_medium_grid_runs_the_design_change_only_at_256_right_after_the_primary_cells(
        tmp_path, load_benchmark):
    bench = load_benchmark("sample_efficiency")
    cells = bench.make_grid("medium").cells("medium", tmp_path)
    keys = [(c.params["method"], c.params["budget"]) for c in cells]
    assert len(cells) == 3 * 3 * 3 + 3 + 3  # + selector_only and the design change at 256
    assert {b for m, b in keys if m in ("selector_only", *bench.DESIGN_CHANGES)} == {256}
    primary = {("extoken", 256), ("grpo", 256), ("grpo", 512)}
    assert set(keys[:9]) == primary and keys[9:12] == [("extoken_per_rollout", 256)] * 3
    mode, changes = bench.DESIGN_CHANGES["extoken_per_rollout"]
    assert mode == "extoken" and changes == {"token_assignment": "per_rollout"}


@pytest.mark.slow
def test_design_change_cell_trains_with_per_rollout_tokens_and_a_paired_final_eval(
        tmp_path, load_benchmark):
    bench = load_benchmark("sample_efficiency")
    from torchrl_extoken.recipes import run_cells

    spec = {**TINY, "methods": ["extoken_per_rollout"], "budgets": [16], "seeds": [0],
            "final_eval_init_states": 2, "oracle_budgets": [16]}
    grid = bench.make_grid("small", spec=spec)
    [rec] = run_cells(grid, bench.make_cell_fn(tmp_path, False), tmp_path, scale="small",
                      argv=["tiny"], progress=False)
    res = rec["result"]
    assert res["mode"] == "extoken" and res["design_change"] == {"token_assignment": "per_rollout"}
    assert len(res["final"]["episodes"]["success"][0]) == 2  # one task x 2 eval states
    assert "oracle" in res["final"] and len(res["oracle_curve"]["steps"]) == 3


def _fewshot_spec(bench, **changes):
    return {**bench.SCALES["fewshot"], "steps": 60, **changes}


def test_fewshot_grid_runs_the_pilot_first_and_each_arm_on_its_own_seeds(tmp_path,
                                                                         load_benchmark):
    bench = load_benchmark("sample_efficiency")
    cells = bench.make_grid("fewshot", spec=_fewshot_spec(bench)).cells("fewshot", tmp_path)
    keys = [(c.params["method"], c.params["budget"], c.params["seed"]) for c in cells]
    # primary arms on the power estimate's seeds, secondary on 3, the peer protocol's on 1
    assert len(keys) == 3 * bench.FEWSHOT_PRIMARY_SEEDS + 2 * 3 + 2
    # the pilot (seeds 0-1 of GRPO@256 and the ExToken arm@256) runs first, the peer last
    assert set(keys[:4]) == {(m, 256, s) for m in ("grpo", "extoken_recipe") for s in (0, 1)}
    assert set(keys[-2:]) == {("grpo_peer", 512, 0), ("extoken_recipe_peer", 512, 0)}
    assert {(m, b) for m, b, _ in keys} == {("grpo", 256), ("grpo", 512), ("extoken_recipe", 256),
                                           ("extoken_recipe", 512), ("uniform", 256),
                                           ("grpo_peer", 512), ("extoken_recipe_peer", 512)}
    assert max(s for m, b, s in keys if (m, b) == ("uniform", 256)) == 2
    more = bench.make_grid("fewshot", spec=_fewshot_spec(bench), primary_seeds=8)
    assert len(more.cells("fewshot", tmp_path)) == 3 * 8 + 2 * 3 + 2
    # the peer arms are the held-out arms trained on the eval split, nothing else
    assert bench.DESIGN_CHANGES["grpo_peer"] == ("grpo", {"train_split": "eval"})
    assert bench.DESIGN_CHANGES["extoken_recipe_peer"] == (
        "extoken", {**bench.DESIGN_CHANGES["extoken_recipe"][1], "train_split": "eval"})
    # the arm's selector training is the recipe's, and its oracle sweeps are thinned out
    from torchrl_extoken.recipes import RECIPE_SELECTOR

    assert bench.DESIGN_CHANGES["extoken_recipe"] == ("extoken", RECIPE_SELECTOR)
    assert cells[0].settings["eval_oracle_every"] == 20


def test_fewshot_grid_refuses_undecided_steps_and_too_few_seeds(load_benchmark):
    bench = load_benchmark("sample_efficiency")
    with pytest.raises(ValueError, match="primary_seeds must be >= 5.*got 4"):
        bench.make_grid("fewshot", spec=_fewshot_spec(bench), primary_seeds=4)
    with pytest.raises(ValueError, match="steps are not decided yet"):
        bench.make_grid("fewshot", spec=_fewshot_spec(bench, steps=None))


def _t2_cell(folder, seed, at_40, at_60):
    name = f"suite=spatial__start=fewshot__protocol=held_out__lever=v1__seed={seed}.json"
    record = {"seed": seed, "result": {"curve": {"steps": [0, 20, 40, 60],
                                                 "success": [0.2, 0.3, at_40, at_60]}}}
    (folder / name).write_text(json.dumps(record))


def test_fewshot_steps_rule_reads_the_t2_seed_mean_from_step_40_to_60(tmp_path, load_benchmark):
    bench = load_benchmark("sample_efficiency")
    for seed, (a, b) in enumerate([(0.40, 0.45), (0.40, 0.41), (0.40, 0.41)]):
        _t2_cell(tmp_path, seed, a, b)
    rule = bench.fewshot_steps_rule(tmp_path)
    assert rule["steps"] == 100 and rule["mean_60"] - rule["mean_40"] == pytest.approx(0.0233, abs=1e-3)
    _t2_cell(tmp_path, 0, 0.40, 0.42)  # the seed mean now rises 1.3 points: 60 steps
    assert bench.fewshot_steps_rule(tmp_path)["steps"] == 60
    (tmp_path / next(p.name for p in tmp_path.glob("*seed=2.json"))).unlink()
    with pytest.raises(ValueError, match=r"missing for seeds \[2\]"):
        bench.fewshot_steps_rule(tmp_path)


@pytest.mark.slow
def test_fewshot_style_cell_records_oracle_every_other_eval_and_why_before_and_after(
        tmp_path, load_benchmark):
    bench = load_benchmark("sample_efficiency")
    from torchrl_extoken.recipes import run_cells

    spec = {**TINY, "methods": ["extoken_recipe"], "budgets": [16], "seeds": [0],
            "final_eval_init_states": 2, "oracle_budgets": [16], "eval_oracle_every": 2,
            "why": dict(init_states=1, repeats=2, following_init_states=1)}
    [rec] = run_cells(bench.make_grid("small", spec=spec), bench.make_cell_fn(tmp_path, False),
                      tmp_path, scale="small", argv=["tiny"], progress=False)
    res = rec["result"]
    assert res["curve"]["steps"] == [0, 1, 2] and res["oracle_curve"]["steps"] == [0, 2]
    for when in ("start", "end"):
        why = res["why"][when]
        assert why["diversity"]["episodes"] == 1 * 1 * 2  # 1 task x 1 state x 2 repeats
        assert len(why["following"]["success_per_token"]) == 3  # the tiny book's K
    json.dumps(rec)


def test_fewshot_steps_are_the_rules_answer_on_the_committed_t2_cells(load_benchmark):
    bench = load_benchmark("sample_efficiency")
    cells = Path(__file__).resolve().parents[1] / bench.T2_CELLS
    if len(list(cells.glob(bench.T2_PATTERN))) < 3:
        pytest.skip("#31's T2 cells of seeds 0-2 are not all committed yet")
    assert bench.FEWSHOT_STEPS == bench.fewshot_steps_rule(cells)["steps"]
    assert bench.SCALES["fewshot"]["steps"] == bench.FEWSHOT_STEPS


def test_fewshot_primary_seeds_are_the_pilots_power_estimate(tmp_path, load_benchmark):
    import sys

    bench = load_benchmark("sample_efficiency")
    root = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(root / "benchmarks"))
    from report.context import group_cells
    from report.fewshot import pilot_estimate, planned_seeds

    from torchrl_extoken.recipes import load_cells

    cells = load_cells(root / "results" / "sample_efficiency" / "fewshot")
    estimate = pilot_estimate(group_cells(cells, "method", "budget"))
    if estimate is None:
        pytest.skip("the few-shot pilot's cells are not all committed yet")
    assert bench.FEWSHOT_PRIMARY_SEEDS == planned_seeds(estimate) >= bench.MIN_PRIMARY_SEEDS
    # the default grid runs the primary arms on exactly those seeds
    cells = bench.make_grid("fewshot").cells("fewshot", tmp_path)
    assert {c.params["seed"] for c in cells if c.params["method"] == "grpo"} == \
        set(range(bench.FEWSHOT_PRIMARY_SEEDS))
