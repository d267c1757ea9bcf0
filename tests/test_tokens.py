"""Exploration tokens: state encoder, K-means TokenBook, warm-up subsets, quality, CLI.

Real demos from the embedded suite (small: 12 per task), no mocks of our components.
Custom inputs (NaN, constant, duplicate embeddings) go through PrecomputedEncoder, the
public encoder for embeddings computed elsewhere.
"""

from __future__ import annotations

import json
import math
import os
import warnings

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_extoken.envs import generate_demos
from torchrl_extoken.tokens import (
    ALL_TASKS,
    FORMAT_VERSION,
    NotFittedError,
    PrecomputedEncoder,
    StatePathEncoder,
    TaskNormalizer,
    TokenBook,
    TokenWarning,
    arc_length_times,
    check_encoder_type,
    cluster_quality,
    default_warmup_per_cluster,
    fit_tokens,
    format_quality_table,
    last_valid_index,
    plot_embeddings,
    purity_score,
    resample,
    resample_at,
    rotate_to_task_frame,
    to_task_frame,
    warmup_subset,
)
from torchrl_extoken.tokens.__main__ import main, run
from torchrl_extoken.tokens.fitting import _compact

torch.set_num_threads(1)


# -- fixtures -----------------------------------------------------------------------------
@pytest.fixture(scope="session")
def spatial():
    """The first 6 route tasks x 12 demos (modes left / right / over)."""
    return generate_demos("spatial", demos_per_task=12, seed=0, progress=False,
                          tasks=list(range(6)))


@pytest.fixture(scope="session")
def which():
    """object suite: a push_pick task (0) and a 'which cube' task (4), 12 demos each."""
    return generate_demos("object", demos_per_task=12, seed=0, tasks=[0, 4], progress=False)


@pytest.fixture(scope="session")
def book3(spatial):
    return fit_tokens(spatial, StatePathEncoder(), K=3, seed=0)


def _td(spatial, n=None):
    """A materialised (in-memory) copy of the demo TensorDict."""
    td = spatial.td if n is None else spatial.td[:n]
    return td.clone() if not hasattr(td, "to_tensordict") else td.to_tensordict()


def _precomputed(emb: torch.Tensor, task_ids: torch.Tensor, modes=None) -> TensorDict:
    n = emb.shape[0]
    data = {"embedding": emb, "task_id": task_ids.long()}
    if modes is not None:
        data["mode"] = torch.as_tensor(modes).long()
    return TensorDict(data, batch_size=[n])


# -- paths ----------------------------------------------------------------------------------
def test_last_valid_index_and_empty_row():
    mask = torch.tensor([[True, True, True], [True, False, False]])
    assert last_valid_index(mask).tolist() == [2, 0]
    with pytest.raises(ValueError, match=r"Trajectories \[1\] have no valid step"):
        last_valid_index(torch.tensor([[True, False], [False, False]]))
    with pytest.raises(ValueError, match="Expected a \\[N, T\\] mask"):
        last_valid_index(torch.ones(3, dtype=torch.bool))


def test_resample_interpolates_and_ignores_padding():
    x = torch.tensor([[0.0, 1.0, 2.0, 3.0, 4.0, 99.0, 99.0]])[..., None]
    out = resample(x, torch.tensor([4]), 9)
    assert torch.allclose(out.flatten(), torch.linspace(0, 4, 9, dtype=torch.float64))
    with pytest.raises(ValueError, match="num_points must be >= 2, got 1"):
        resample(x, torch.tensor([4]), 1)


def test_task_frame_rotation_and_goal_on_x_axis(spatial):
    v = torch.tensor([[1.0, 0.0, 0.3]])
    out = rotate_to_task_frame(v, torch.tensor([math.pi / 2]))
    assert torch.allclose(out, torch.tensor([[0.0, -1.0, 0.3]], dtype=torch.float64), atol=1e-6)
    # route tasks carry the object from the frame origin to the goal: in the task frame
    # the object ends on the +x axis
    td = spatial.td
    last = td["length"]
    rows = torch.arange(len(spatial))
    for t in range(6):
        sel = rows[(td["task_id"] == t) & td["success"]]
        k = {0: 0, 1: 1, 2: 2, 3: 3, 4: 0, 5: 0}[t]  # the carried object of each task
        end = td["steps", "object_pos"][sel, last[sel], k]
        local = to_task_frame(end[:, None], td["frame_origin"][sel], td["frame_yaw"][sel])[:, 0]
        assert (local[:, 0] > 0.25).all()
        assert local[:, 1].abs().max() < 0.03


