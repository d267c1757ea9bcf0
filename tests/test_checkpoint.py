"""Checkpoints: atomic, versioned save/load of modules, optimisers, RNG states, TokenBook."""

from __future__ import annotations

import os
import random

import numpy as np
import pytest
import torch
from torch import nn

import torchrl_extoken.utils as utils
from torchrl_extoken.checkpoint import (
    CHECKPOINT_VERSION,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from torchrl_extoken.envs import generate_demos
from torchrl_extoken.tokens import TokenBook, fit_tokens


def _trained(seed: int):
    torch.manual_seed(seed)
    net = nn.Sequential(nn.Linear(3, 4), nn.ReLU(), nn.Linear(4, 2))
    opt = torch.optim.AdamW(net.parameters(), lr=1e-2)
    for _ in range(3):
        opt.zero_grad()
        net(torch.randn(5, 3)).pow(2).mean().backward()
        opt.step()
    return net, opt


def test_round_trip_restores_modules_optimizers_rng_and_book(tmp_path):
    net, opt = _trained(0)
    book = fit_tokens(generate_demos("spatial", 4, tasks=[0], progress=False), K=2, seed=0)
    torch.manual_seed(7)
    np.random.seed(7)  # noqa: NPY002 (the legacy global generator is what is checkpointed)
    random.seed(7)
    path = save_checkpoint(tmp_path / "run" / "ckpt.pt", step=3, modules={"policy": net},
                           optimizers={"optimizer": opt}, token_book=book,
                           extra={"seed": 0, "history": [{"step": 0, "loss": 1.5}]})
    expected = (torch.rand(3), np.random.rand(3), [random.random() for _ in range(3)])  # noqa: NPY002
    assert os.listdir(path.parent) == ["ckpt.pt"], "no temp file is left behind"

    other, other_opt = _trained(1)
    ckpt = load_checkpoint(path, modules={"policy": other}, optimizers={"optimizer": other_opt})
    assert ckpt.step == 3 and ckpt.extra == {"seed": 0, "history": [{"step": 0, "loss": 1.5}]}
    assert ckpt.module_names == ["policy"] and ckpt.token_book == book
    for p, q in zip(net.state_dict().values(), other.state_dict().values()):
        assert torch.equal(p, q)
    assert other_opt.state_dict()["state"][0]["step"] == opt.state_dict()["state"][0]["step"]
    # the RNGs continue where they were when the checkpoint was written
    assert torch.equal(torch.rand(3), expected[0])
    assert np.array_equal(np.random.rand(3), expected[1])  # noqa: NPY002
    assert [random.random() for _ in range(3)] == expected[2]


def test_load_without_targets_restores_nothing(tmp_path):
    net, _ = _trained(0)
    path = save_checkpoint(tmp_path / "c.pt", step=1, modules={"policy": net})
    state = rng_state()
    fresh, _ = _trained(2)
    before = [p.clone() for p in fresh.parameters()]
    ckpt = load_checkpoint(path, restore_rng=False)
    assert all(torch.equal(a, b) for a, b in zip(before, fresh.parameters()))
    set_rng_state(state)
    ckpt.restore(modules={"policy": fresh}, rng=False)
    assert torch.equal(next(fresh.parameters()), next(net.parameters()))
    assert ckpt.token_book is None


def test_every_write_is_fsynced(tmp_path, monkeypatch):
    calls = []
    real = utils._fsync
    monkeypatch.setattr(utils, "_fsync", lambda p, flags=0: calls.append(p) or real(p, flags))
    save_checkpoint(tmp_path / "c.pt", step=0)
    book = fit_tokens(generate_demos("spatial", 4, tasks=[0], progress=False), K=2, seed=0)
    book.save(tmp_path / "book.pt")  # TokenBook.save goes through atomic_write too
    files = [p for p in calls if not os.path.isdir(p)]
    assert len(files) == 2 and len(calls) == 4, calls  # each file, then its folder
    assert TokenBook.load(tmp_path / "book.pt") == book


def test_clear_errors(tmp_path):
    net, opt = _trained(0)
    path = save_checkpoint(tmp_path / "c.pt", step=2, modules={"policy": net})
    with pytest.raises(FileNotFoundError, match="No checkpoint file at"):
        load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")
    torch.save({"format": 1, "step": 3, "policy": net.state_dict()}, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="old warm-up checkpoint, which cannot be resumed"):
        load_checkpoint(tmp_path / "old.pt")
    state = torch.load(path, weights_only=True)
    state["version"] = CHECKPOINT_VERSION + 1
    torch.save(state, tmp_path / "future.pt")
    with pytest.raises(ValueError, match=f"version {CHECKPOINT_VERSION + 1}; this library reads "
                                         f"version {CHECKPOINT_VERSION}"):
        load_checkpoint(tmp_path / "future.pt")
    with pytest.raises(ValueError, match=r"has no module 'selector'; it holds modules \['policy'\]"):
        load_checkpoint(path, modules={"selector": net})
    with pytest.raises(ValueError, match=r"has no optimizer 'optimizer'"):
        load_checkpoint(path, optimizers={"optimizer": opt})
    with pytest.raises(ValueError, match="module 'policy' .* does not fit the Linear given"):
        load_checkpoint(path, modules={"policy": nn.Linear(3, 2)})
    with pytest.raises(ValueError, match="step must be an integer >= 0, got -1"):
        save_checkpoint(tmp_path / "d.pt", step=-1)
