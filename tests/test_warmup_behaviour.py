"""After a short warm-up, different exploration tokens give measurably different behaviour.

Real components end to end: scripted-expert demos of one spatial task, task-frame tokens
from ``fit_tokens`` (K=3), the ``warmup_subset``, token-conditioned SFT, then rollouts in
the batched env on eval init states (never seen in training). Behaviour is compared on
end-effector paths in the task frame, resampled in time:

* between tokens (token k vs k', same init state) must exceed within a token (two
  sampled episodes with the same token: the policy's own noise);
* a control warmed up on the same demos with *shuffled* token labels (the tokens then
  mean nothing) must show a much weaker effect;
* rollouts of token k should look like cluster k to the token book itself.

Measured on this machine (seed 0; seed 1 in brackets): ratio 2.93 [3.41], shuffled control
1.39 [1.14], rollouts assigned to their own token 0.63 [0.92] (chance 1/3). The margins
below leave room for floating-point drift across machines. About 40 s on one core.
The book uses the encoder's time resampling, with which these numbers were measured
(with the arc-length default, seed 0 gives ratio 2.18 against a shuffled control of
1.51: the subset, hence the warm-up, differs).
"""

from __future__ import annotations

import pytest
import torch

from torchrl_extoken.envs import generate_demos
from torchrl_extoken.evaluation import evaluate_tokens, token_distinctness
from torchrl_extoken.modules import ExTokenActor
from torchrl_extoken.tokens import StatePathEncoder, fit_tokens, warmup_subset
from torchrl_extoken.training import chunk_dataset, warmup

K, H, SEED = 3, 8, 0
EVAL = dict(tasks=[0], split="eval", n_init_states=8, progress=False)




def _warm(ds, tokens, subset) -> ExTokenActor:
    data = chunk_dataset(ds, H, tokens=tokens, demo_indices=subset["demo_index"])
    actor = ExTokenActor(num_tokens=K, chunk_size=H, instruction="none", d_model=32, seed=SEED)
    warmup(actor, data, steps=800, batch_size=64, lr=2e-3, seed=SEED, progress=False)
    return actor


@pytest.mark.slow
def test_tokens_change_behaviour_after_warmup():
    # task 0 (red_cube_to_plate) has three expert modes: around the wall left, right, over
    ds = generate_demos("spatial", demos_per_task=24, seed=SEED, tasks=[0], progress=False)
    encoder = StatePathEncoder(resample="time")
    book = fit_tokens(ds, encoder, K=K, seed=SEED)
    subset = warmup_subset(book, 4)
    assert subset["exploration_token"].tolist() == [0] * 4 + [1] * 4 + [2] * 4

    labels = torch.full((len(ds),), -1)
    labels[book.demo_index] = book.labels
    actor = _warm(ds, labels, subset)
    d = token_distinctness(actor, "spatial", K, seed=SEED, **EVAL)
    assert d.ratio > 2.0, d.to_dict()
    assert d.between - d.within > 0.05, d.to_dict()  # metres
    assert d.deterministic_between > 1.5 * d.within, d.to_dict()

    # control: the same demos and SFT, token labels shuffled across the subset
    shuffled = labels.clone()
    ids = subset["demo_index"]
    perm = torch.randperm(len(ids), generator=torch.Generator().manual_seed(SEED))
    shuffled[ids] = labels[ids][perm]
    control = token_distinctness(_warm(ds, shuffled, subset), "spatial", K, seed=SEED, **EVAL)
    assert d.ratio > 1.5 * control.ratio, (d.to_dict(), control.to_dict())

    # rollouts with token k look like cluster k to the book (chance: 1/K)
    sweep = evaluate_tokens(actor, "spatial", K, record_paths=True, **EVAL)
    hits = []
    for k, result in enumerate(sweep.results):
        traj = result.trajectories()
        hits.append((book.assign(encoder(traj), traj["task_id"]) == k).float().mean())
    assert torch.stack(hits).mean() > 0.45, hits
