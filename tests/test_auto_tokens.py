"""Tokens that fit a task on their own: fit_tokens(K="auto", features="auto").

Real demos from the embedded suite (small), no mocks. A fixed-K book must not change:
it is checked against K-means run directly with sklearn and the documented per-task seed,
independently of fit_tokens' new code paths.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from sklearn.cluster import KMeans
from sklearn.metrics import normalized_mutual_info_score
from tensordict import TensorDict

from torchrl_extoken.envs import HELD_OUT_SUITES, SUITES, generate_demos, get_suite
from torchrl_extoken.envs.suite.tasks import ApproachPushTask
from torchrl_extoken.tokens import (
    AUTO,
    DEFAULT_N_SE,
    PrecomputedEncoder,
    StatePathEncoder,
    TaskNormalizer,
    TokenBook,
    TokenWarning,
    book_encoder,
    choose_tokens,
    cluster_quality,
    feature_candidates,
    fit_tokens,
    nmi_against_modes,
    parsimonious_k,
    silhouette_gain,
    split_stability,
    split_up,
)
from torchrl_extoken.tokens import book as book_module
from torchrl_extoken.tokens import fitting as fitting_module
from torchrl_extoken.tokens.fitting import task_seed

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def spatial():
    """Three route tasks x 9 demos (modes left / right / over)."""
    return generate_demos("spatial", demos_per_task=9, seed=0, progress=False, tasks=[0, 1, 2])


@pytest.fixture(scope="module")
def held_out():
    """The held-out push task (object paths alike in every mode), 30 demos."""
    return generate_demos("held_out", demos_per_task=30, seed=0, progress=False)


@pytest.fixture(scope="module")
def auto_book(spatial):
    return fit_tokens(spatial, K=AUTO, features=AUTO, K_max=4, seed=0)


def _blobs(centres, n=8, seed=0, scale=0.1):
    g = torch.Generator().manual_seed(seed)
    return torch.cat([torch.randn(n, 2, generator=g, dtype=torch.float64) * scale + torch.tensor(c)
                      for c in centres])


# -- fixed K: unchanged ---------------------------------------------------------------------
def test_fixed_k_book_is_plain_kmeans_with_the_documented_seed(spatial):
    """The numbers of a fixed-K book do not depend on the auto code: sklearn directly."""
    book = fit_tokens(spatial, K=3, seed=0)
    assert book.selection is None and "selection" not in book.state_dict()
    enc = StatePathEncoder()
    emb = torch.as_tensor(enc.fit_transform(spatial.td)).float().double()
    assert torch.equal(book.embeddings, emb.float())
    for t in book.tasks:
        rows = (spatial.td["task_id"] == t).numpy()
        km = KMeans(n_clusters=3, n_init=10, random_state=task_seed(0, t)).fit(emb[rows].numpy())
        centres = torch.as_tensor(km.cluster_centers_, dtype=torch.float64)
        # the book orders tokens by cluster size: the same centres, as a set
        assert sorted(map(tuple, book.centroids[t].tolist())) == sorted(map(tuple, centres.tolist()))
    assert fit_tokens(spatial, K=3, seed=0) == book
    # the encoder's state has no per-task weights unless features="auto" set them
    assert all("task_weight" not in s for s in book.encoder_state["normalizer"]["stats"])


def test_fit_tokens_lives_in_fitting_and_the_book_does_not_import_it():
    import torchrl_extoken.tokens as tokens

    assert fitting_module.fit_tokens is tokens.fit_tokens
    assert not hasattr(book_module, "fit_tokens")  # fitting imports the book, not back
    assert fitting_module.fit_tokens.__module__ == "torchrl_extoken.tokens.fitting"


# -- argument checks ------------------------------------------------------------------------
@pytest.mark.parametrize("kwargs, error, match", [
    ({"K": "autox"}, ValueError, "K must be an integer >= 1 or 'auto', got 'autox'"),
    ({"K": AUTO, "K_max": 1}, ValueError, "K_max must be an integer >= 2, got 1"),
    ({"K": 3, "K_max": 5}, ValueError, "K_max=5 is only used with K='auto'; got K=3"),
    ({"K": 3, "features": "all"}, ValueError, "features must be None .* or 'auto', got 'all'"),
    ({"K": 3, "features": AUTO, "per_task": False}, ValueError, "needs per_task=True"),
    ({"K": AUTO, "features": AUTO, "encoder": StatePathEncoder(pca_dim=4)}, ValueError,
     "needs an encoder without PCA"),
    ({"K": AUTO, "n_reference": 0}, ValueError, "n_reference must be an integer >= 1"),
])
def test_bad_auto_arguments(spatial, kwargs, error, match):
    with pytest.raises(error, match=match):
        fit_tokens(spatial, **kwargs)


def test_features_auto_needs_feature_blocks():
    td = TensorDict({"embedding": torch.randn(8, 3), "task_id": torch.zeros(8, dtype=torch.long)}, [8])
    with pytest.raises(ValueError, match="PrecomputedEncoder has no \\['feature_groups'"):
        fit_tokens(td, PrecomputedEncoder(), K=2, features=AUTO)
    # K="auto" alone works with any encoder
    assert fit_tokens(td, PrecomputedEncoder(), K=AUTO, K_max=3).num_tokens(0) in (2, 3)


# -- the criterion --------------------------------------------------------------------------
def test_choose_k_finds_separated_blobs_and_is_deterministic():
    for centres in ([(0, 0), (3, 0)], [(0, 0), (3, 0), (0, 3)], [(0, 0), (3, 0), (0, 3), (3, 3)]):
        x = _blobs(centres)
        choice = choose_tokens(x, K=AUTO, K_max=6, groups=None, seed=0)
        assert choice.k == len(centres), choice.record
        assert choose_tokens(x, K=AUTO, K_max=6, groups=None, seed=0).record == choice.record
    # K_max caps the choice; too few demos fall back with a warning
    assert choose_tokens(_blobs([(0, 0), (3, 0), (0, 3), (3, 3)]), K=AUTO, K_max=2, groups=None,
                         seed=0).k == 2
    with pytest.warns(TokenWarning, match="needs at least 3 demos with distinct embeddings"):
        assert choose_tokens(torch.tensor([[0.0], [1.0]]), K=AUTO, K_max=4, groups=None, seed=0).k == 2


def test_parsimonious_k_is_the_smallest_k_the_next_does_not_beat_beyond_its_noise():
    def scores(*pairs):
        return {k: {"silhouette": s, "se": se} for k, (s, se) in enumerate(pairs, start=2)}

    rising = scores((0.5, 0.03), (0.8, 0.02), (0.84, 0.03), (0.6, 0.05))
    # 4 beats 3 by 0.04, less than 3 standard errors (0.09): 3; with n_se=0, the first peak
    assert DEFAULT_N_SE == 3.0
    assert parsimonious_k(rising) == 3 and parsimonious_k(rising, n_se=0.0) == 4
    # a clear gain is taken, and a curve that rises to the end gives the largest k
    assert parsimonious_k(scores((0.5, 0.03), (0.9, 0.01), (0.6, 0.05))) == 3
    assert parsimonious_k(scores((0.2, 0.01), (0.4, 0.01), (0.6, 0.01))) == 4
    # a first plateau stops the scan even if a larger k peaks later (the rule's known limit)
    assert parsimonious_k(scores((0.6, 0.03), (0.62, 0.03), (0.95, 0.01))) == 2
    assert parsimonious_k(scores((0.7, 0.02))) == 2
    with pytest.raises(ValueError, match="at least one k"):
        parsimonious_k({})


def test_choose_k_takes_a_split_only_when_it_beats_the_noise():
    """A fourth cluster that raises the silhouette by less than 3 standard errors is not taken."""
    def x_with_split(d):
        g = torch.Generator().manual_seed(0)
        parts = [((0.0, 0.0), 10), ((5.0, 0.0), 10), ((0.0, 5.0), 5), ((d, 5.0), 5)]
        return torch.cat([torch.randn(n, 2, generator=g, dtype=torch.float64) * 0.1
                          + torch.tensor(c, dtype=torch.float64) for c, n in parts])

    close = choose_tokens(x_with_split(1.2), K=AUTO, K_max=6, groups=None, seed=0)
    sil = {int(k): v["silhouette"] for k, v in close.record["silhouette"].items()}
    assert sil[4] > sil[3] and close.k == 3, close.record  # argmax would take 4
    assert close.record["rule"] == "parsimonious silhouette, then stable gain splits"
    assert close.record["n_se"] == DEFAULT_N_SE and close.record["parsimonious_k"] == 3
    assert choose_tokens(x_with_split(1.2), K=AUTO, K_max=6, groups=None, seed=0,
                         n_se=0.0).k == 4
    assert choose_tokens(x_with_split(1.5), K=AUTO, K_max=6, groups=None, seed=0).k == 4


def test_split_up_takes_the_split_that_parsimony_merges():
    """Three modes, two of them close: the raw silhouette prefers k=2, the gain does not."""
    x = _blobs([(0, 0), (0.8, 0), (0.4, 2.0)])
    choice = choose_tokens(x, K=AUTO, K_max=5, groups=None, seed=0)
    assert choice.record["parsimonious_k"] == 2 and choice.k == 3, choice.record
    first, second = choice.record["splits"]
    assert first["k"] == 3 and first["taken"] and first["stability"] == 1.0
    assert second["k"] == 4 and not second["taken"]
    k, steps = split_up(x, 2, 5, seed=0)
    assert k == 3 and steps == choice.record["splits"]
    # K_max caps the steps; without a gain that rises, nothing is taken
    assert split_up(x, 2, 2, seed=0) == (2, [])
    assert choose_tokens(x, K=AUTO, K_max=5, groups=None, seed=0, stability=1.0).k == 3
    assert choose_tokens(x, K=AUTO, K_max=5, groups=None, seed=0, split_se=100.0).k == 2
    # split_se=inf: no steps, the parsimonious k alone
    none = choose_tokens(x, K=AUTO, K_max=5, groups=None, seed=0, split_se=math.inf)
    assert none.k == 2 and not any(step["taken"] for step in none.record["splits"])
    # fit_tokens takes it too, and checks it whatever K is
    td = TensorDict({"embedding": x.float(), "task_id": torch.zeros(24, dtype=torch.long)}, [24])
    assert fit_tokens(td, PrecomputedEncoder(), K=AUTO, K_max=5).num_tokens(0) == 3
    assert fit_tokens(td, PrecomputedEncoder(), K=AUTO, K_max=5, split_se=math.inf).num_tokens(0) == 2
    with pytest.raises(ValueError, match="split_se must be >= 0"):
        fit_tokens(td, PrecomputedEncoder(), K=2, split_se=-0.5)


def test_split_stability_tells_clusters_from_an_arbitrary_cut():
    g = torch.Generator().manual_seed(0)
    assert split_stability(_blobs([(0, 0), (4, 0), (0, 4)], n=10), 3, seed=0) == 1.0
    cloud = torch.randn(40, 6, generator=g, dtype=torch.float64)
    assert split_stability(cloud, 3, seed=0) < 0.8
    assert split_stability(cloud, 3, seed=0) == split_stability(cloud, 3, seed=0)
    with pytest.raises(ValueError, match="split_stability needs 2 <= k <= n - 1 = 39, got k=40"):
        split_stability(cloud, 40, seed=0)


def _blocks(modes: int, seed=0, n=10):
    """``modes`` separable modes in a 6-column "ee" block, wide noise in a 12-column "objects" one."""
    g = torch.Generator().manual_seed(seed)
    centres = torch.eye(6, dtype=torch.float64)[:modes] * 3.0
    ee = torch.cat([torch.randn(n, 6, generator=g, dtype=torch.float64) * 0.2 + c for c in centres])
    noise = torch.randn(modes * n, 12, generator=g, dtype=torch.float64) * 3.0
    groups = {"ee": torch.arange(6), "gripper": torch.tensor([], dtype=torch.int64),
              "objects": torch.arange(6, 18)}
    return torch.cat([ee, noise], 1), groups


def test_auto_picks_the_block_with_the_modes_and_their_number():
    x, groups = _blocks(3)
    choice = choose_tokens(x, K=AUTO, K_max=6, groups=groups, seed=0)
    assert choice.k == 3 and choice.candidate.name == "ee/encoder", choice.record["features"]
    assert choice.candidate.weights == {"ee": 1.0, "gripper": 1.0, "objects": 0.0}
    # the encoder's own space, where the noise dominates, would not find them
    truth = [i // 10 for i in range(30)]
    own = KMeans(3, n_init=10, random_state=0).fit(x.numpy()).labels_
    assert normalized_mutual_info_score(truth, own) < 0.5


def test_one_mode_gets_the_minimum_k_and_no_split():
    x, groups = _blocks(1, n=30)
    choice = choose_tokens(x, K=AUTO, K_max=6, groups=groups, seed=0)
    assert choice.k == 2 == choice.record["parsimonious_k"], choice.record  # K="auto"'s minimum
    assert not any(step["taken"] for step in choice.record["splits"])


@pytest.mark.parametrize("kwargs, match", [
    ({"split_se": -1.0}, "split_se must be >= 0 \\(or math.inf: no split steps\\), got -1.0"),
    ({"split_se": float("nan")}, "split_se must be >= 0 .*, got nan"),
    ({"split_se": "1"}, "split_se must be >= 0 .*, got '1'"),
    ({"stability": 0.0}, "stability must be in \\(0, 1\\], got 0.0"),
    ({"stability": 1.5}, "stability must be in \\(0, 1\\], got 1.5"),
    ({"n_boot": 0}, "n_boot must be an integer >= 1, got 0"),
    ({"n_boot": 2.5}, "n_boot must be an integer >= 1, got 2.5"),
])
def test_bad_split_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        choose_tokens(_blobs([(0, 0), (3, 0)]), K=AUTO, K_max=4, groups=None, seed=0, **kwargs)


def test_silhouette_gain_separates_clusters_from_a_shapeless_cloud():
    g = torch.Generator().manual_seed(0)
    uniform_line = torch.rand(40, 1, generator=g, dtype=torch.float64)
    blobs = _blobs([(0, 0), (4, 0), (0, 4)], n=12)
    line = silhouette_gain(uniform_line, [2, 3], seed=0)
    clustered = silhouette_gain(blobs, [2, 3], seed=0)
    # a uniform line splits with a high raw silhouette, but no more than its reference
    assert line[2]["silhouette"] > 0.5 and line[2]["gain"] < 0.15
    assert clustered[3]["gain"] > 0.3
    # the standard error of the mean silhouette: small for clean blobs, none without reference
    assert 0 < clustered[3]["se"] < 0.01 < line[2]["se"]
    assert set(silhouette_gain(blobs, [3], seed=0, reference=False)[3]) == {"silhouette", "se"}
    with pytest.raises(ValueError, match="need 2 <= k <= n - 1"):
        silhouette_gain(blobs, [36], seed=0)


def test_feature_candidates_drop_constant_blocks_and_balance():
    g = torch.Generator().manual_seed(0)
    x = torch.cat([torch.randn(10, 3, generator=g, dtype=torch.float64) * 5,
                   torch.zeros(10, 1, dtype=torch.float64),  # a gripper that never moves
                   torch.randn(10, 2, generator=g, dtype=torch.float64)], 1)
    groups = {"ee": torch.arange(3), "gripper": torch.tensor([3]), "objects": torch.tensor([4, 5])}
    cands = {c.name: c for c in feature_candidates(x, groups)}
    assert sorted(cands) == ["ee+objects/balanced", "ee+objects/encoder", "ee/encoder"]
    assert cands["ee+objects/encoder"].is_identity  # the constant gripper keeps weight 1
    bal = cands["ee+objects/balanced"].weights
    var_ee = float(((x[:, :3] - x[:, :3].mean(0)) ** 2).sum()) * bal["ee"] ** 2
    var_obj = float(((x[:, 4:] - x[:, 4:].mean(0)) ** 2).sum()) * bal["objects"] ** 2
    assert abs(var_ee - var_obj) < 1e-6 * var_ee
    assert cands["ee/encoder"].weights == {"ee": 1.0, "gripper": 1.0, "objects": 0.0}


# -- the book -------------------------------------------------------------------------------
def test_auto_book_holds_per_task_k_and_masks(spatial, auto_book):
    book = auto_book
    ks = [book.num_tokens(t) for t in book.tasks]
    assert all(2 <= k <= 4 for k in ks) and book.K == max(ks)
    mask = book.token_mask()
    assert mask.shape == (3, book.K) and mask.sum(-1).tolist() == ks
    assert torch.equal(book.assign(book.embeddings, book.task_ids), book.labels)
    for t in book.tasks:
        labels = book.labels[book.task_ids == t]
        assert sorted(labels.unique().tolist()) == list(range(book.num_tokens(t)))
    sel = book.selection
    assert sel["K"] == AUTO and sel["K_max"] == 4 and sel["features"] == AUTO
    assert {int(t): r["k"] for t, r in sel["tasks"].items()} == dict(zip(book.tasks, ks))
    json.dumps(sel)  # JSON data
    assert "K=" in repr(book)


def test_auto_book_judges_every_space_at_its_own_k(auto_book):
    for t in auto_book.tasks:
        rec = auto_book.selection["tasks"][str(t)]
        table = rec["features"]["scores"]
        for entry in table.values():
            sil = {int(k): v for k, v in entry["silhouette"].items()}
            assert sorted(sil) == [2, 3, 4]
            assert entry["k"] == parsimonious_k(sil)
            assert entry["gain"] == pytest.approx(sil[entry["k"]]["silhouette"] - entry["reference"])
        best = max(v["gain"] for v in table.values())
        chosen = table[rec["features"]["chosen"]]
        assert chosen["gain"] == best and rec["parsimonious_k"] == chosen["k"]
        # the split steps start from the chosen space's own k
        taken = [step["k"] for step in rec["splits"] if step["taken"]]
        assert taken == list(range(chosen["k"] + 1, rec["k"] + 1))
        assert rec["k"] == auto_book.num_tokens(t)


def test_auto_finds_the_three_modes_where_the_gripper_outliers_fooled_the_old_rule():
    """spatial cylinder_to_plate, 30 demos: the old rule (features by the best gain at any k,
    then the largest silhouette) chose K=6 in ee+gripper/balanced on these demos (NMI 0.76
    on the full suite's): a few demos' gripper values split off small clusters and the
    silhouette creeps up to K_max there."""
    ds = generate_demos("spatial", demos_per_task=30, seed=0, progress=False, tasks=[3])
    book = fit_tokens(ds, K=AUTO, features=AUTO, seed=0)
    rec = book.selection["tasks"]["3"]
    creeping = rec["features"]["scores"]["ee+gripper/balanced"]["silhouette"]
    assert max(creeping, key=lambda k: creeping[k]["silhouette"]) == "6"  # the old trap
    assert book.num_tokens(3) == 3
    assert cluster_quality(book, ds)["mean"]["nmi"] == pytest.approx(1.0)


def test_auto_book_is_deterministic_and_seeded(spatial, auto_book):
    again = fit_tokens(spatial, K=AUTO, features=AUTO, K_max=4, seed=0)
    assert again == auto_book and again.selection == auto_book.selection


def test_auto_book_round_trips_through_save_and_load(tmp_path, spatial, auto_book):
    path = auto_book.save(tmp_path / "auto.pt")
    loaded = TokenBook.load(path)
    assert loaded == auto_book and loaded.selection == auto_book.selection
    assert torch.equal(loaded.token_mask(), auto_book.token_mask())
    assert [loaded.num_tokens(t) for t in loaded.tasks] == [auto_book.num_tokens(t) for t in auto_book.tasks]
    # the per-task feature weights travel in the encoder state: new trajectories embed alike
    enc = book_encoder(loaded)
    assert torch.equal(loaded.assign(enc(spatial.td), spatial.td["task_id"]), auto_book.labels)
    fresh = StatePathEncoder()
    TokenBook.load(path, encoder=fresh)
    for t in loaded.tasks:
        chosen = loaded.selection["tasks"][str(t)]["features"]
        weights = fresh.task_feature_weights(t)
        assert weights is None or weights == chosen["weights"]
    # a state whose per-task weights do not fit the normaliser is refused
    state = loaded.encoder_state["normalizer"]
    bad = {"tasks": state["tasks"], "stats": [dict(s, task_weight=torch.ones(3)) for s in state["stats"]]}
    with pytest.raises(ValueError, match="per-task weights of shape \\(3,\\)"):
        TaskNormalizer(groups=[0] * state["stats"][0]["mean"].numel()).load_state(bad)


def test_features_auto_recovers_modes_on_the_held_out_push(held_out):
    """Object paths alike in every mode: the auto features keep what tells the modes apart."""
    default = cluster_quality(fit_tokens(held_out, K=3, seed=0), held_out)["mean"]["nmi"]
    book = fit_tokens(held_out, K=3, features=AUTO, seed=0)
    auto = cluster_quality(book, held_out)["mean"]["nmi"]
    chosen = book.selection["tasks"]["0"]["features"]["chosen"]
    assert "objects" not in chosen.split("/")[0], chosen
    assert auto >= 0.8 and auto > default, (auto, default)


def test_encoder_task_feature_weights_api(spatial):
    enc = StatePathEncoder(num_points=8).fit(spatial.td)
    groups = enc.feature_groups()
    assert [g.numel() for g in groups.values()] == [24, 8, 96]
    base = enc(spatial.td)
    enc.set_task_feature_weights(1, {"objects": 0.0, "gripper": 2.0})
    out = enc(spatial.td)
    rows = spatial.td["task_id"] == 1
    assert torch.equal(out[~rows], base[~rows])
    assert bool((out[rows][:, 32:] == 0).all())
    assert torch.allclose(out[rows][:, 24:32], 2 * base[rows][:, 24:32])
    assert enc.task_feature_weights(1) == {"ee": 1.0, "gripper": 2.0, "objects": 0.0}
    assert enc.task_feature_weights(0) is None
    with pytest.raises(ValueError, match="name no included feature"):
        enc.set_task_feature_weights(0, {"wrist": 1.0})
    with pytest.raises(ValueError, match="drop every block"):
        enc.set_task_feature_weights(0, {"ee": 0.0, "gripper": 0.0, "objects": 0.0})
    with pytest.raises(ValueError, match="must be >= 0"):
        enc.set_task_feature_weights(0, {"ee": -1.0})
    enc.set_task_feature_weights(1, None)
    assert torch.equal(enc(spatial.td), base)
    enc.set_task_feature_weights(1, {"objects": 0.0})
    enc.fit(spatial.td)  # refitting clears the weights
    assert enc.task_feature_weights(1) is None


# -- the held-out suite ---------------------------------------------------------------------
def test_held_out_suite_is_separate_and_its_experts_succeed(held_out):
    assert "held_out" in HELD_OUT_SUITES and "held_out" not in SUITES
    task = get_suite("held_out").tasks[0]
    assert isinstance(task, ApproachPushTask) and task.modes == ("over", "left", "right")
    assert bool(held_out.td["success"].all())
    assert sorted(held_out.td["mode"].unique().tolist()) == [0, 1, 2]
    # the objects move alike in every mode: the pushed cube travels as far whatever the mode
    td = held_out.td
    ends = td["steps", "object_pos"][torch.arange(len(held_out)), td["length"], 0]
    shift = (ends - td["steps", "object_pos"][:, 0, 0])[:, :2].norm(dim=-1)
    assert bool((shift > 0.15).all())
    assert np.allclose([float(shift[td["mode"] == m].mean()) for m in range(3)],
                       float(shift.mean()), atol=0.05)


# -- the embedded suites at the benchmark's size ---------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("suite", list(SUITES))
def test_auto_stays_at_the_nmi_of_k3_on_every_embedded_suite(suite):
    """benchmarks/auto_tokens.py's target: within 0.02 of the oracle K=3 (30 demos per task)."""
    ds = generate_demos(suite, demos_per_task=30, seed=0, progress=False)
    scored = nmi_against_modes(ds, {"K=3": {"K": 3}, "auto": {"K": AUTO, "features": AUTO}}, seed=0)
    assert scored["auto"]["nmi"] >= scored["K=3"]["nmi"] - 0.02, (
        suite, scored["auto"]["nmi"], scored["K=3"]["nmi"])
