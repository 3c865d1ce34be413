"""Records the cycle collector's state before and after its first progress record."""

from __future__ import annotations

import gc

from pipeline.program import Program, StageContext

PROGRAM = Program(name="t_collector", output_kind="dataset")


def main(ctx: StageContext) -> dict:
    from artifacts.atomic import write_json

    before = {"enabled": gc.isenabled(), "frozen": gc.get_freeze_count()}
    ctx.progress(0, 1, "items")
    after = {"enabled": gc.isenabled(), "frozen": gc.get_freeze_count()}
    write_json(ctx.out_dir / "collector.json", {"before": before, "after": after})
    return {}
