"""Session fixtures shared by the torchrun tests: one reference run, one killed run."""

from __future__ import annotations

import pytest

from .jobs import Job


@pytest.fixture(scope="session")
def reference(tmp_path_factory) -> Job:
    """An uninterrupted 2-rank run of BASE."""
    job = Job(tmp_path_factory.mktemp("reference"))
    rc = job.run({})
    assert rc == 0, job.log_text()[-3000:]
    return job


@pytest.fixture(scope="session")
def killed(tmp_path_factory) -> Job:
    """A 2-rank run of BASE SIGKILLed (whole process group) after its first checkpoint."""
    job = Job(tmp_path_factory.mktemp("killed"))
    job.start({"sleep_per_step": 0.15})
    job.wait_for(lambda: bool(job.steps()))
    job.kill_group()
    return job
