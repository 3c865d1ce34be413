"""Executors run one attempt of one stage; the engine decides what and when."""

from pipeline.executors.base import Executor, StageJob
from pipeline.executors.local import LocalExecutor


def make_executor(name: str) -> Executor:
    if name == "local":
        return LocalExecutor()
    if name == "slurm":
        from pipeline.executors.slurm import SrunExecutor

        return SrunExecutor()
    from base.errors import UserError

    raise UserError(f"--executor {name!r}: unknown executor (known: local, slurm)")


__all__ = ["Executor", "StageJob", "LocalExecutor", "make_executor"]
