"""A test-only stage program that commits a prebuilt latent cache folder as an artifact,
so the training stages run through the engine without rebuilding the cache."""

from __future__ import annotations

import shutil
from pathlib import Path

from pipeline.program import Param, Program, StageContext

PROGRAM = Program(
    name="t_train_cache", output_kind="latent-cache", params={"src": Param(str, "", "latent cache folder to commit")}
)


def main(ctx: StageContext) -> dict:
    if ctx.is_rank0:
        shutil.copytree(Path(ctx.params["src"]), ctx.out_dir, dirs_exist_ok=True)
    return {}
