"""A report over a dataset: checks the engine's input-kind validation."""

from __future__ import annotations

from pipeline.program import Input, Program, StageContext

PROGRAM = Program(name="t_report", output_kind="report", inputs={"data": Input("dataset")}, show=("report.txt",))


def main(ctx: StageContext) -> dict:
    from artifacts.atomic import write_text

    write_text(ctx.out_dir / "report.txt", ctx.inputs["data"].file("value.json").read_text())
    return {}
