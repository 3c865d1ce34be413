import torch

from model import build
from model.analysis import trimot_attention_shares
from model.trimot import plot_attention_shares, vlm_layer_for


def test_layer_pairing_spans_both_depths():
    assert [vlm_layer_for(i, 30, 36) for i in (0, 29)] == [0, 35]
    pairs = [vlm_layer_for(i, 30, 36) for i in range(30)]
    assert pairs == sorted(pairs) and len(set(pairs)) == 30


def test_attention_shares_sum_to_one_and_plot(tiny_cfg, tiny_batch, tmp_path):
    model = build("tiny", variant="tri-mot", seed=0)
    shares = trimot_attention_shares(model, tiny_batch, t=0.5, generator=torch.Generator().manual_seed(0))
    assert len(shares["vlm"]) == tiny_cfg.video.num_layers
    for i in range(tiny_cfg.video.num_layers):
        total = shares["vlm"][i] + shares["video"][i] + shares["action"][i]
        assert abs(total - 1.0) < 1e-5
        assert 0 < shares["vlm"][i] < 1 and 0 < shares["video"][i] < 1
    path = plot_attention_shares(shares, tmp_path / "fig2.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(tmp_path.glob(".*tmp*"))


def test_recorded_weights_cover_all_keys(tiny_batch):
    """The recorded weights cover [VLM | video | action] keys and respect the padding mask."""
    model = build("tiny", variant="tri-mot", seed=0)
    enc = model.encode(tiny_batch)
    x_a = torch.randn(2, 8, 3, generator=torch.Generator().manual_seed(0))
    t = torch.full((2,), 0.5)
    out = model.forward_pass(enc, x_a, t, x_v=enc.x0_video, t_v=t, keep_weights=True)
    plain = model.forward_pass(enc, x_a, t, x_v=enc.x0_video, t_v=t)
    # the analysed pass is the ordinary one: recording weights changes nothing
    assert torch.allclose(out["tri_v"], plain["tri_v"], atol=1e-6)
    run = out["run"]
    p, n, s = run.sizes
    assert run.weights[0].shape[-1] == p + n + s
    pad = ~run.pkv.valid
    assert pad.any()
    # instruction padding receives no attention
    w = run.weights[0][:, :, :, :p]
    assert w.masked_select(pad[:, None, None, :].expand_as(w)).abs().max().item() == 0.0