# -- TaskNormalizer -------------------------------------------------------------------------
def test_normalizer_per_task_scale_groups_and_pca():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(20, 4, generator=g, dtype=torch.float64) * 10
    b = torch.randn(20, 4, generator=g, dtype=torch.float64) * 0.1 + 5
    x, tasks = torch.cat([a, b]), torch.tensor([0] * 20 + [1] * 20)
    x[:, 3] = 7.0  # a constant group: stays at zero, no NaN
    norm = TaskNormalizer(groups=[0, 0, 0, 1]).fit(x, tasks)
    z = norm.transform(x, tasks).double()
    for t in (0, 1):
        zt = z[tasks == t]
        assert abs(zt[:, :3].pow(2).mean().sqrt().item() - 1) < 1e-5
        assert torch.equal(zt[:, 3], torch.zeros(20, dtype=torch.float64))
    # PCA: fewer demos than components pads with zeros
    pca = TaskNormalizer(groups=[0] * 4, pca_dim=6).fit(x, tasks)
    assert pca.transform(x, tasks).shape == (40, 6)
    restored = TaskNormalizer(groups=[0] * 4, pca_dim=6).load_state(pca.state())
    assert torch.equal(restored.transform(x, tasks), pca.transform(x, tasks))
    with pytest.raises(ValueError, match=r"Unknown task id\(s\) \[7\]"):
        norm.transform(x[:2], torch.tensor([7, 7]))
    with pytest.raises(RuntimeError, match="not fitted"):
        TaskNormalizer(groups=[0]).transform(x[:, :1], tasks)
    with pytest.raises(ValueError, match="does not match pca_dim"):
        TaskNormalizer(groups=[0] * 4, pca_dim=3).load_state(pca.state())
    with pytest.raises(ValueError, match="one entry per feature"):
        TaskNormalizer(groups=[0, 0], weights=[1.0])
    with pytest.raises(ValueError, match="pca_dim must be None or >= 1"):
        TaskNormalizer(groups=[0], pca_dim=0)


# -- StatePathEncoder -----------------------------------------------------------------------
def test_state_encoder_shapes_config_and_protocol(spatial):
    enc = StatePathEncoder(num_points=16)
    check_encoder_type(enc)
    with pytest.raises(NotFittedError, match="call fit"):
        enc(spatial.td)
    assert not hasattr(enc, "embedding_dim")  # NotFittedError is an AttributeError
    emb = enc.fit_transform(spatial.td)
    assert emb.shape == (len(spatial), 16 * (3 + 1 + 4 * 3)) and emb.dtype == torch.float32
    assert torch.isfinite(emb).all()
    assert torch.equal(enc(spatial.td), emb)
    json.dumps(enc.config)
    assert enc.config != StatePathEncoder(num_points=16, frame="world").config
    # features are stored in canonical order, so the config does not depend on the caller's
    a = StatePathEncoder(features=("objects", "ee")).config
    assert a == StatePathEncoder(features=("ee", "objects")).config
    assert "StatePathEncoder" in repr(enc)


def _rigid(td: TensorDict, yaw: float, shift) -> TensorDict:
    """The same demos in a rotated and shifted world: every position and the task frame."""
    td = td.clone()
    c, s = math.cos(yaw), math.sin(yaw)
    rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    shift = torch.tensor(shift)
    td["steps", "ee_pos"] = td["steps", "ee_pos"] @ rot.T + shift
    td["steps", "object_pos"] = td["steps", "object_pos"] @ rot.T + shift
    td["frame_origin"] = td["frame_origin"] @ rot.T + shift
    td["frame_yaw"] = td["frame_yaw"] + yaw
    return td


def test_task_frame_is_layout_invariant_world_frame_is_not(spatial):
    """The core requirement: the task-frame descriptor sees behaviour, not layout."""
    td = _td(spatial, 12)
    moved = _rigid(td, yaw=0.7, shift=(0.05, -0.08, 0.0))
    task_enc, world_enc = StatePathEncoder(frame="task"), StatePathEncoder(frame="world")
    assert torch.allclose(task_enc.descriptors(td), task_enc.descriptors(moved), atol=1e-5)
    assert not torch.allclose(world_enc.descriptors(td), world_enc.descriptors(moved), atol=1e-2)


