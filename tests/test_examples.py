"""The flagship example runs end to end (tiny sizes) and writes its JSON and PNG."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_flagship_example_runs_small(tmp_path):
    out = tmp_path / "run"
    cmd = [
        sys.executable, str(ROOT / "examples" / "libero_like_grpo.py"),
        "--demos-per-task", "4", "--warmup-steps", "10", "--eval-init-states", "1",
        "--rl-steps", "1", "--budget", "16", "--selector-warmup-steps", "5", "--out", str(out),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "## greedy success on 1 eval init states per task" in proc.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["eval"]) == {f"{m}: {s}" for m in ("grpo", "uniform", "extoken")
                                    for s in ("warm-up", "after RL")}
    assert set(summary["grpo"]) == {"grpo", "uniform", "extoken"}
    # extoken evaluates with the selector's argmax token, one per (task, eval init state)
    assert summary["eval"]["extoken: after RL"]["token_source"] == "selector"
    assert len(summary["selector_tokens"]["after RL"]) == 10
    assert summary["selector_warmup"]["chance"] > 0
    assert len(summary["grpo"]["uniform"]["history"]) == 1
    assert (out / "grpo_uniform" / "checkpoint.pt").is_file()
    assert 0.0 <= summary["expert_success"] <= 1.0
    assert (out / "summary.png").stat().st_size > 0
    assert (out / "token_book.pt").is_file() and (out / "demos" / "meta.json").is_file()
