"""VideoEncoder: tiny torch CNNs, tiny randomly initialised transformers models loaded from a
local folder, and frames rendered from the embedded suite.
"""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_extoken.tokens import (
    POOLINGS,
    NotFittedError,
    TokenBook,
    VideoEncoder,
    check_encoder_type,
    fit_tokens,
    module_fingerprint,
    warmup_subset,
)

torch.set_num_threads(1)


def _cnn(seed: int = 0, pool: bool = True) -> nn.Module:
    torch.manual_seed(seed)
    layers = [nn.Conv2d(3, 4, 3, stride=2), nn.ReLU(), nn.Conv2d(4, 6, 3, stride=2)]
    if pool:
        layers += [nn.AdaptiveAvgPool2d(1), nn.Flatten()]
    return nn.Sequential(*layers)


class MeanPixel(nn.Module):
    """Features = the mean of each input channel; records the last input."""

    def forward(self, x):
        self.last_input = x
        return x.mean(dim=(2, 3))


def _video_td(n=4, t=10, size=16, lengths=None, seed=0, tasks=None) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    images = torch.randint(0, 256, (n, t, 3, size, size), dtype=torch.uint8, generator=g)
    lengths = torch.full((n,), t - 1) if lengths is None else torch.as_tensor(lengths)
    mask = torch.arange(t)[None] <= lengths[:, None]
    tasks = torch.zeros(n, dtype=torch.long) if tasks is None else torch.as_tensor(tasks)
    return TensorDict(
        {"task_id": tasks, "length": lengths,
         "steps": TensorDict({"observation": {"image": images}, "mask": mask}, batch_size=[n, t])},
        batch_size=[n],
    )


# -- plain torch modules ------------------------------------------------------------------
def test_poolings_shapes_and_protocol():
    td = _video_td()
    for pooling in POOLINGS:
        enc = VideoEncoder(_cnn(), num_frames=6, pooling=pooling, num_segments=3)
        check_encoder_type(enc)
        emb = enc.fit_transform(td)
        expect = {"mean": 6, "max": 6, "segments": 18, "concat": 36}[pooling]
        assert emb.shape == (4, expect) and enc.embedding_dim == expect
        assert torch.equal(enc(td), emb)
    # feature maps (no global pooling in the model) are averaged over space
    assert VideoEncoder(_cnn(pool=False), num_frames=2, pooling="mean").fit_transform(td).shape == (4, 6)


def test_segments_keep_temporal_order_mean_does_not():
    td = _video_td()
    rev = td.clone()
    rev["steps", "observation", "image"] = td["steps", "observation", "image"].flip(1)
    seg = VideoEncoder(_cnn(), num_frames=4, pooling="segments", num_segments=2)
    mean = VideoEncoder(_cnn(), num_frames=4, pooling="mean")
    assert torch.allclose(mean.descriptors(td), mean.descriptors(rev), atol=1e-6)
    assert not torch.allclose(seg.descriptors(td), seg.descriptors(rev), atol=1e-3)


def test_frame_sampling_follows_the_mask_and_normalisation():
    # frame t is filled with value 10 * t; padding frames hold 255 and must never be read
    n, t = 2, 8
    images = (torch.arange(t) * 10).view(1, t, 1, 1, 1).expand(n, t, 3, 4, 4).clone().to(torch.uint8)
    lengths = torch.tensor([7, 3])
    images[1, 4:] = 255
    td = _video_td(n, t, 4, lengths)
    td["steps", "observation", "image"] = images
    enc = VideoEncoder(MeanPixel(), num_frames=4, pooling="concat", image_size=8,
                       image_mean=(0.0, 0.0, 0.0), image_std=(1.0, 1.0, 1.0))
    f = enc.frame_features(td)[..., 0] * 255
    # evenly spaced over the valid steps, first and last included (rounded)
    assert torch.allclose(f[0], torch.tensor([0.0, 20.0, 50.0, 70.0]), atol=1e-4)
    assert torch.allclose(f[1], torch.tensor([0.0, 10.0, 20.0, 30.0]), atol=1e-4)
    assert enc.model.last_input.shape[-1] == 8  # resized


def test_grayscale_feeds_equal_channels():
    td = _video_td(n=2)
    model = MeanPixel()
    VideoEncoder(model, num_frames=2, grayscale=True, pooling="mean").fit(td)
    x = model.last_input
    assert torch.allclose(x[:, 0], x[:, 1]) and torch.allclose(x[:, 1], x[:, 2])
    plain = {"num_frames": 2, "pooling": "mean", "image_mean": (0.0,) * 3, "image_std": (1.0,) * 3}
    rgb = VideoEncoder(MeanPixel(), **plain).descriptors(td)
    gray = VideoEncoder(MeanPixel(), grayscale=True, **plain).descriptors(td)
    # luma is linear, so the mean of the gray frame is the luma of the channel means
    luma = (rgb * torch.tensor([0.299, 0.587, 0.114], dtype=torch.float64)).sum(1)
    assert torch.allclose(gray, luma[:, None].expand(-1, 3), atol=1e-5)


