"""A synthetic regression dataset (y = W·x + noise): the first stage of the `smoke`
spec, which checks an installation or a cluster end to end in a minute."""

from __future__ import annotations

from pipeline.program import Param, Program, StageContext

PROGRAM = Program(
    name="smoke_data",
    output_kind="dataset",
    params={
        "samples": Param(int, 512, "number of (x, y) pairs"),
        "features": Param(int, 16, "input width"),
        "targets": Param(int, 4, "output width"),
        "noise": Param(float, 0.01, "std of the additive noise"),
    },
    doc="Writes data.safetensors with float32 tensors x [N, F] and y [N, T].",
)


def main(ctx: StageContext) -> dict:
    import torch
    from safetensors.torch import save

    from artifacts.atomic import write_bytes

    if not ctx.is_rank0:
        return {}
    p = ctx.params
    g = torch.Generator().manual_seed(ctx.seed)
    w = torch.randn(p["features"], p["targets"], generator=g)
    x = torch.randn(p["samples"], p["features"], generator=g)
    y = x @ w + p["noise"] * torch.randn(p["samples"], p["targets"], generator=g)
    write_bytes(ctx.out_dir / "data.safetensors", save({"x": x, "y": y}))
    return {"samples": p["samples"], "y_std": float(y.std())}