def test_state_encoder_feature_blocks_and_weights(spatial):
    td = _td(spatial, 12)
    grip = StatePathEncoder(num_points=8, features=("gripper",)).fit(td)
    assert grip.embedding_dim == 8
    one = StatePathEncoder(num_points=8, features=("ee", "gripper")).fit_transform(td)
    two = StatePathEncoder(num_points=8, features=("ee", "gripper"),
                           weights={"gripper": 2.0}).fit_transform(td)
    assert torch.allclose(two[:, :24], one[:, :24])
    assert torch.allclose(two[:, 24:], 2 * one[:, 24:], atol=1e-5)
    pca = StatePathEncoder(pca_dim=5).fit(td)
    assert pca(td).shape == (12, 5) and pca.embedding_dim == 5


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"frame": "body"}, "Unknown frame 'body'; expected one of \\('task', 'world'\\)"),
        ({"num_points": 1}, "num_points must be >= 2, got 1"),
        ({"features": ("ee", "joints")}, "features must be distinct names"),
        ({"features": ()}, "features must be distinct names"),
        ({"features": ("ee",), "weights": {"gripper": 1.0}}, "weights for \\['gripper'\\]"),
        ({"weights": {"ee": 0.0}}, "weights must be > 0"),
        ({"resample": "dtw"}, "Unknown resample 'dtw'; expected one of \\('time', 'arc_length'\\)"),
    ],
)
def test_state_encoder_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        StatePathEncoder(**kwargs)


def test_state_encoder_bad_inputs(spatial):
    td = _td(spatial, 24)  # tasks 0 and 1
    with pytest.raises(KeyError, match=r"expected the end-effector entry at key .*steps.*ee"):
        StatePathEncoder(ee_key=("steps", "ee")).fit(td)
    bad = td.clone()
    bad["steps", "ee_pos"][3, 5] = float("nan")
    with pytest.raises(ValueError, match=r"Trajectories \[3\] hold NaN"):
        StatePathEncoder().fit(bad)
    enc = StatePathEncoder().fit(td[td["task_id"] == 0])
    with pytest.raises(ValueError, match=r"Unknown task id\(s\) \[1\]: the encoder was fitted on tasks \[0\]"):
        enc(td[td["task_id"] == 1])
    other = td.clone()
    other["steps", "object_pos"] = other["steps", "object_pos"][..., :2, :]
    with pytest.raises(ValueError, match="Trajectories have 2 objects; the encoder was fitted with 4"):
        enc(other[other["task_id"] == 0])


def test_state_encoder_fit_state_round_trip(spatial):
    td = _td(spatial, 24)
    enc = StatePathEncoder(pca_dim=4).fit(td)
    fresh = StatePathEncoder(pca_dim=4).load_fit_state(enc.fit_state())
    assert torch.equal(fresh(td), enc(td))


def _slowed(td: TensorDict, factor: int) -> TensorDict:
    """The same demos driven ``factor`` times slower: every step repeated ``factor`` times.

    Holding each state for ``factor`` steps keeps the route and changes only the speed.
    """
    steps = td["steps"]
    n, t = steps.batch_size
    slow = TensorDict({k: steps[k].repeat_interleave(factor, dim=1)
                       for k in ("ee_pos", "gripper", "object_pos")}, batch_size=[n, t * factor])
    slow["mask"] = torch.arange(t * factor)[None] <= (td["length"] * factor)[:, None]
    out = td.exclude("steps").clone()
    out["length"] = td["length"] * factor
    out["steps"] = slow
    return out


