"""The RL starts committed under results/rl_start load, and stay small."""

from pathlib import Path

import pytest

from torchrl_extoken.checkpoint import load_checkpoint
from torchrl_extoken.recipes import make_actor
from torchrl_extoken.tokens import TokenBook

ROOT = Path(__file__).parents[1] / "results" / "rl_start"
#: the cap on one committed checkpoint file (a policy and its optimiser state)
MAX_BYTES = 5 * 2**20
COMMITTED = sorted(p for name in ("spatial", "spatial_fewshot", "spatial_seed1", "spatial_seed2")
                   for p in (ROOT / name).glob("**/*.pt"))


def test_the_recipe_start_is_committed():
    names = {p.relative_to(ROOT).as_posix() for p in COMMITTED}
    assert "spatial/token_book_K3.pt" in names
    assert "spatial/warmup_K3_12000/warmup_baseline.pt" in names


@pytest.mark.parametrize("path", COMMITTED, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_committed_start_files_are_capped_and_load(path):
    assert path.stat().st_size <= MAX_BYTES, f"{path} is over {MAX_BYTES} bytes"
    if path.name.startswith("token_book"):
        assert TokenBook.load(path).K == 3
        return
    use_token = "extoken" in path.name
    actor = make_actor(3, use_token=use_token, instruction="task_id", num_tasks=10)
    ckpt = load_checkpoint(path, modules={"policy": actor})  # weights_only: no code runs
    assert ckpt.step > 0
