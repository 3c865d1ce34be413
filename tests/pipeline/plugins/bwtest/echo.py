"""Writes its params (and its input's value) to value.json; can be told to fail."""

from __future__ import annotations

import json
import time

from base.errors import UserError
from pipeline.program import Input, Param, Program, StageContext

PROGRAM = Program(
    name="t_echo",
    output_kind="dataset",
    inputs={"src": Input("dataset", optional=True)},
    params={
        "value": Param(int, 1),
        "scale": Param(float, 1.0),
        "label": Param(str, "x"),
        "fail": Param(bool, False),
        "sleep": Param(float, 0.0),
    },
)


def main(ctx: StageContext) -> dict:
    from artifacts.atomic import write_json
    from bwtest.helper import describe

    if ctx.params["fail"]:
        raise UserError(f"stage {ctx.stage} was told to fail")
    time.sleep(ctx.params["sleep"])
    upstream = None
    if "src" in ctx.inputs:
        upstream = json.loads(ctx.inputs["src"].file("value.json").read_text())
    record = {
        **describe(ctx.params["value"]),
        "label": ctx.params["label"],
        "scale": ctx.params["scale"],
        "upstream": upstream,
    }
    write_json(ctx.out_dir / "value.json", record)
    write_json(ctx.run_dir / "timing.json", {"t": time.time()})
    return {"value": ctx.params["value"]}
