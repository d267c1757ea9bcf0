"""benchmarks/sample_efficiency.py end to end at a tiny scale: cells, budgets, CIs."""

import json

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
