import pytest
import torch
import torch.nn as nn

from model import build
from model.cab import CAB
from model.fusion import CIF, GatedFusion, MLPFusion, build_fusion


def _fuse_out(model, batch):
    enc = model.encode(batch)
    g = torch.Generator().manual_seed(0)
    x_a = torch.randn(enc.size, 8, 3, generator=g)
    x_v = torch.randn(enc.x0_video.shape, generator=g)
    t = torch.full((enc.size,), 0.4)
    with torch.no_grad():
        return model.forward_pass(enc, x_a, t, x_v=x_v, t_v=t)


def test_cab_is_identity_at_init(tiny_batch):
    model = build("tiny", seed=0)
    with_cab = _fuse_out(model, tiny_batch)
    cab = model.cab
    model.cab = nn.ModuleDict()
    without = _fuse_out(model, tiny_batch)
    for key in ("fuse_v", "wam_v", "vla_v"):
        assert torch.equal(with_cab[key], without[key])
    model.cab = cab
    with torch.no_grad():
        for block in cab.values():
            block.gate_wam.fill_(0.5)
            block.gate_vla.fill_(0.5)
    changed = _fuse_out(model, tiny_batch)
    assert not torch.allclose(changed["fuse_v"], without["fuse_v"])
    assert not torch.allclose(changed["vla_v"], without["vla_v"])


def test_cab_reads_the_other_stream():
    cab = CAB(16, 16, heads=2, head_dim=8)
    with torch.no_grad():
        cab.gate_wam.fill_(1.0)
    a_w, a_v = torch.randn(2, 8, 16), torch.randn(2, 8, 16)
    o1, v1 = cab(a_w, a_v)
    other = torch.randn(2, 8, 16)
    o2, v2 = cab(a_w, other)
    assert not torch.allclose(o1, o2)
    assert torch.equal(v1, a_v) and torch.equal(v2, other)  # its gate is still zero


def test_fusions_shapes_and_time_conditioning():
    a_w, a_v = torch.randn(2, 8, 16), torch.randn(2, 8, 24)
    t = torch.tensor([0.2, 0.9])
    cif = CIF(16, 24, dim=32, layers=2, heads=2, ffn=64, freq_dim=32)
    z = cif(a_w, a_v, t)
    assert z.shape == (2, 8, 32)
    assert not torch.allclose(cif(a_w, a_v, t.flip(0)), z)
    assert MLPFusion(16, 24, 32, 3)(a_w, a_v, t).shape == (2, 8, 32)
    assert GatedFusion(16, 24, 32)(a_w, a_v, t).shape == (2, 8, 32)
    assert len(CIF(16, 24, 32, 3, 2, 64, 32).blocks) == 3
    mod, width = build_fusion("mean", 16, 16, 32, 2, 2, 64, 32)
    assert width == 16 and torch.equal(mod(a_w, a_w, t), a_w)


def test_cif_time_embeddings():
    """`linear` (default): a D-wide sinusoid and one Linear D -> D; `mlp`: freq_dim sinusoid, 2-layer MLP."""
    a_w, a_v = torch.randn(2, 8, 16), torch.randn(2, 8, 16)
    t = torch.tensor([0.2, 0.9])
    lin, mlp = CIF(16, 16, 32, 2, 2, 64, freq_dim=8), CIF(16, 16, 32, 2, 2, 64, freq_dim=8, time="mlp")
    count = lambda m: sum(p.numel() for p in m.time.parameters())  # noqa: E731
    assert count(lin) == 32 * 32 + 32 and count(mlp) == (8 * 32 + 32) + (32 * 32 + 32)
    for cif in (lin, mlp):
        assert not torch.allclose(cif(a_w, a_v, t.flip(0)), cif(a_w, a_v, t))
    with pytest.raises(ValueError, match="time"):
        CIF(16, 16, 32, 2, 2, 64, freq_dim=8, time="none")


def test_fusion_alternatives_train(tiny_cfg, tiny_batch):
    import dataclasses

    for fusion in ("mlp", "gated"):
        model = build(dataclasses.replace(tiny_cfg, fusion=fusion), seed=0)
        out = model.loss_fuse(tiny_batch, torch.Generator().manual_seed(0))
        out["loss"].backward()
        assert torch.isfinite(out["loss"])
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.fusion.parameters())