def test_relative_to_first_removes_what_does_not_move():
    td = _video_td()
    static = td.clone()
    static["steps", "observation", "image"] = td["steps", "observation", "image"][:, :1].expand_as(
        td["steps", "observation", "image"]).clone()
    enc = VideoEncoder(_cnn(), num_frames=4, relative_to_first=True, num_segments=2)
    assert torch.allclose(enc.descriptors(static), torch.zeros(4, 12, dtype=torch.float64), atol=1e-6)
    assert enc.descriptors(td).abs().max() > 1e-3


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"pooling": "attention"}, "Unknown pooling 'attention'; expected one of"),
        ({"num_frames": 0}, "num_frames must be >= 1, got 0"),
        ({"num_frames": 2, "num_segments": 3}, "num_segments must be in \\[1, num_frames=2\\], got 3"),
        ({"num_frames": 1, "pooling": "mean", "relative_to_first": True}, "relative_to_first needs"),
        ({"image_std": (1.0, 0.0, 1.0)}, "image_mean and image_std need 3 channels with std > 0"),
        ({"clip_len": 0}, "clip_len and batch_size must be >= 1"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        VideoEncoder(_cnn(), **kwargs)


def test_bad_inputs():
    td = _video_td()
    enc = VideoEncoder(_cnn(), num_frames=2, num_segments=1)
    with pytest.raises(NotFittedError, match="not fitted"):
        enc(td)
    with pytest.raises(NotFittedError):
        _ = enc.embedding_dim
    with pytest.raises(KeyError, match="expected the image entry"):
        VideoEncoder(_cnn(), image_key=("steps", "pixels")).fit(td)
    flat = td.clone()
    flat["steps", "observation", "image"] = torch.zeros(4, 10, 16, 16, dtype=torch.uint8)
    with pytest.raises(ValueError, match="Expected images of shape \\[N, T, 3, H, W\\]"):
        enc.fit(flat)

    class NaNModel(nn.Module):
        def forward(self, x):
            return torch.full((x.shape[0], 2), float("nan"))

    with pytest.raises(ValueError, match="NaN or infinite features for trajectories \\[0, 1, 2, 3\\]"):
        VideoEncoder(NaNModel(), num_frames=2, num_segments=1).fit(td)

    class Dict(nn.Module):
        def forward(self, x):
            return {"features": x}

    with pytest.raises(TypeError, match="Cannot read features from a model output of type dict"):
        VideoEncoder(Dict(), num_frames=2, num_segments=1).fit(td)
    enc.fit(td)
    with pytest.raises(ValueError, match=r"Unknown task id\(s\) \[3\]"):
        enc(_video_td(tasks=[3, 3, 3, 3]))


def test_fingerprint_guards_the_book(tmp_path):
    td = _video_td(n=6)
    assert module_fingerprint(_cnn(0)) == module_fingerprint(_cnn(0))
    assert module_fingerprint(_cnn(0)) != module_fingerprint(_cnn(1))
    enc = VideoEncoder(_cnn(0), num_frames=4, num_segments=2)
    book = fit_tokens(td, enc, K=2, seed=0)
    path = book.save(tmp_path / "video_book.pt")
    same = VideoEncoder(_cnn(0), num_frames=4, num_segments=2)
    loaded = TokenBook.load(path, encoder=same)
    assert torch.equal(loaded.assign(same(td), td["task_id"]), book.labels)
    with pytest.raises(ValueError, match="model: .*weights"):
        TokenBook.load(path, encoder=VideoEncoder(_cnn(1), num_frames=4, num_segments=2))
    with pytest.raises(ValueError, match="grayscale: False \\(book\\) vs True"):
        TokenBook.load(path, encoder=VideoEncoder(_cnn(0), num_frames=4, num_segments=2, grayscale=True))


# -- transformers models from a local folder ------------------------------------------------
def _tiny_siglip_folder(tmp_path, with_preprocessor=False):
    from transformers import SiglipVisionConfig, SiglipVisionModel

    cfg = SiglipVisionConfig(hidden_size=16, intermediate_size=32, num_hidden_layers=1,
                             num_attention_heads=2, image_size=32, patch_size=8)
    torch.manual_seed(0)
    folder = tmp_path / "tiny_siglip"
    SiglipVisionModel(cfg).save_pretrained(folder)
    if with_preprocessor:
        (folder / "preprocessor_config.json").write_text(
            json.dumps({"image_mean": [0.4, 0.45, 0.5], "image_std": [0.2, 0.25, 0.3]}))
    return folder


def test_siglip_from_local_folder(tmp_path):
    folder = _tiny_siglip_folder(tmp_path, with_preprocessor=True)
    enc = VideoEncoder.from_pretrained(folder, num_frames=4, num_segments=2)
    assert enc.image_size == 32 and enc.pixel_kwarg == "pixel_values"
    assert enc.image_mean == (0.4, 0.45, 0.5) and enc.image_std == (0.2, 0.25, 0.3)
    assert enc.config["model"]["class"] == "transformers.SiglipVisionModel"
    td = _video_td(n=3)
    emb = enc.fit_transform(td)
    assert emb.shape == (3, 2 * 16) and torch.isfinite(emb).all()
    # loaded twice from the same folder: same weights, same config
    assert VideoEncoder.from_pretrained(folder, num_frames=4, num_segments=2).config == enc.config
    # keyword arguments override the folder's defaults
    assert VideoEncoder.from_pretrained(folder, image_size=16).image_size == 16
    with pytest.raises(FileNotFoundError, match="not a local transformers model folder"):
        VideoEncoder.from_pretrained(tmp_path / "google" / "siglip-base-patch16-224")


def test_dual_tower_siglip_uses_its_vision_tower(tmp_path):
    from transformers import SiglipConfig, SiglipModel

    cfg = SiglipConfig(
        text_config={"hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1,
                     "num_attention_heads": 2, "vocab_size": 50, "max_position_embeddings": 8},
        vision_config={"hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1,
                       "num_attention_heads": 2, "image_size": 32, "patch_size": 8},
    )
    SiglipModel(cfg).save_pretrained(tmp_path / "dual")
    enc = VideoEncoder.from_pretrained(tmp_path / "dual", num_frames=2, pooling="mean")
    assert enc.image_size == 32
    assert enc.fit_transform(_video_td(n=2)).shape == (2, 16)


def test_videomae_runs_on_clips(tmp_path):
    from transformers import VideoMAEConfig, VideoMAEModel

    cfg = VideoMAEConfig(image_size=32, patch_size=8, num_frames=4, tubelet_size=2, hidden_size=16,
                         num_hidden_layers=1, num_attention_heads=2, intermediate_size=32)
    torch.manual_seed(0)
    VideoMAEModel(cfg).save_pretrained(tmp_path / "mae")
    enc = VideoEncoder.from_pretrained(tmp_path / "mae", num_frames=3, pooling="concat")
    assert enc.clip_len == 4 and enc.config["clip_len"] == 4
    assert enc.fit_transform(_video_td(n=2, t=20)).shape == (2, 3 * 16)


# -- frames rendered from the embedded suite ------------------------------------------------
@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """Demos with 64x64 frames, rendered in this process: the GL backend is chosen when the
    first renderer is made, so it need not be set before mujoco is imported."""
    from torchrl_extoken.envs import generate_demos

    path = tmp_path_factory.mktemp("rendered") / "spatial"
    return generate_demos("spatial", demos_per_task=4, seed=0, tasks=[0], render=True,
                          progress=False, path=path)


@pytest.mark.rendering
def test_rendered_suite_frames(rendered, tmp_path):
    images = rendered.td["steps", "observation", "image"]
    assert images.shape[0] == 4 and images.shape[2:] == (3, 64, 64) and images.dtype == torch.uint8
    first = images[:, 0].float()
    assert first.std() > 5  # a real scene, not a blank frame
    enc = VideoEncoder(_cnn(), num_frames=6, num_segments=3, grayscale=True)
    book = fit_tokens(rendered, enc, K=2, seed=0)
    assert book.tasks == [0] and book.embedding_dim == 18
    sub = warmup_subset(book, 1, dataset=rendered)
    assert sub.batch_size == (2,) and ("steps", "exploration_token") in sub.keys(True)
    again = fit_tokens(rendered, VideoEncoder(_cnn(), num_frames=6, num_segments=3, grayscale=True),
                       K=2, seed=0)
    assert again == book


@pytest.mark.rendering
def test_rendered_suite_frames_through_siglip(rendered, tmp_path):
    folder = _tiny_siglip_folder(tmp_path)
    enc = VideoEncoder.from_pretrained(folder, num_frames=4, num_segments=2, grayscale=True)
    book = fit_tokens(rendered, enc, K=2, seed=0)
    path = book.save(tmp_path / "book.pt")
    fresh = VideoEncoder.from_pretrained(folder, num_frames=4, num_segments=2, grayscale=True)
    loaded = TokenBook.load(path, encoder=fresh)
    assert torch.equal(loaded.assign(fresh(rendered.td), rendered.td["task_id"]), book.labels)
