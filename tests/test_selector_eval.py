"""benchmarks/selector_eval.py end to end at a tiny scale."""

import json

import pytest

pytestmark = pytest.mark.slow  # the benchmark end to end: demos, warm-ups, evaluations


def test_selector_eval_tiny(tmp_path, load_benchmark):
    bench = load_benchmark("selector_eval")
    payload = bench.main(["--tasks", "0", "--K", "2", "--warmup-steps", "5",
                          "--demos-per-task", "6", "--eval-init-states", "2",
                          "--out", str(tmp_path)])
    s = payload["success"]
    # the best fixed token per episode bounds every fixed-token policy from above
    assert s["oracle"] >= max(s["selector"], s["argmax-mode"]) - 1e-9
    assert len(payload["selector_tokens"]) == 1 and len(payload["selector_tokens"][0]) == 2
    assert json.loads((tmp_path / "selector_eval.json").read_text())["K"] == 2
    assert (tmp_path / "selector_eval.md").is_file()
