"""Scores a `smoke_train` checkpoint on its dataset: the last stage of `smoke`."""

from __future__ import annotations

from pipeline.program import Input, Program, StageContext

PROGRAM = Program(
    name="smoke_report",
    output_kind="report",
    inputs={
        "model": Input("checkpoint", "trained weights (model.safetensors)"),
        "data": Input("dataset", "data.safetensors with x and y"),
    },
    doc="Writes report.json with the model's mean squared error on the dataset.",
)


def main(ctx: StageContext) -> dict:
    from artifacts.atomic import write_json
    from artifacts.checkpoint import read_safetensors

    if not ctx.is_rank0:
        return {}
    data = read_safetensors(ctx.inputs["data"].file("data.safetensors"), "dataset")
    weights = read_safetensors(ctx.inputs["model"].file("model.safetensors"), "model weights")
    h = data["x"]
    layers = sorted({k.rsplit(".", 1)[0] for k in weights if k.endswith(".weight")})
    for i, name in enumerate(layers):
        h = h @ weights[f"{name}.weight"].T + weights[f"{name}.bias"]
        if i < len(layers) - 1:
            h = h.relu()
    mse = float(((h - data["y"]) ** 2).mean())
    baseline = float(((data["y"] - data["y"].mean(0)) ** 2).mean())
    report = {"mse": mse, "baseline_mse": baseline, "samples": int(h.shape[0])}
    write_json(ctx.out_dir / "report.json", report)
    return report
