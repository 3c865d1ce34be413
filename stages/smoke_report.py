"""Scores a `smoke_train` checkpoint on its dataset: the last stage of `smoke`."""

from __future__ import annotations

from pipeline.program import Input, Program, StageContext

PROGRAM = Program(
    name="smoke_report",
    output_kind="report",
    inputs={"model": Input("checkpoint", "trained weights (model.safetensors)"),
            "data": Input("dataset", "data.safetensors with x and y")},
    doc="Writes report.json with the model's mean squared error on the dataset.",
)


def main(ctx: StageContext) -> dict:
    from safetensors.torch import load_file

    from artifacts.atomic import write_json
    from base.errors import UserError

    if not ctx.is_rank0:
        return {}
    data = load_file(ctx.inputs["data"].file("data.safetensors"))
    weights_path = ctx.inputs["model"].file("model.safetensors")
    if not weights_path.is_file():
        raise UserError(f"{weights_path}: the model input has no model.safetensors")
    weights = load_file(weights_path)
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
