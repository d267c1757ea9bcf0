"""The flagship example runs end to end (tiny sizes) and writes its JSON and PNG."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # the examples as subprocesses, minutes each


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


def test_metaworld_example_runs_small(tmp_path):
    """The Meta-World example, tiny: every stage, every mode, its JSON, PNG and throughput."""
    import pytest

    pytest.importorskip("metaworld")
    out = tmp_path / "mw"
    cmd = [
        sys.executable, str(ROOT / "examples" / "metaworld_extoken.py"),
        "--tasks", "reach-v3,push-v3", "--demos-per-task", "3", "--max-steps", "100",
        "--num-tokens", "2", "--warmup-steps", "5", "--selector-warmup-steps", "3",
        "--rl-steps", "1", "--budget", "16", "--eval-init-states", "2",
        "--periodic-eval-init-states", "1", "--throughput-steps", "50", "--out", str(out),
        "--no-progress",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "## held-out success (2 eval seeds per task; 95% interval)" in proc.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["tasks"] == ["reach-v3", "push-v3"]
    assert set(summary["held_out"]) == {f"{m}: {s}, {k}" for m in ("grpo", "uniform", "extoken")
                                        for s in ("warm-up", "after RL")
                                        for k in ("greedy", "sampled")}
    assert summary["eval"]["extoken: after RL, greedy"]["token_source"] == "selector"
    assert summary["eval"]["grpo: warm-up, sampled"]["deterministic"] is False
    assert set(summary["gains"]) == {f"{m}, {k}" for m in ("grpo", "uniform", "extoken")
                                     for k in ("greedy", "sampled")}
    assert summary["throughput"]["bare_env_steps_per_s"] > 0
    assert set(summary["throughput"]["pipeline_env_steps_per_s"]) == {"grpo", "uniform", "extoken"}
    assert (out / "summary.png").stat().st_size > 0


def test_recap_example_runs_small(tmp_path):
    """The RECAP example, tiny: both modes, the three indicator settings, JSON and PNG."""
    out = tmp_path / "recap"
    cmd = [sys.executable, str(ROOT / "examples" / "recap_extoken.py"), "--tasks", "0",
           "--iterations", "1", "--budget", "16", "--sft-steps", "3", "--demos-per-task", "4",
           "--warmup-steps", "5", "--eval-init-states", "1", "--start", str(tmp_path / "start"),
           "--out", str(out), "--no-progress"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["modes"]) == {"recap", "recap_tokens"}
    for mode in summary["modes"].values():
        assert set(mode["eval"]) == {"I=1 (deployed)", "unconditioned", "I=0"}
        assert mode["curve"]["steps"] == [0, 1]
        lo, hi = mode["eval"]["I=1 (deployed)"]["ci"]
        assert 0.0 <= lo <= mode["eval"]["I=1 (deployed)"]["success"] <= hi <= 1.0
    assert "## recap_tokens: warm-up" in proc.stdout
    assert (out / "summary.png").stat().st_size > 0
