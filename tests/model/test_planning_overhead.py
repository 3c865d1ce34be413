"""Planning's per-operator savings compute the same values as the plain operators, and
FLOP counting includes the CPU attention kernel."""

import torch
from torch.utils.flop_counter import FlopCounterMode

from model import build
from model.attention import attend
from model.counters import attention_flops, count_flops
from model.expert import FUSE_MAX_NUMEL, ExpertLayer, TimeEmbedding
from model.qwen_branch import rope_pair
from model.wan_branch import wan_rope, wan_rope_pair


def test_the_cached_sinusoid_is_diffusers_bit_for_bit():
    emb = TimeEmbedding(32, 16)
    t = torch.tensor([0.0, 0.37, 1.0, 0.999]) * 1000.0
    assert torch.equal(emb.sinusoid(t), emb.proj(t))
    assert torch.equal(emb.sinusoid(t), emb.proj(t))  # the second call reads the cached frequencies


def test_joined_rotations_equal_the_separate_ones():
    g = torch.Generator().manual_seed(0)
    q, k = torch.randn(2, 4, 9, 16, generator=g), torch.randn(2, 4, 9, 16, generator=g)
    cos, sin = torch.randn(1, 1, 9, 16, generator=g), torch.randn(1, 1, 9, 16, generator=g)
    a, b = wan_rope_pair(q, k, cos[..., 0::2], sin[..., 1::2])
    assert torch.equal(a, wan_rope(q, cos, sin)) and torch.equal(b, wan_rope(k, cos, sin))
    from transformers.models.qwen3_vl.modeling_qwen3_vl import apply_rotary_pos_emb

    kv = torch.randn(2, 2, 9, 16, generator=g)  # GQA: fewer key heads
    c2, s2 = torch.randn(2, 9, 16, generator=g), torch.randn(2, 9, 16, generator=g)
    ref_q, ref_k = apply_rotary_pos_emb(q, kv, c2, s2)
    got_q, got_k = rope_pair(q, kv, c2.unsqueeze(1), s2.unsqueeze(1))
    assert torch.equal(got_q, ref_q) and torch.equal(got_k, ref_k)


def test_fused_projections_follow_weight_updates(tiny_cfg):
    from model.brainwam import wam_geometry

    layer = ExpertLayer(wam_geometry(tiny_cfg))
    x = torch.randn(1, 9, tiny_cfg.expert.width, generator=torch.Generator().manual_seed(1))
    plain = (layer.to_q(x), layer.to_k(x), layer.to_v(x))
    with torch.inference_mode():
        fused = layer.project_qkv(x)
    assert layer._fused is not None and all(torch.allclose(a, b, atol=1e-6) for a, b in zip(fused, plain))
    with torch.no_grad():
        layer.to_k.weight.mul_(2.0)  # an optimizer step, in place
    with torch.inference_mode():
        again = layer.project_qkv(x)
    assert torch.allclose(again[1], layer.to_k(x), atol=1e-6) and not torch.allclose(again[1], fused[1])
    out = layer.project_qkv(x)  # with autograd: the three Linears
    assert out[0].requires_grad and out[0].grad_fn is not None
    assert sum(m.weight.numel() for m in (layer.to_q, layer.to_k, layer.to_v)) <= FUSE_MAX_NUMEL


def test_plans_match_after_weights_change_in_place(tiny_batch):
    """A plan after an in-place weight change (a training step) reads the new weights,
    exactly as a freshly built model with those weights does."""
    a, b = build("tiny", seed=0).eval(), build("tiny", seed=0).eval()
    a.plan(tiny_batch)  # builds a's fused weights
    with torch.no_grad():
        for m in (a, b):
            for p in m.vlm.expert.parameters():
                p.add_(0.01)
    c = build("tiny", seed=0).eval()
    c.load_state_dict(b.state_dict())
    gen = lambda: torch.Generator().manual_seed(5)  # noqa: E731
    assert torch.equal(
        a.plan(tiny_batch, generator=gen())["trajectory"], c.plan(tiny_batch, generator=gen())["trajectory"]
    )


def test_attention_flops_are_counted_on_the_cpu():
    g = torch.Generator().manual_seed(0)
    q, k, v = (
        torch.randn(1, 2, 9, 16, generator=g),
        torch.randn(1, 2, 33, 16, generator=g),
        torch.randn(1, 2, 33, 16, generator=g),
    )
    _, total, per_op = count_flops(lambda: attend(q, k, v))
    assert total == attention_flops(q.shape, k.shape, v.shape) == 4 * 1 * 2 * 9 * 33 * 16
    plain = FlopCounterMode(display=False)
    with plain:
        attend(q, k, v)
    assert plain.get_total_flops() < total  # what torch's own table misses on the CPU
    assert any("attention" in op for op in per_op)
