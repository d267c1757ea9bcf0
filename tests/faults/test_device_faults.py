"""``device=`` on every config and entry point that takes it, given bad values.

The entry points: ``GRPOConfig``, ``RecapConfig``, ``prepare_rl``, ``make_warmup``,
``warmup`` and ``SelectorTrainer``. Each gets the same table: a GPU that is not there, a
name that is no device, and values that are not names at all (an int, which torch would
read as a CUDA index, a bool, a float, None, a list). Each must raise a ``ValueError``
naming ``device=<value>`` and what is allowed, before any work starts (``prepare_rl``
before its demos are made).
"""

from __future__ import annotations

import functools

import pytest
import torch
from fault_battery import NAN, Fault, expect_fault

from torchrl_extoken.envs.user_demos import StateLayout, demos_from_trajectories
from torchrl_extoken.modules import ExTokenActor, TokenSelector
from torchrl_extoken.recipes import make_book, make_warmup, prepare_rl
from torchrl_extoken.training import (
    GRPOConfig,
    RecapConfig,
    SelectorTrainer,
    chunk_dataset,
    warmup,
)

ALLOWED = "'cpu', 'cuda', 'cuda:N', 'auto'"
NO_GPU = pytest.mark.skipif(torch.cuda.is_available(),
                            reason="checks the error of a machine with no GPU (one is here)")


def _case(tag, value, *names, marks=()):
    case = Fault(f"device-{tag}", value, (f"device={value!r}", *names))
    return pytest.param(case, id=case.id, marks=marks)


DEVICE_CASES = [
    _case("cuda-no-gpu", "cuda", "no CUDA GPU", "device='cpu'", marks=NO_GPU),
    _case("cuda0-no-gpu", "cuda:0", "no CUDA GPU", marks=NO_GPU),
    _case("cuda-index-absent", "cuda:99", "CUDA GPU"),
    _case("tpu", "tpu", ALLOWED), _case("gpu", "gpu", ALLOWED), _case("mps", "mps", ALLOWED),
    _case("meta", "meta", ALLOWED), _case("upper-case", "CPU", ALLOWED),
    _case("empty", "", ALLOWED), _case("bad-index", "cuda:x", ALLOWED),
    _case("negative-index", "cuda:-1", ALLOWED), _case("spaces", " cpu", ALLOWED),
    _case("int", 0, ALLOWED), _case("negative-int", -1, ALLOWED),
    _case("bool", True, ALLOWED), _case("float", 1.5, ALLOWED), _case("nan", NAN, ALLOWED),
    _case("none", None, ALLOWED), _case("list", ["cpu"], ALLOWED),
]

LAYOUT = StateLayout(ee=slice(0, 3), gripper=slice(3, 4), objects=[slice(4, 7)])


@functools.cache
def _demos():
    g = torch.Generator().manual_seed(0)
    trajs = [{"observation": torch.rand(9, 7, generator=g), "action": torch.rand(8, 4, generator=g),
              "task_id": 0, "init_id": i, "success": True} for i in range(4)]
    return demos_from_trajectories(trajs, LAYOUT, task_names=["push"])


def _actor():
    return ExTokenActor(num_tokens=0, chunk_size=4, d_model=8, num_layers=1, num_heads=1,
                        instruction="none")


#: each entry point, called with ``device`` and tiny inputs otherwise
ENTRIES = {
    "GRPOConfig": lambda device: GRPOConfig(collector="single", device=device).validate(),
    "RecapConfig": lambda device: RecapConfig(collector="single", device=device).validate(),
    "prepare_rl": lambda device: prepare_rl("spatial", tasks=[0], demos_per_task=2, K=2,
                                            warmup_steps=1, selector_warmup_steps=1,
                                            progress=False, device=device),
    "make_warmup": lambda device: make_warmup(_demos(), make_book(_demos(), K=2, seed=0),
                                              steps=1, chunk_size=4, progress=False,
                                              device=device),
    "warmup": lambda device: warmup(_actor(), chunk_dataset(_demos(), chunk_size=4), steps=1,
                                    progress=False, device=device),
    "SelectorTrainer": lambda device: SelectorTrainer(
        TokenSelector(num_tokens=2, instruction="task_id", num_tasks=1, seed=0),
        num_tasks=1, device=device),
}


@pytest.mark.parametrize("case", DEVICE_CASES)
@pytest.mark.parametrize("entry", sorted(ENTRIES))
def test_device_faults(entry, case):
    expect_fault(f"device ({entry})", case, lambda: ENTRIES[entry](case.value))


@pytest.mark.parametrize("entry", ["GRPOConfig", "RecapConfig", "SelectorTrainer"])
@pytest.mark.parametrize("device", ["cpu", torch.device("cpu"), "auto"], ids=str)
def test_valid_devices_still_pass(entry, device):
    ENTRIES[entry](device)
