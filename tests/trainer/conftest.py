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
    """A 2-rank run of BASE SIGKILLed (whole process group) while both ranks hold at the
    start of step 5: step 3 is committed, step 4 was computed and is lost."""
    job = Job(tmp_path_factory.mktemp("killed"))
    job.start(job.hold(5))
    job.wait_held(5)
    job.kill_group()
    return job
