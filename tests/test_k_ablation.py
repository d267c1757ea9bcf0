"""benchmarks/k_ablation.py end to end at a tiny scale."""

import pytest

pytestmark = pytest.mark.slow  # a benchmark cell: prepare_rl, warm-up and GRPO


def test_k_ablation_cells_hold_success_and_an_oracle_bound(tmp_path, load_benchmark):
    bench = load_benchmark("k_ablation")
    from torchrl_extoken.recipes import run_cells

    spec = dict(suite="spatial", tasks=[0], budget=8, steps=1, seeds=[0], Ks=[2, 3],
                eval_every=1, eval_init_states=2, demos_per_task=6, warmup_steps=5)
    records = run_cells(bench.make_grid("small", spec=spec), bench.make_cell_fn(tmp_path, False),
                        tmp_path, scale="small", argv=["tiny"], progress=False)
    assert [r["params"]["K"] for r in records] == [2, 3]
    for rec in records:
        res = rec["result"]
        assert res["effective_K"] == [rec["params"]["K"]]
        # the best fixed token per episode can only match or beat the selector's choice
        assert res["oracle_success"] >= res["final_success"] - 1e-9
        assert res["curve"]["steps"] == [0, 1]
        assert (tmp_path / "cells" / f"{rec['name']}.json").is_file()
