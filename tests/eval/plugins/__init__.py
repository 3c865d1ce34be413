"""Test-only stage programs that commit prebuilt folders (the session's caches and model) as artifacts, so the eval stages can run through the engine without rebuilding them.
Each copies the folder named by its `src` param into its output, and nothing else."""

from __future__ import annotations

import shutil
from pathlib import Path

from pipeline.program import Param, Program, StageContext


def copy_program(name: str, kind: str) -> Program:
    return Program(name=name, output_kind=kind, params={"src": Param(str, "", "folder to commit")})


def copy_main(ctx: StageContext) -> dict:
    if ctx.is_rank0:
        shutil.copytree(Path(ctx.params["src"]), ctx.out_dir, dirs_exist_ok=True)
    return {}
