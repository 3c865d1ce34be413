"""Stage 3 with frozen branches: what no trainable parameter feeds runs outside autograd,
and the loss and the trainable gradients are those of the plain graph, bit for bit."""

from __future__ import annotations

import dataclasses

import pytest
import torch

import model
from model.counters import attention_backward_flops, attention_flops, count_flops
from model.freeze import coordination_modules, trainable_parameters


def _net(config: str, variant: str, mask: str, mode: str = "frozen"):
    cfg = dataclasses.replace(model.with_variant(model.get_config(config), variant), mask=mask)
    net = model.build(cfg, seed=0)
    trainable_parameters(net, mode)
    with torch.no_grad():  # CAB starts as the identity (zero gates): open it, so its weights get gradients
        for block in (net.cab or {}).values():
            block.gate_wam.fill_(0.5)
            block.gate_vla.fill_(-0.5)
    return net


def _loss_and_grads(net, batch):
    out = net.loss("fuse", batch, torch.Generator().manual_seed(1))
    out["loss"].backward()
    grads = {n: p.grad.clone() for n, p in net.named_parameters() if p.grad is not None}
    net.zero_grad(set_to_none=True)
    return out["loss"].detach(), grads


CASES = [("tiny", v, m) for v in ("brainwam", "cab-only", "cif-only") for m in ("prefix", "bidirectional")]
CASES += [("small", "brainwam", m) for m in ("prefix", "bidirectional")]


@pytest.mark.parametrize(("config", "variant", "mask"), CASES)
def test_frozen_path_gives_the_plain_graphs_loss_and_gradients_exactly(config, variant, mask):
    net = _net(config, variant, mask)
    batch = model.random_batch(net.cfg, 2, torch.Generator().manual_seed(0))
    assert net._branches_frozen() == "plain"
    fast_loss, fast = _loss_and_grads(net, batch)
    net.skip_frozen_graph = False
    plain_loss, plain = _loss_and_grads(net, batch)
    assert torch.equal(fast_loss, plain_loss)
    trainable = {n for n, p in net.named_parameters() if p.requires_grad}
    assert fast.keys() == plain.keys() == trainable
    assert {id(p) for m in coordination_modules(net) for p in m.parameters()} == {
        id(p) for p in net.parameters() if p.requires_grad
    }
    for name in plain:
        assert torch.equal(fast[name], plain[name]), name
    if variant != "cif-only":  # the gradients compared are not all zero
        assert any(bool(g.abs().sum() > 0) for n, g in fast.items() if n.startswith("cab."))


def _record_modes(net):
    """(module label, layer) -> (grad enabled, inference mode) at each call, via forward hooks."""
    seen: dict = {}

    def hook(label, i):
        def record(*_):
            seen.setdefault((label, i), set()).add((torch.is_grad_enabled(), torch.is_inference_mode_enabled()))

        return record

    for i, blk in enumerate(net.video.dit.blocks):
        blk.attn1.to_k.register_forward_hook(hook("video", i))
    for i, layer in enumerate(net.vlm.lm.layers):
        layer.self_attn.k_proj.register_forward_hook(hook("vlm", i))
    for label, expert in (("wam_expert", net.video.expert), ("vla_expert", net.vlm.expert)):
        for i, layer in enumerate(expert.layers):
            layer.ffn.register_forward_hook(hook(label, i))
    for key, block in net.cab.items():
        block.register_forward_hook(hook("cab", int(key)))
    return seen


@pytest.mark.parametrize("mask", ["prefix", "bidirectional"])
def test_frozen_parts_run_without_autograd_up_to_the_first_cab(mask):
    net = _net("small", "brainwam", mask)  # CAB after layers 1 and 2 of 4
    first = min(net.cfg.cab_layers)
    seen = _record_modes(net)
    net.loss("fuse", model.random_batch(net.cfg, 1, torch.Generator().manual_seed(0)))
    depth = net.cfg.video.num_layers
    for i in range(depth):
        after = i > first
        for label in ("wam_expert", "vla_expert"):
            # on the path from CAB to the loss: in the graph (its frozen weights get no grad)
            assert seen[(label, i)] == {(after, False)}, (label, i)
        for label in ("video", "vlm"):
            if mask == "prefix":  # the backbones never read the action tokens: a pass of their own
                assert seen[(label, i)] == {(False, True)}, (label, i)
            else:  # they read the experts' keys, so after the first CAB they carry its output
                assert seen[(label, i)] == {(after, False)}, (label, i)
    for i in net.cfg.cab_layers:
        assert seen[("cab", i)] == {(True, False)}


@pytest.mark.parametrize("skip", [True, False])
def test_plain_graph_when_not_frozen_or_switched_off(skip):
    """Full fine-tuning, or the switch off: every layer runs under autograd as before."""
    net = _net("small", "brainwam", "prefix", mode="full" if skip else "frozen")
    net.skip_frozen_graph = skip
    assert net._branches_frozen() is None
    seen = _record_modes(net)
    net.loss("fuse", model.random_batch(net.cfg, 1, torch.Generator().manual_seed(0)))
    assert set().union(*seen.values()) == {(True, False)}


def test_a_branch_parameter_that_requires_grad_turns_the_frozen_path_off():
    net = _net("tiny", "brainwam", "prefix")
    weight = net.video.dit.blocks[0].attn1.to_k.weight
    weight.requires_grad_(True)
    assert net._branches_frozen() is None
    net.loss("fuse", model.random_batch(net.cfg, 2, torch.Generator().manual_seed(0)))["loss"].backward()
    assert weight.grad is not None and bool(weight.grad.abs().sum() > 0)


def test_attention_flops_are_counted_forward_and_backward():
    g = torch.Generator().manual_seed(0)
    q = torch.randn(2, 4, 9, 16, generator=g, requires_grad=True)
    k = torch.randn(2, 4, 30, 16, generator=g, requires_grad=True)
    v = torch.randn(2, 4, 30, 16, generator=g, requires_grad=True)

    def step():
        torch.nn.functional.scaled_dot_product_attention(q, k, v).sum().backward()

    _, total, per_op = count_flops(step)
    b, h, s, t, d, dv = 2, 4, 9, 30, 16, 16
    assert attention_flops(q.shape, k.shape, v.shape) == 2 * b * h * s * t * (d + dv)
    assert attention_backward_flops(q.shape, k.shape, v.shape) == 2 * b * h * s * t * (3 * d + 2 * dv)
    assert per_op == {
        "aten._scaled_dot_product_flash_attention_for_cpu": 2 * b * h * s * t * (d + dv),
        "aten._scaled_dot_product_flash_attention_for_cpu_backward": 2 * b * h * s * t * (3 * d + 2 * dv),
    }
    assert total == sum(per_op.values())
