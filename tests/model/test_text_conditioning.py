"""The WAM's text conditioning: the DiT's cross-attention reads the cached umT5 features."""

import pytest
import torch

from base.errors import UserError
from drive.cache.text import load_text_encoder
from model import build, get_config, random_batch, validate_batch
from model.batch import INSTRUCTIONS, encode_instruction


def _velocities(model, batch):
    """(video velocity, WAM action velocity) of one pass with fixed inputs."""
    enc = model.encode(batch)
    b = enc.size
    g = torch.Generator().manual_seed(5)
    x_a = torch.randn(b, model.cfg.horizon, model.cfg.data.pose_dim, generator=g)
    t = torch.full((b,), 0.6)
    with torch.no_grad():
        out = model.forward_pass(enc, x_a, t, x_v=enc.x0_video, t_v=t, streams=("wam",), couple=False, want_video=True)
    return out["video_v"], out["wam_v"]


@pytest.fixture(scope="module")
def wam():
    return build("tiny", variant="wam-only", seed=0).eval()


def test_changing_the_text_features_changes_the_video_velocity(wam, tiny_batch):
    video, action = _velocities(wam, tiny_batch)
    other = dict(tiny_batch)
    feats = tiny_batch["text_features"].clone()
    n = int((feats[1].abs().sum(-1) > 0).sum())
    feats[1, :n] = torch.randn(n, feats.shape[-1], generator=torch.Generator().manual_seed(1))
    other["text_features"] = feats
    video2, action2 = _velocities(wam, other)
    assert torch.equal(video2[0], video[0]) and torch.equal(action2[0], action[0])  # row 0 untouched
    assert (video2[1] - video[1]).abs().max() > 1e-4
    # The action expert attends to the video's keys, which the text now shapes from layer 2 on.
    assert (action2[1] - action[1]).abs().max() > 1e-6


def test_the_wam_reads_the_features_not_the_instruction_bytes(wam, tiny_batch):
    video, action = _velocities(wam, tiny_batch)
    other = dict(tiny_batch)
    other["instruction"] = torch.stack([encode_instruction(INSTRUCTIONS[-1])] * tiny_batch["instruction"].shape[0])
    video2, action2 = _velocities(wam, other)
    assert torch.equal(video, video2) and torch.equal(action, action2)
    assert not any(name.startswith("video.text_embed") for name, _ in wam.named_parameters())


def test_the_features_are_part_of_the_batch_contract(tiny_cfg, tiny_batch):
    assert tiny_batch["text_features"].shape == (2, tiny_cfg.data.text_len, tiny_cfg.video.text_dim)
    missing = {k: v for k, v in tiny_batch.items() if k != "text_features"}
    with pytest.raises(UserError, match="missing key 'text_features'"):
        validate_batch(missing, tiny_cfg)
    wrong = {**tiny_batch, "text_features": tiny_batch["text_features"][:, :, :16]}
    with pytest.raises(UserError, match=r"key 'text_features' has shape \(2, 64, 16\), expected \[B, 64, 32\]"):
        validate_batch(wrong, tiny_cfg)
    # Rows with one instruction share its features; padding past the text's tokens is zero.
    b = random_batch(tiny_cfg, 8, torch.Generator().manual_seed(3))
    for i in range(8):
        for j in range(8):
            if torch.equal(b["instruction"][i], b["instruction"][j]):
                assert torch.equal(b["text_features"][i], b["text_features"][j])
        n = int((b["instruction"][i] != 0).sum()) + 1
        assert b["text_features"][i, n:].abs().sum() == 0


def test_the_cache_encoder_feeds_the_dit_and_the_stage_loss_trains_its_text_projection(tiny_cfg, tiny_batch):
    """Features from the umT5 the latent cache uses (drive/cache/text.py) fit the model."""
    encoder = load_text_encoder(None, get_config("tiny").data)
    texts = [bytes(r.tolist()).rstrip(b"\0").decode() for r in tiny_batch["instruction"]]
    feats, _ = encoder.encode(texts)
    batch = {**tiny_batch, "text_features": feats}
    validate_batch(batch, tiny_cfg)
    model = build("tiny", variant="wam-only", seed=0)
    out = model.loss("wam", batch, torch.Generator().manual_seed(0))
    out["loss"].backward()
    proj = model.video.dit.condition_embedder.text_embedder
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in proj.parameters())


def test_paper_text_shape_is_umt5_xxl_at_wans_length():
    cfg = get_config("paper")
    assert (cfg.data.text_len, cfg.video.text_dim) == (512, 4096)
