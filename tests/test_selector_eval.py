"""benchmarks/selector_eval.py end to end at a tiny scale."""

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_selector_eval_tiny(tmp_path):
    spec = importlib.util.spec_from_file_location("selector_eval",
                                                  ROOT / "benchmarks" / "selector_eval.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    payload = bench.main(["--tasks", "0", "--K", "2", "--warmup-steps", "5",
                          "--demos-per-task", "6", "--eval-init-states", "2",
                          "--out", str(tmp_path)])
    s = payload["success"]
    # the best fixed token per episode bounds every fixed-token policy from above
    assert s["oracle"] >= max(s["selector"], s["argmax-mode"]) - 1e-9
    assert len(payload["selector_tokens"]) == 1 and len(payload["selector_tokens"][0]) == 2
    assert json.loads((tmp_path / "selector_eval.json").read_text())["K"] == 2
    assert (tmp_path / "selector_eval.md").is_file()
