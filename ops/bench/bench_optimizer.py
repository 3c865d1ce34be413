"""Benchmark: one AdamW step of a training stage, per-tensor loop against multi-tensor.

    python -m ops.bench.bench_optimizer [--configs tiny,small] [--variant vla-only] [--pairs 30]

The trainer builds AdamW with `foreach=True` (training/optim.py), which makes the
per-tensor loop's bits (tests/training/test_units.py) and which torch picks by itself on
GPUs only. Each round times one `optimizer.step()` over the trainable parameters of the
named variant (gradients fixed, random) with the loop (`foreach=False`, torch's CPU
default), the multi-tensor update, and torch's fused CPU kernel, which does not make the
same bits and is listed as the floor of what the update can cost. Beside it, one whole
training step (forward, backward, the multi-tensor update) at batch 4 says what share of
a step the update is. One intra-op thread; paired, interleaved rounds (base/timing.py).
Prints the machine and its load.
"""

from __future__ import annotations

import argparse
import platform


def bench(name: str, variant: str, pairs: int) -> str:
    """One table row: the three updates and a training step of config `name`, paired."""
    import torch

    import model
    from base.timing import paired
    from training.optim import param_groups

    cfg = model.with_variant(model.get_config(name), variant)
    net = model.build(cfg, seed=0)
    params = [q for q in net.parameters() if q.requires_grad]
    gen = torch.Generator().manual_seed(0)
    for q in params:
        q.grad = torch.randn(q.shape, generator=gen) * 1e-3
    optimizers = {
        kind: torch.optim.AdamW(param_groups(net, 0.01), lr=1e-6, **kw)
        for kind, kw in (("loop", {"foreach": False}), ("foreach", {"foreach": True}), ("fused", {"fused": True}))
    }
    batch = model.random_batch(cfg, 4, torch.Generator().manual_seed(1))
    stage = {"vla-only": "vla", "wam-only": "wam"}.get(variant, "fuse")

    def train_step():
        net.loss(stage, batch, torch.Generator().manual_seed(2))["loss"].backward()
        optimizers["foreach"].step()

    variants = {kind: opt.step for kind, opt in optimizers.items()}
    variants["step"] = train_step
    result = paired(variants, pairs=pairs, warmup=3).cpu()
    ms = {k: 1e3 * result.median(k) for k in variants}
    return (
        f"| {name} | {len(params)} | {sum(q.numel() for q in params):,} | {ms['loop']:.2f} | {ms['foreach']:.2f} "
        f"| {ms['fused']:.2f} | {result.ratio('foreach', 'loop').text()} | {ms['step']:.1f} |"
    )


def main() -> None:
    import torch

    from base.timing import load_note

    ap = argparse.ArgumentParser()
    ap.add_argument("--configs", default="tiny,small")
    ap.add_argument("--variant", default="vla-only")
    ap.add_argument("--pairs", type=int, default=30)
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, 1 thread")
    print(
        "| config | tensors | parameters | loop (ms) | multi-tensor (ms) | fused, other bits (ms) "
        "| multi-tensor / loop | training step (ms) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name in args.configs.split(","):
        print(bench(name, args.variant, args.pairs))
    print(load_note().text())


if __name__ == "__main__":
    main()
