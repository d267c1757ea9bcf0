"""The drop-in snippet (ExToken on TorchRL's TinyVLA / ToyVLAEnv GRPO) runs end to end."""

import importlib.util
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def _example():
    spec = importlib.util.spec_from_file_location(
        "add_extoken_to_grpo", ROOT / "examples" / "add_extoken_to_grpo.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_add_extoken_to_grpo_runs_small(capsys):
    out = _example().main(["--steps", "2", "--groups", "2", "--group-size", "2",
                           "--demos", "12", "--sft-steps", "5", "--selector-every", "2"])
    printed = capsys.readouterr().out
    assert "pairwise agreement of clusters with the oracle's styles" in printed
    history = out["history"]
    assert [h["step"] for h in history] == [0, 1]
    assert all(0.0 <= h["success"] <= 1.0 and h["decisions"] > 0 for h in history)
    # the selector ran once, on one record per group of both steps (2 x 2 groups)
    assert history[0]["selector"] is None
    assert history[1]["selector"]["num_records"] == 4
    assert out["book"].K == 3 and out["selector"].num_tokens == 3
    # their policy reads the state with the token appended (TokenInState)
    assert ("observation", "state_and_token") in out["policy"].in_keys
    assert all(torch.isfinite(p).all() for p in out["selector"].parameters())
