"""benchmarks/recap.py end to end at a tiny scale: the three methods, equal episodes, report."""

import json

import pytest

pytestmark = pytest.mark.slow  # benchmark cells: prepare_rl, warm-up, RECAP and GRPO


TINY = dict(suite="spatial", tasks=[0], budget=8, iterations=2, seeds=[0], eval_every=1,
            eval_init_states=1, final_eval_init_states=2, demos_per_task=4, warmup_steps=5,
            K=2, recap={"sft_steps": 4, "value_steps": 4, "sft_batch_size": 32})


def test_recap_cells_spend_equal_episodes_and_render(tmp_path, load_benchmark):
    bench = load_benchmark("recap")
    from torchrl_extoken.recipes import run_cells

    grid = bench.make_grid("small", spec=TINY)
    records = run_cells(grid, bench.make_cell_fn(tmp_path, False), tmp_path, scale="small",
                        argv=["tiny"], progress=False)
    by = {r["params"]["method"]: r["result"] for r in records}
    assert sorted(by) == ["grpo", "recap", "recap_tokens"]
    for res in by.values():
        assert res["curve"]["steps"] == [0, 1, 2]
        x = res["curve"]["interactions"]
        # 2 x 8 whole episodes of at most 110 env steps, whichever the method
        assert 2 * 8 <= x[-1] <= 2 * 8 * 110 and res["episodes"] == 16
        assert len(res["final"]["episodes"]["success"][0]) == 2  # the paired final eval
    assert by["recap_tokens"]["recap_settings"]["sft_steps"] == 4
    assert "tokens" in by["recap_tokens"]["final"]  # evaluated with the selector's argmax
    assert by["recap"]["recap_history"]["data/rows"][1] > by["recap"]["recap_history"]["data/rows"][0]
    make_results = load_benchmark("make_results")
    md = tmp_path / "RESULTS.md"
    make_results.main(["--results", str(tmp_path), "--out", str(md)])
    text = md.read_text()
    assert "RECAP against GRPO at equal interactions" in text
    assert "`recap_tokens` - `grpo`" in text and "pending" in text  # one seed of three
    assert (tmp_path / "plots" / "recap.png").is_file()
    for rec in records:
        json.dumps(rec)
