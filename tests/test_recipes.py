"""The recipe layer: env factory (one process and ParallelEnv), warm-up factory, reporting."""

from __future__ import annotations

import json

import pytest
import torch
from torchrl.envs import ParallelEnv

from torchrl_extoken.recipes import (
    WORKER_GROUP_OFFSET,
    make_actor,
    make_book,
    make_demos,
    make_env,
    make_warmup,
    prepare_rl,
    source_fingerprint,
    versions,
    write_results,
)
from torchrl_extoken.tokens import cluster_modes, fallback_relabels
from torchrl_extoken.transforms import ExplorationTokenTransform
from torchrl_extoken.validation import policy_interface


def test_make_env_one_process_groups_share_a_token():
    env = make_env("spatial", 4, group_repeats=2, chunk_size=8, tokens="uniform", num_tokens=6,
                   instruction_key=None, seed=0)
    td = env.reset()
    assert env.action_spec.shape == (4, 8, 4) and "language_instruction" not in td.keys()
    tok = td["exploration_token"].squeeze(-1)
    assert tok[0] == tok[1] and tok[2] == tok[3]
    assert torch.equal(td["group_id"][0], td["group_id"][1])
    td = env.rollout(2, policy=make_actor(6, instruction="none", chunk_size=8, seed=0),
                     auto_reset=False, tensordict=td)
    assert (td["exploration_token"] == td["exploration_token"][:, :1]).all()
    # a configured transform goes in as is; no chunking leaves one action per step
    fixed = ExplorationTokenTransform(6, source="fixed", fixed_token=4)
    env = make_env("spatial", 2, tokens=fixed, seed=0)
    assert env.action_spec.shape == (2, 4)
    assert (env.reset()["exploration_token"] == 4).all()


def test_make_env_errors():
    with pytest.raises(ValueError, match="needs num_tokens"):
        make_env("spatial", 2, tokens="uniform")
    with pytest.raises(ValueError, match="Unknown tokens 'gaussian'"):
        make_env("spatial", 2, tokens="gaussian", num_tokens=3)
    with pytest.raises(TypeError, match="tokens must be None, 'uniform' or a Transform, got int"):
        make_env("spatial", 2, tokens=3)
    with pytest.raises(ValueError, match="num_envs=3 must be a multiple of num_workers=2"):
        make_env("spatial", 3, num_workers=2)
    with pytest.raises(ValueError, match="num_workers must be an integer >= 0, got -1"):
        make_env("spatial", 2, num_workers=-1)


