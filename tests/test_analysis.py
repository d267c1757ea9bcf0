"""torchrl_extoken.analysis on real numbers; the cell runner and make_results on real files."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from torchrl_extoken.analysis import (
    convex_hull_volume,
    curve_bands,
    farthest_point_subset,
    hull_volume_per_group,
    interactions_ratio,
    interactions_to_threshold,
    mean_ci,
    mean_pairwise_similarity,
    mode_entropy,
    plot_token_scatter,
    random_subset,
)

# ---------------------------------------------------------------- stats


@pytest.mark.parametrize("seed", range(5))
def test_mean_ci_contains_the_mean_and_matches_the_t_formula(seed):
    x = np.random.default_rng(seed).normal(0.5, 0.1, size=7)
    m = mean_ci(x)
    assert m.lo < m.mean < m.hi and m.n == 7
    assert m.mean == pytest.approx(x.mean())
    # t_{0.975, 6} = 2.446911...
    assert m.hi - m.mean == pytest.approx(2.446911851 * x.std(ddof=1) / math.sqrt(7), rel=1e-6)
    assert mean_ci(x, confidence=0.5).hi < m.hi  # a lower coverage is narrower


def test_mean_ci_edge_cases():
    assert mean_ci(torch.tensor([0.3], dtype=torch.float64)) == (0.3, 0.3, 0.3, 1)  # one seed: degenerate
    assert mean_ci([0.2, 0.2, 0.2])[1:3] == pytest.approx((0.2, 0.2))
    with pytest.raises(ValueError, match="at least 1"):
        mean_ci([])
    with pytest.raises(ValueError, match="NaN"):
        mean_ci([0.1, float("nan")])
    with pytest.raises(ValueError, match="confidence"):
        mean_ci([0.1, 0.2], confidence=95)


def test_curve_bands_interpolate_on_the_shared_range():
    band = curve_bands([[0, 10, 20, 30], [5, 15, 25]], [[0, 1, 2, 3], [0.5, 1.5, 2.5]])
    # shared range [5, 25]; both curves are y = x / 10 there
    assert band.x.tolist() == [5, 10, 15, 20, 25]
    assert band.mean == pytest.approx(band.x / 10)
    assert band.lo == pytest.approx(band.mean) and band.hi == pytest.approx(band.mean)
    assert band.n == 2
    spread = curve_bands([[0, 1], [0, 1]], [[0, 0], [0, 1]], num_points=3)
    assert spread.x.tolist() == [0, 0.5, 1]
    assert (spread.lo <= spread.mean).all() and (spread.mean <= spread.hi).all()
    assert spread.hi[2] > spread.lo[2]
    with pytest.raises(ValueError, match="share no x range"):
        curve_bands([[0, 1], [2, 3]], [[0, 0], [0, 0]])
    with pytest.raises(ValueError, match="strictly increasing"):
        curve_bands([[1, 0]], [[0, 0]])


def test_interactions_to_threshold_on_a_known_curve():
    x = np.arange(0, 1001, 100)  # 0, 100, ..., 1000
    y = x / 1000  # success rises linearly to 1
    assert interactions_to_threshold(x, y, 0.5) == 500.0
    assert interactions_to_threshold(x, y, 0.0) == 0.0
    assert interactions_to_threshold(x, y, 1.01) is None
    # trailing mean of 3: (0.4 + 0.5 + 0.6) / 3 = 0.5 is first reached at x = 600
    assert interactions_to_threshold(x, y, 0.5, window=3) == 600.0
    # a lone spike counts raw, not smoothed
    spike = [0, 1, 0, 0, 0]
    assert interactions_to_threshold(range(5), spike, 0.9) == 1.0
    assert interactions_to_threshold(range(5), spike, 0.9, window=2) is None
    with pytest.raises(ValueError, match="same length"):
        interactions_to_threshold([0, 1], [0], 0.5)


def test_interactions_ratio():
    assert interactions_ratio(600.0, 200.0) == 3.0
    assert interactions_ratio(None, 200.0) is None and interactions_ratio(600.0, None) is None
    assert interactions_ratio(100.0, 0.0) == math.inf
    with pytest.raises(ValueError, match="reference"):
        interactions_ratio(-1.0, 2.0)


# ---------------------------------------------------------------- diversity


def _clustered(seed: int, n_groups: int = 4, per_cluster: int = 10, clusters: int = 4, dim: int = 8):
    """Per group: ``clusters`` tight clusters of uneven size around random directions."""
    rng = np.random.default_rng(seed)
    rows, groups = [], []
    for g in range(n_groups):
        centres = rng.normal(size=(clusters, dim))
        sizes = [per_cluster * 3] + [per_cluster // 2] * (clusters - 1)  # one dominant mode
        for c, size in zip(centres, sizes):
            rows.append(c + 0.05 * rng.normal(size=(size, dim)))
            groups += [g] * size
    return np.concatenate(rows), np.array(groups)


@pytest.mark.parametrize("seed", range(3))
def test_farthest_point_subset_is_more_diverse_than_a_random_one(seed):
    emb, groups = _clustered(seed)
    k = 4
    fps = farthest_point_subset(emb, k, groups=groups, seed=seed)
    rnd = random_subset(emb, k, groups=groups, seed=seed)
    assert fps.shape == rnd.shape == (4 * k,)
    for idx in (fps, rnd):  # k rows of each group, no repeats
        assert np.bincount(groups[idx.numpy()]).tolist() == [k] * 4
        assert idx.unique().numel() == idx.numel()
    sim_fps = mean_pairwise_similarity(emb[fps.numpy()], groups[fps.numpy()])
    sim_rnd = mean_pairwise_similarity(emb[rnd.numpy()], groups[rnd.numpy()])
    assert sim_fps < sim_rnd - 0.1, (sim_fps, sim_rnd)
    # one row per cluster: the farthest-point subset spans every mode of each group
    assert sim_fps < mean_pairwise_similarity(emb, groups)
    # deterministic
    assert torch.equal(fps, farthest_point_subset(emb, k, groups=groups, seed=seed))


def test_similarity_and_entropy_values():
    e = torch.tensor([[1.0, 0.0], [2.0, 0.0], [0.0, 3.0]])
    # pairs (0,1): 1, (0,2): 0, (1,2): 0
    assert mean_pairwise_similarity(e) == pytest.approx(1 / 3)
    assert mean_pairwise_similarity(e, groups=[0, 0, 1]) == pytest.approx(1.0)  # singleton left out
    with pytest.raises(ValueError, match="two rows"):
        mean_pairwise_similarity(e, groups=[0, 1, 2])
    with pytest.raises(ValueError, match="zero vectors"):
        mean_pairwise_similarity([[0.0, 0.0], [1.0, 0.0]])
    assert mode_entropy([0, 1, 2, 3]) == pytest.approx(math.log(4))
    assert mode_entropy([0, 1, 2, 3], unit="bits") == pytest.approx(2.0)
    assert mode_entropy(torch.tensor([[5], [5], [1], [2]]), groups=[0, 0, 1, 1]) == pytest.approx(
        math.log(2) / 2)
    with pytest.raises(ValueError, match="unit"):
        mode_entropy([0], unit="dits")
    with pytest.raises(TypeError, match="integers"):
        mode_entropy([0.5, 1.0])
    with pytest.raises(ValueError, match="more than the rows"):
        farthest_point_subset(np.eye(3), 2, groups=[0, 0, 1])


# ---------------------------------------------------------------- coverage


def test_convex_hull_volume():
    cube = np.array(list(itertools.product([0.0, 1.0], repeat=3)))
    assert convex_hull_volume(cube) == pytest.approx(1.0)
    assert convex_hull_volume(torch.tensor(cube * 2)) == pytest.approx(8.0)
    inner = np.random.default_rng(0).uniform(0.1, 0.9, size=(50, 3))
    assert convex_hull_volume(np.concatenate([cube, inner])) == pytest.approx(1.0)
    # degenerate: documented as 0, not an error
    assert convex_hull_volume(cube[:3]) == 0.0  # fewer than D + 1 points
    assert convex_hull_volume(cube[[0, 1, 2, 3]]) == 0.0  # a face: flat in 3-D
    assert convex_hull_volume([[1.0, 2.0, 3.0]] * 10) == 0.0  # one repeated point
    assert convex_hull_volume([[0.0], [2.0], [0.5]]) == 2.0
    assert hull_volume_per_group(np.concatenate([cube, cube * 3]), [0] * 8 + [1] * 8) == {
        0: pytest.approx(1.0), 1: pytest.approx(27.0)}
    with pytest.raises(ValueError, match="2-D"):
        convex_hull_volume(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        convex_hull_volume([[0.0, float("inf")]])


def test_plot_token_scatter_writes_a_png_atomically(tmp_path):
    rng = np.random.default_rng(0)
    path = plot_token_scatter({1: rng.normal(size=(30, 3)), 0: rng.normal(size=(30, 3))},
                              tmp_path / "plots" / "scatter.png", title="tokens")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in path.parent.iterdir()] == ["scatter.png"]  # no temp file left
    with pytest.raises(ValueError, match="3-D"):
        plot_token_scatter({0: np.zeros((3, 2))}, tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()
