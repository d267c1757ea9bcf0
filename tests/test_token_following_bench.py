"""benchmarks/token_following.py end to end at a tiny scale, and its merge."""

import json
import math

import pytest

pytestmark = pytest.mark.slow  # the benchmark end to end: demos, warm-ups, evaluations


def test_token_following_tiny_and_merge(tmp_path, load_benchmark):
    bench = load_benchmark("token_following")
    common = ["--tasks", "0", "--K", "2", "--sft-steps", "5", "--selector-steps", "5",
              "--demos-per-task", "6", "--eval-init-states", "3", "--distinct-init-states", "1",
              "--out", str(tmp_path)]
    payload = bench.main(["--suites", "spatial", "--variants", "before", "recipe",
                          "--name", "part", *common])
    rows = payload["suites"]["spatial"]
    assert set(rows) == {"before", "recipe"}
    for r in rows.values():
        assert r["config"]["steps"] == 5 and r["sft"]["steps_done"] == 5
        assert 0.0 <= r["success_selector"] <= 1.0
        # no token beats the best token of each episode
        assert r["success_oracle"] >= max(r["success_selector"], r["success_uniform"]) - 1e-9
        assert 0.0 <= r["uniform_pick_feasible"] <= 1.0
        # greedy actions on fixed init states: the selector's episodes replay the sweep
        assert r["selector_matches_sweep"] == 1.0
        gap = r["selector_minus_baseline"]
        assert gap["n_episodes"] == 3 and gap["lo"] <= gap["mean"] <= gap["hi"]
        assert math.isclose(gap["mean"], r["success_selector"] - r["success_baseline"],
                            abs_tol=1e-6)
        # uniform success is the feasibility-weighted mix of feasible and blocked tokens
        p = r["uniform_pick_feasible"]
        mix = sum(w * v for w, v in ((p, r["success_feasible"]), (1 - p, r["success_blocked"]))
                  if v is not None)
        assert math.isclose(mix, r["success_uniform"], abs_tol=1e-6)
        # the breakdown partitions the baseline's episodes by layout kind and mode
        mb = r["mode_breakdown"]
        n_single, n_multi = mb["single_mode"]["n_states"], mb["multi_mode"]["n_states"]
        assert n_single + n_multi == 3
        base = sum(mb[f"{k}_mode"]["baseline"] * mb[f"{k}_mode"]["n_states"]
                   for k in ("single", "multi") if mb[f"{k}_mode"]["n_states"])
        assert math.isclose(base / 3, r["success_baseline"], abs_tol=1e-6)
        if n_multi:
            shares = sum(m["baseline_share"] for m in mb["per_mode"].values())
            assert math.isclose(shares, 1.0, abs_tol=1e-6)
    table = (tmp_path / "part.md").read_text()
    assert "success selector" in table and "| spatial | recipe |" in table

    merged = bench.main(["--merge", "part", "--name", "merged", "--before", "before",
                         "--after", "recipe", "--out", str(tmp_path)])
    ba = merged["before_after"]["suites"]["spatial"]
    assert ba["success_selector"]["after"] == rows["recipe"]["success_selector"]
    on_disk = json.loads((tmp_path / "merged.json").read_text())
    assert on_disk["merged_from"] == ["part.json"]
    assert "### Before (`before`) / after (`recipe`)" in (tmp_path / "merged.md").read_text()
    assert "Where success is won or lost" in (tmp_path / "merged.md").read_text()
    # one variant across runs: no before / after table
    same = bench.main(["--merge", "part", "--name", "one", "--before", "recipe",
                       "--after", "recipe", "--out", str(tmp_path)])
    assert "before_after" not in same and "### Before" not in (tmp_path / "one.md").read_text()