def test_arc_length_times_pause_and_zero_length():
    # 1 m in the first step, a pause of two steps, 1 m more: the pause takes no arc length
    p = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [1, 0, 0], [1, 0, 0], [2, 0, 0], [2, 0, 0]]])
    times = arc_length_times(p, torch.tensor([4]), 5)
    assert torch.allclose(times, torch.tensor([[0.0, 0.5, 1.0, 3.5, 4.0]], dtype=torch.float64))
    assert resample_at(p, times)[0, :, 0].tolist() == [0.0, 0.5, 1.0, 1.5, 2.0]
    # a path that never moves falls back to time resampling, without NaN
    still = arc_length_times(torch.zeros(2, 6, 3), torch.tensor([5, 0]), 3)
    assert torch.isfinite(still).all() and still.tolist() == [[0.0, 2.5, 5.0], [0.0, 0.0, 0.0]]
    with pytest.raises(ValueError, match="num_points must be >= 2, got 1"):
        arc_length_times(p, torch.tensor([4]), 1)


def test_arc_length_encoder_is_speed_invariant(spatial):
    """Twice as slow, the same route: arc-length descriptors agree, time descriptors do not."""
    td = _td(spatial, 6)
    slow = _slowed(td, 2)
    arc = StatePathEncoder(resample="arc_length")
    time_ = StatePathEncoder(resample="time")
    a, b = arc.descriptors(td), arc.descriptors(slow)
    assert torch.allclose(a, b, atol=1e-5), (a - b).abs().max()
    # a partly slowed demo (only its first half repeated) changes the time descriptor
    half = td.clone()
    n_t = td["steps"].batch_size[1]
    idx = torch.cat([torch.arange(n_t // 2).repeat_interleave(2), torch.arange(n_t // 2, n_t)])
    idx = idx[:n_t]
    for key in ("ee_pos", "gripper", "object_pos"):
        half["steps", key] = td["steps", key][:, idx]
    assert not torch.allclose(time_.descriptors(td), time_.descriptors(half), atol=1e-2)
    # zero-length (never moving) trajectories stay finite
    still = td.clone()
    still["steps", "ee_pos"] = torch.zeros_like(still["steps", "ee_pos"])
    assert torch.isfinite(arc.descriptors(still)).all()


def test_arc_length_config_round_trips_through_the_book(tmp_path, spatial):
    td = _td(spatial, 24)
    enc = StatePathEncoder(resample="arc_length")
    book = fit_tokens(td, enc, K=3, seed=0)
    assert book.encoder_config["resample"] == "arc_length"
    # time resampling leaves the config as it was before the option existed
    assert "resample" not in StatePathEncoder(resample="time").config
    assert StatePathEncoder().config["resample"] == "arc_length"  # the default
    path = book.save(tmp_path / "arc.pt")
    fresh = StatePathEncoder.from_config(book.encoder_config)
    loaded = TokenBook.load(path, encoder=fresh)
    assert torch.equal(loaded.assign(fresh(td), td["task_id"]), book.labels)
    with pytest.raises(ValueError, match="resample: 'arc_length' \\(book\\) vs '<missing>'"):
        TokenBook.load(path, encoder=StatePathEncoder(resample="time"))
    with pytest.raises(ValueError, match="is not a StatePathEncoder config"):
        StatePathEncoder.from_config(PrecomputedEncoder().config)


# -- fit_tokens and TokenBook ---------------------------------------------------------------
def test_task_frame_tokens_recover_modes(spatial, which):
    """The measured claim, small: task-frame tokens match the experts' modes."""
    for ds in (spatial, which):
        q3 = cluster_quality(fit_tokens(ds, StatePathEncoder(), K=3, seed=0), ds)
        q6 = cluster_quality(fit_tokens(ds, StatePathEncoder(), K=6, seed=0), ds)
        assert q3["mean"]["nmi"] >= 0.9, q3
        assert q6["mean"]["nmi"] >= 0.6, q6
        assert min(v["nmi"] for v in q3["per_task"].values()) >= 0.8
    # on the 'which cube' task, the world frame loses what the task frame keeps
    world = cluster_quality(fit_tokens(which, StatePathEncoder(frame="world"), K=3), which)
    task = cluster_quality(fit_tokens(which, StatePathEncoder(frame="task"), K=3), which)
    assert task["mean"]["nmi"] > world["mean"]["nmi"]


def test_book_contents_and_determinism(spatial, book3):
    assert book3.K == 3 and book3.tasks == list(range(6)) and book3.seed == 0
    assert book3.suite == "spatial" and book3.task_names == spatial.meta["task_names"]
    assert book3.labels.shape == (72,) and book3.embeddings.shape == (72, book3.embedding_dim)
    assert torch.equal(book3.demo_index, torch.arange(72))
    assert book3.encoder_config == json.loads(json.dumps(StatePathEncoder().config))
    for t in book3.tasks:
        assert book3.num_tokens(t) == 3 and book3.centroids[t].shape == (3, book3.embedding_dim)
        counts = torch.bincount(book3.labels[book3.task_ids == t], minlength=3)
        assert (counts[:-1] >= counts[1:]).all()  # token 0 is the largest cluster
    assert torch.equal(book3.assign(book3.embeddings, book3.task_ids), book3.labels)
    again = fit_tokens(spatial, StatePathEncoder(), K=3, seed=0)
    assert again == book3
    other = fit_tokens(spatial, StatePathEncoder(), K=3, seed=1)
    assert other.seed == 1 and other != book3
    assert book3.token_mask(5).shape == (6, 5) and book3.token_mask(5)[:, :3].all()
    assert "TokenBook(K=3" in repr(book3)


def test_assign_single_row_and_distances(book3):
    label = book3.assign(book3.embeddings[7], int(book3.task_ids[7]))
    assert label.tolist() == [int(book3.labels[7])]
    d = book3.distances(book3.embeddings[:2], book3.task_ids[:2])
    assert len(d) == 2 and d[0].shape == (3,) and int(d[0].argmin()) == int(book3.labels[0])


def test_global_clusters(spatial):
    book = fit_tokens(spatial, StatePathEncoder(per_task=False), K=4, per_task=False, seed=0)
    assert list(book.centroids) == [ALL_TASKS]
    assert all(book.num_tokens(t) == 4 for t in book.tasks)
    # shared centroids: any task id is accepted, even one the demos do not have
    assert book.assign(book.embeddings[:3], 17).shape == (3,)


def test_fit_subset_of_tasks_and_unknown_tasks(spatial, book3):
    book = fit_tokens(spatial, K=2, tasks=[1, 4])
    assert book.tasks == [1, 4]
    assert set(spatial.td["task_id"][book.demo_index].tolist()) == {1, 4}
    with pytest.raises(ValueError, match=r"Unknown task id\(s\) \[9\]: the dataset has tasks \[0, 1, 2, 3, 4, 5\]"):
        fit_tokens(spatial, K=2, tasks=[1, 9])
    with pytest.raises(ValueError, match=r"Unknown task id\(s\) \[0\]: this TokenBook has tasks \[1, 4\]"):
        book.assign(book.embeddings[:1], 0)
    with pytest.raises(ValueError, match="Unknown task id 8"):
        book3.num_tokens(8)


def test_adaptive_k_when_k_exceeds_demos(spatial):
    with pytest.warns(TokenWarning, match=r"K=20 is larger than its 12 demos; using K=12"):
        book = fit_tokens(spatial, K=20, tasks=[0])
    assert book.K == 20 and book.num_tokens(0) == 12
    assert book.token_mask().sum() == 12


def test_duplicate_embeddings_and_empty_clusters():
    # 6 demos, 2 distinct embeddings: K=3 would leave a cluster empty
    emb = torch.tensor([[0.0, 0.0]] * 3 + [[1.0, 1.0]] * 3)
    td = _precomputed(emb, torch.zeros(6))
    with pytest.warns(TokenWarning, match="only 2 distinct embeddings among 6 demos; using K=2"):
        book = fit_tokens(td, PrecomputedEncoder(), K=3)
    assert book.num_tokens(0) == 2 and book.labels.tolist() == [0, 0, 0, 1, 1, 1]
    # a centroid nobody is closest to is dropped, and the rest renumbered by size
    centers = torch.tensor([[0.0, 0.0], [50.0, 50.0], [1.0, 1.0]], dtype=torch.float64)
    x = torch.tensor([[0.0, 0.1], [1.0, 1.0], [0.9, 1.0], [1.1, 1.0]], dtype=torch.float64)
    with pytest.warns(TokenWarning, match=r"clusters \[1\] are empty after K-means"):
        kept = _compact(centers, x)
    assert torch.equal(kept, centers[[2, 0]])


def test_constant_embeddings():
    tasks = torch.tensor([0] * 5 + [1] * 5)
    emb = torch.randn(10, 3, generator=torch.Generator().manual_seed(0))
    emb[:5] = 1.0  # task 0 has one behaviour only: one token, with a warning
    with pytest.warns(TokenWarning, match="task 0: only 1 distinct embeddings"):
        book = fit_tokens(_precomputed(emb, tasks), PrecomputedEncoder(), K=3)
    assert book.num_tokens(0) == 1 and book.num_tokens(1) == 3
    with pytest.raises(ValueError, match="same embedding for every demo of every task"):
        fit_tokens(_precomputed(torch.ones(10, 3), tasks), PrecomputedEncoder(), K=3)


def test_nan_embeddings():
    emb = torch.randn(6, 2, generator=torch.Generator().manual_seed(0))
    emb[4, 1] = float("nan")
    with pytest.raises(ValueError, match=r"NaN or infinite embeddings for demos \[4\]"):
        fit_tokens(_precomputed(emb, torch.zeros(6)), PrecomputedEncoder(), K=2)


def test_bad_fit_arguments(spatial):
    for k in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="K must be an integer >= 1"):
            fit_tokens(spatial, K=k)
    with pytest.raises(TypeError, match="dataset must be a DemoDataset"):
        fit_tokens([1, 2, 3])
    with pytest.raises(TypeError, match="missing \\['config', 'embedding_dim'"):
        fit_tokens(spatial, encoder=lambda td: td)


def test_success_only_fits_successful_demos(spatial):
    td = _td(spatial)
    td["success"][[0, 5]] = False
    book = fit_tokens(td, K=3, seed=0)
    assert torch.equal(book.fitted, td["success"]) and not book.fitted[[0, 5]].any()
    assert book.labels[0] in range(3)  # labelled by nearest centroid all the same
    assert fit_tokens(td, K=3, seed=0, success_only=False).fitted.all()
    td["success"][td["task_id"] == 2] = False
    with pytest.raises(ValueError, match="Task 2 has no successful demos"):
        fit_tokens(td, K=3)


# -- save / load ----------------------------------------------------------------------------
def test_save_load_round_trip_and_atomicity(tmp_path, book3, spatial):
    path = book3.save(tmp_path / "sub" / "book.pt")
    assert sorted(os.listdir(path.parent)) == ["book.pt"]  # no temporary left behind
    loaded = TokenBook.load(path)
    assert loaded == book3 and loaded.format_version == FORMAT_VERSION
    enc = StatePathEncoder()
    loaded = TokenBook.load(path, encoder=enc)
    assert torch.equal(loaded.assign(enc(spatial.td), spatial.td["task_id"]), book3.labels)
    # an overwrite that fails midway leaves the previous book in place
    small = fit_tokens(spatial, K=2, tasks=[0])
    real_save = torch.save

    def failing_save(obj, f, *a, **k):
        real_save(obj, f, *a, **k)
        raise OSError("disk full")

    torch.save = failing_save
    try:
        with pytest.raises(OSError, match="disk full"):
            small.save(path)
    finally:
        torch.save = real_save
    assert TokenBook.load(path) == book3
    assert sorted(os.listdir(path.parent)) == ["book.pt"]
    small.save(path)
    assert TokenBook.load(path) == small


def test_load_refuses_mismatched_encoder(tmp_path, book3, spatial):
    path = book3.save(tmp_path / "book.pt")
    with pytest.raises(ValueError, match="frame: 'task' \\(book\\) vs 'world' \\(encoder\\)"):
        TokenBook.load(path, encoder=StatePathEncoder(frame="world"))
    with pytest.raises(ValueError, match="num_points: 32 \\(book\\) vs 16"):
        TokenBook.load(path, encoder=StatePathEncoder(num_points=16))
    with pytest.raises(ValueError, match="name: 'StatePathEncoder' \\(book\\) vs 'PrecomputedEncoder'"):
        TokenBook.load(path, encoder=PrecomputedEncoder())
    # same config, other dimensions: refused
    pre_book = fit_tokens(_precomputed(torch.randn(8, 3), torch.zeros(8)), PrecomputedEncoder(), K=2)
    wide = PrecomputedEncoder().fit(_precomputed(torch.randn(4, 5), torch.zeros(4)))
    with pytest.raises(ValueError, match="makes 5-dimensional embeddings; this TokenBook has 3"):
        pre_book.check_encoder(wide)
    with pytest.raises(ValueError, match=r"shape \[N, 512\]"):
        book3.assign(torch.zeros(2, 7), 0)
    with pytest.raises(ValueError, match=r"rows \[1\] hold NaN"):
        book3.assign(torch.tensor([[0.0] * 512, [float("nan")] * 512]), 0)


def test_load_refuses_corrupt_and_foreign_files(tmp_path, book3):
    with pytest.raises(FileNotFoundError, match="No TokenBook file"):
        TokenBook.load(tmp_path / "missing.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"definitely not a token book")
    with pytest.raises(ValueError, match="not a readable TokenBook file"):
        TokenBook.load(garbage)
    good = book3.save(tmp_path / "good.pt")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ValueError, match="not a readable TokenBook file"):
        TokenBook.load(truncated)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(ValueError, match="is not a TokenBook"):
        TokenBook.load(foreign)
    state = book3.state_dict()
    state["format_version"] = FORMAT_VERSION + 1
    future = tmp_path / "future.pt"
    torch.save(state, future)
    with pytest.raises(ValueError, match=f"format version {FORMAT_VERSION + 1}; this library reads version {FORMAT_VERSION}"):
        TokenBook.load(future)
    state = book3.state_dict()
    del state["centroid_values"]
    with pytest.raises(ValueError, match="missing \\['centroid_values'\\]"):
        TokenBook.from_state_dict(state)
    state = book3.state_dict()
    state["labels"] = state["labels"][:5]
    with pytest.raises(ValueError, match="task_ids has shape"):
        TokenBook.from_state_dict(state)


# -- warm-up subset -------------------------------------------------------------------------
def test_warmup_defaults_follow_the_paper(book3):
    assert default_warmup_per_cluster("spatial") == 2
    assert default_warmup_per_cluster("long") == 6
    assert default_warmup_per_cluster(None) == 2 and default_warmup_per_cluster("custom") == 2
    with warnings.catch_warnings():
        # a cluster may have a single eligible demo when an expert demo failed
        warnings.simplefilter("ignore", TokenWarning)
        sub = warmup_subset(book3)
    counts = torch.bincount(sub["task_id"] * 3 + sub["exploration_token"], minlength=18)
    eligible = torch.bincount((book3.task_ids * 3 + book3.labels)[book3.fitted], minlength=18)
    assert torch.equal(counts, eligible.clamp(max=2)) and (counts >= 1).all()


@pytest.mark.filterwarnings("ignore::torchrl_extoken.tokens.TokenWarning")
def test_warmup_picks_closest_to_centroid_deterministically(book3):
    sub = warmup_subset(book3, 2)
    assert (sub == warmup_subset(book3, 2)).all()
    for t in book3.tasks:
        for k in range(3):
            members = torch.nonzero(
                (book3.task_ids == t) & (book3.labels == k) & book3.fitted).flatten()
            d = (book3.embeddings[members].double() - book3.centroids[t][k]).norm(dim=1)
            expect = members[torch.argsort(d, stable=True)[:2]]
            got = sub["demo_index"][(sub["task_id"] == t) & (sub["exploration_token"] == k)]
            assert got.tolist() == book3.demo_index[expect].tolist()
            picked = sub["distance"][(sub["task_id"] == t) & (sub["exploration_token"] == k)]
            assert (picked[:-1] <= picked[1:]).all()


def test_warmup_with_dataset_labels_the_demos(spatial, book3):
    sub = warmup_subset(book3, 1, dataset=spatial)
    assert sub.batch_size == (18,)  # 6 tasks x 3 tokens, one demo each
    assert torch.equal(sub["task_id"], spatial.td["task_id"][sub["demo_index"]])
    tok = sub["steps", "exploration_token"]
    assert tok.shape == (18, spatial.td["steps"].shape[1], 1) and tok.dtype == torch.int64
    assert torch.equal(tok[:, 0, 0], sub["exploration_token"])
    assert torch.equal(sub["steps", "ee_pos"], spatial.td["steps", "ee_pos"][sub["demo_index"]])
    custom = warmup_subset(book3, 1, token_key="token")
    assert "token" in custom.keys()


def test_warmup_bad_inputs(spatial, book3):
    with pytest.warns(TokenWarning, match="fewer than 30 eligible demos"):
        sub = warmup_subset(book3, 30)
    assert sub.batch_size == (int(book3.fitted.sum()),)
    for n in (0, 1.5, True):
        with pytest.raises(ValueError, match="n_per_cluster must be an integer >= 1"):
            warmup_subset(book3, n)
    with pytest.raises(ValueError, match="pass the dataset the book was fitted on"):
        warmup_subset(book3, 1, dataset=spatial.td[:10])
    shuffled = _td(spatial)
    shuffled["task_id"] = shuffled["task_id"].flip(0)
    with pytest.raises(ValueError, match="task ids do not match"):
        warmup_subset(book3, 1, dataset=shuffled)


def test_warmup_skips_unfitted_demos(spatial):
    td = _td(spatial)
    td["success"][: 12] = False
    td["success"][0:6] = True  # task 0: only the first six succeeded
    book = fit_tokens(td, K=2, tasks=[0])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TokenWarning)  # a cluster of 2 eligible demos
        sub = warmup_subset(book, 3)
    assert set(sub["demo_index"].tolist()) <= set(range(6))


# -- quality --------------------------------------------------------------------------------
def test_purity():
    assert purity_score([0, 0, 1, 1], [3, 3, 4, 4]) == 1.0
    assert purity_score([0, 1, 2, 0], [0, 0, 0, 0]) == 0.5
    with pytest.raises(ValueError, match="Got 2 true labels for 3 cluster labels"):
        purity_score([0, 1], [0, 1, 2])
    with pytest.raises(ValueError, match="empty"):
        purity_score([], [])


def test_cluster_quality_perfect_and_random():
    modes = torch.tensor([0, 1, 2] * 8)
    tasks = torch.tensor([0] * 12 + [1] * 12)
    emb = torch.nn.functional.one_hot(modes, 3).float() * 10
    emb = emb + 0.01 * torch.randn(24, 3, generator=torch.Generator().manual_seed(0))
    book = fit_tokens(_precomputed(emb, tasks), PrecomputedEncoder(), K=3, seed=0)
    q = cluster_quality(book, modes)
    assert q["mean"] == {"nmi": pytest.approx(1.0), "purity": 1.0}
    assert q["per_task"][0] == {"task": "0", "n": 12, "k": 3, "n_modes": 3,
                                "nmi": pytest.approx(1.0), "purity": 1.0}
    shuffled = modes[torch.randperm(24, generator=torch.Generator().manual_seed(1))]
    assert cluster_quality(book, shuffled)["mean"]["nmi"] < 0.5
    table = format_quality_table(q, title="t")
    assert "**mean**" in table and "| 0 | 0 | 12 | 3 | 3 | 1.000 | 1.000 |" in table
    with pytest.raises(ValueError, match="Got 5 mode labels"):
        cluster_quality(book, modes[:5])


def test_plot_embeddings(tmp_path, spatial, book3):
    path = plot_embeddings(book3, spatial, tmp_path / "plots" / "spatial.png", title="spatial")
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


# -- CLI ------------------------------------------------------------------------------------
def test_cli_fits_saves_and_reports(tmp_path, spatial, capsys):
    saved = spatial.save(tmp_path / "demos") if spatial.path is None else spatial
    out, js, png = tmp_path / "b.pt", tmp_path / "q.json", tmp_path / "p.png"
    rep = run(["--demos", str(saved.path), "-K", "3", "--seed", "0", "--out", str(out),
               "--json", str(js), "--plot", str(png)])
    printed = capsys.readouterr().out
    assert "| **mean** |" in printed and "frame=task, K=3" in printed
    assert TokenBook.load(out, encoder=StatePathEncoder()) == fit_tokens(spatial, K=3, seed=0)
    payload = json.loads(js.read_text())
    assert payload["suite"] == "spatial" and payload["K"] == 3
    assert payload["mean"]["nmi"] == pytest.approx(rep["mean"]["nmi"])
    assert png.stat().st_size > 0
    assert main(["--demos", str(saved.path), "-K", "2", "--frame", "world"]) is None
    assert "frame=world, K=2" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["--frame", "body"])


def test_no_warnings_on_the_happy_path(spatial):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        book = fit_tokens(spatial, K=3, seed=0)
        warmup_subset(book, 1)  # every cluster has at least one eligible demo
    assert np.isfinite(cluster_quality(book, spatial)["mean"]["nmi"])