@pytest.mark.slow  # starts two worker processes
def test_make_env_parallel_workers_get_disjoint_groups():
    env = make_env("spatial", 4, num_workers=2, group_repeats=2, chunk_size=8, tokens="uniform",
                   num_tokens=6, instruction_key=None, seed=0)
    try:
        assert isinstance(env.base_env, ParallelEnv) and env.batch_size == (2, 2)
        td = env.reset()
        groups = td["group_id"].reshape(2, 2)
        assert (groups[:, 0] == groups[:, 1]).all(), "a group lives inside one worker"
        # worker w's ids sit in [w, w + 1) * WORKER_GROUP_OFFSET, whatever its seed
        assert (groups // WORKER_GROUP_OFFSET == torch.tensor([[0], [1]])).all()
        tok = td["exploration_token"].reshape(2, 2)
        assert (tok[:, 0] == tok[:, 1]).all()
        assert env.action_spec.shape == (2, 2, 8, 4)
        td = env.step(td.set("action", torch.zeros(2, 2, 8, 4)))
        assert td["next", "observation", "state"].shape == (2, 2, 31)
    finally:
        env.close()


def test_make_warmup_trains_both_policies_on_the_same_samples():
    demos = make_demos("spatial", 6, tasks=[0, 1], progress=False)
    book = make_book(demos, K=2, seed=0)
    run = make_warmup(demos, book, chunk_size=4, per_cluster=1, steps=3, batch_size=16,
                      instruction="task_id", progress=False)
    tok, base = run.policies["extoken"], run.policies["baseline"]
    assert policy_interface(tok).use_token and not policy_interface(base).use_token
    assert policy_interface(tok).task_table_size == 10  # the spatial suite's tasks
    assert run.subset.batch_size == (4,) and "exploration_token" in run.data.keys()
    assert set(run.seconds) == {"sft_extoken", "sft_baseline"}
    only = make_warmup(demos, book, chunk_size=4, per_cluster=1, steps=1, baseline=False,
                       progress=False)
    assert list(only.policies) == ["extoken"]


def test_make_warmup_early_stopping_and_net_kwargs():
    demos = make_demos("spatial", 10, tasks=[0], progress=False)
    book = make_book(demos, K=2, seed=0)
    for used in ("subset", "all"):
        run = make_warmup(demos, book, chunk_size=4, per_cluster=1, steps=6, batch_size=16,
                          demos_used=used, early_stopping=1, val_every=2, baseline=False,
                          net_kwargs={"token_input": "queries"}, progress=False)
        res = run.results["extoken"]
        assert res.val_history and res.best_step is not None
        assert run.policies["extoken"].net.token_input == "queries"
        trained = set(run.data["demo_index"].tolist())
        if used == "all":  # every tenth demo is held out
            assert 9 not in trained and trained <= set(range(10))
        else:
            assert trained == set(run.subset["demo_index"].tolist())


def test_reporting(tmp_path):
    assert {"python", "torch", "torchrl", "mujoco", "numpy"} <= set(versions())
    assert source_fingerprint() != source_fingerprint("envs")
    with pytest.raises(ValueError, match="no subpackage 'nope'"):
        source_fingerprint("nope")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure()
    paths = write_results(tmp_path / "r", "bench", {"t": torch.arange(3)}, table="| a |\n",
                          figure=fig)
    plt.close(fig)
    assert json.loads(paths["json"].read_text()) == {"t": [0, 1, 2]}
    assert paths["md"].read_text() == "| a |\n" and paths["png"].stat().st_size > 0
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == ["bench.json", "bench.md",
                                                                   "bench.png"]


def test_fallback_relabels_label_blocked_tokens_with_the_states_own_demos():
    """Every token whose mode no demo shows from an init state gets that state's demos."""
    demos = make_demos("spatial", 24, tasks=[0], modes="all", progress=False)
    book = make_book(demos, K=3, seed=0)
    meaning = cluster_modes(book, demos)[0]
    extra = fallback_relabels(book, demos)
    td = demos.td
    init, mode = td["init_id"].reshape(-1), td["mode"].reshape(-1)
    expected = set()
    for i in init.unique().tolist():
        here = torch.nonzero(init == i).flatten().tolist()
        shown = set(mode[here].tolist())
        expected |= {(d, k) for d in here for k in range(3) if int(meaning[k]) not in shown}
    got = set(zip(extra["demo_index"].tolist(), extra["exploration_token"].tolist()))
    assert got == expected and len(got) > 0
    # one sampled mode per state cannot tell a blocked mode from an undrawn one
    with pytest.raises(ValueError, match="modes='all'; got demos with modes='sample'"):
        fallback_relabels(book, make_demos("spatial", 4, tasks=[0], progress=False))

    run = make_warmup(demos, book, chunk_size=4, demos_used="all", steps=2, batch_size=16,
                      blocked_tokens="fallback", progress=False)
    plain = make_warmup(demos, book, chunk_size=4, demos_used="all", steps=1,
                        baseline=False, progress=False)
    n_extra = int(sum(int(td["length"][d]) for d, _ in got))
    assert run.data.batch_size[0] == plain.data.batch_size[0] + n_extra
    # the copies carry the blocked token; the originals keep their cluster's token
    copies = run.data[plain.data.batch_size[0]:]
    pairs = set(zip(copies["demo_index"].tolist(), copies["exploration_token"].reshape(-1).tolist()))
    assert pairs == got
    with pytest.raises(ValueError, match="blocked_tokens"):
        make_warmup(demos, book, steps=1, blocked_tokens="all", progress=False)


def test_prepare_rl_cache_refuses_other_demo_settings(tmp_path):
    tiny = dict(tasks=[0], demos_per_task=6, warmup_steps=2, selector_warmup_steps=2, K=2,
                progress=False)
    start = prepare_rl("spatial", path=tmp_path / "a", **tiny)
    assert json.loads((tmp_path / "a" / "prepare_rl.json").read_text())["demo_modes"] == "sample"
    with pytest.raises(ValueError, match=r"demo_modes: 'sample' \(cache\) vs 'all'"):
        prepare_rl("spatial", path=tmp_path / "a", demo_modes="all", **tiny)
    again = prepare_rl("spatial", path=tmp_path / "a", **tiny)
    assert again.book.labels.tolist() == start.book.labels.tolist()
    fallback = prepare_rl("spatial", path=tmp_path / "b", demo_modes="all",
                          blocked_tokens="fallback", **tiny)
    assert fallback.demos.meta["modes"] == "all"
    plain = fallback.warmup.data.batch_size[0]
    n_demo_steps = int(fallback.demos.td["length"][fallback.demos.td["success"]].sum())
    assert plain > n_demo_steps  # the relabelled copies come on top of every demo step


def test_grid_main_parses_runs_and_resumes_the_cells(tmp_path):
    from torchrl_extoken.recipes.cells import Grid, grid_main

    calls = []

    def make_cell_fn(out, progress):
        assert out == tmp_path and progress == "lines"
        return lambda cell: calls.append(cell.name) or {"x": cell.seed * 2}

    def add_arguments(parser):
        parser.add_argument("--seeds", type=int, default=2)

    def make_grid(args):
        return Grid("demo", {"seed": list(range(args.seeds))})

    argv = ["--out", str(tmp_path), "--no-progress", "--seeds", "3"]
    records = grid_main("demo", make_grid, make_cell_fn, argv, add_arguments=add_arguments,
                        threads=None)
    assert [r["result"]["x"] for r in records] == [0, 2, 4]
    assert calls == ["seed=0", "seed=1", "seed=2"]
    assert records[0]["provenance"]["command"].endswith(" ".join(argv))
    # a rerun skips the finished cells; a shard runs only its own
    again = grid_main("demo", make_grid, make_cell_fn, argv + ["--shard", "1/2"],
                      add_arguments=add_arguments, threads=None)
    assert calls == ["seed=0", "seed=1", "seed=2"] and len(again) == 3
    # before_cells may answer instead of the cells, or stop with a usage error
    assert grid_main("demo", make_grid, make_cell_fn, argv, add_arguments=add_arguments,
                     before_cells=lambda args, parser: {"prepared": args.seeds},
                     threads=None) == {"prepared": 3}
    with pytest.raises(SystemExit):
        grid_main("demo", make_grid, make_cell_fn, argv, add_arguments=add_arguments,
                  before_cells=lambda args, parser: parser.error("no"), threads=None)
    with pytest.raises(SystemExit):
        grid_main("demo", make_grid, make_cell_fn, ["--scale", "huge"], threads=None)
