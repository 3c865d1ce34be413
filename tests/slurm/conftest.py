"""Slurm tests need a running controller: without one they skip with the reason, unless
BRAINWAM_REQUIRE_SLURM=1 (set by .ci/run), which turns the skip into a failure.

`bash ops/slurm/local-slurm.sh start` brings up a single-node Slurm; its config is used
when SLURM_CONF is not set."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import REPO, Result

PLUGINS = Path(__file__).parent / "plugins"
LOCAL_CONF = Path(os.environ.get("BRAINWAM_SLURM_DIR", "/tmp/brainwam-slurm")) / "slurm.conf"
PLUGIN_ENV = {"PYTHONPATH": f"{PLUGINS}:{REPO}", "BRAINWAM_PROGRAMS": "t_gated_train=bwslurm.gated"}


@pytest.fixture(scope="session")
def slurm():
    """A Slurm controller that answers, or a skip (a failure when it is required)."""
    from pipeline.executors.slurm import slurm_unavailable

    if "SLURM_CONF" not in os.environ and LOCAL_CONF.is_file():
        os.environ["SLURM_CONF"] = str(LOCAL_CONF)
    why = slurm_unavailable()
    if why:
        if os.environ.get("BRAINWAM_REQUIRE_SLURM") == "1":
            pytest.fail(f"BRAINWAM_REQUIRE_SLURM=1 but {why}")
        pytest.skip(f"{why} (start one: bash ops/slurm/local-slurm.sh start)")
    return os.environ.get("SLURM_CONF")


def brainwam(*args, timeout: float = 300, **popen) -> subprocess.Popen:
    """`python -m pipeline.cli ARGS` as a real process (stdout/stderr piped)."""
    return subprocess.Popen(
        [sys.executable, "-m", "pipeline.cli", *map(str, args)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **PLUGIN_ENV},
        **popen,
    )


def finish(proc: subprocess.Popen, timeout: float = 300) -> Result:
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"timed out; stderr:\n{err}") from None
    return Result(proc.returncode, out, err)


def run(*args, timeout: float = 300) -> Result:
    return finish(brainwam(*args), timeout)


def show(store: Path, ref: str) -> dict:
    res = run("show", ref, "--store", store, "--json")
    assert res.rc == 0, res.err
    return json.loads(res.out)


def wait_for(what: str, predicate, timeout: float = 180, poll: float = 0.2, proc=None):
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"ended before {what}: {proc.communicate()}")
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(poll)


def running_jobs() -> set[str]:
    out = subprocess.run(["squeue", "-h", "-t", "RUNNING", "-o", "%j"], capture_output=True, text=True, timeout=30)
    return set(out.stdout.split())


def job_id_of(name: str) -> str | None:
    out = subprocess.run(["squeue", "-h", "-n", name, "-o", "%i"], capture_output=True, text=True, timeout=30)
    ids = out.stdout.split()
    return ids[0] if ids else None


# -- the multi-node cluster ---------------------------------------------------------------

LOCAL_CONF2 = Path(os.environ.get("BRAINWAM_SLURM2_DIR", "/tmp/brainwam-slurm2")) / "slurm.conf"
LOCAL_SLURM = REPO / "ops" / "slurm" / "local-slurm.sh"


class Cluster:
    """The multi-node Slurm of `local-slurm.sh --nodes N`: its config, its nodes (network
    namespaces of the same names), and the script's node-loss commands."""

    def __init__(self, conf: Path, nodes: list[str]):
        self.conf = conf
        self.nodes = nodes
        # Its jobs source the cluster's site setup file (gloo on the nodes' interface).
        self.env = {"SLURM_CONF": str(conf), "BRAINWAM_SLURM_SETUP": str(conf.parent / "site-setup.sh")}

    def slurm(self, *cmd: str) -> str:
        """A Slurm command against this cluster; its stdout."""
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=30, env={**os.environ, **self.env})
        assert out.returncode == 0, f"{' '.join(cmd)}: {out.stderr}"
        return out.stdout

    def script(self, *args: str) -> str:
        env = {**os.environ, "BRAINWAM_SLURM2_DIR": str(self.conf.parent)}
        cmd = ["bash", str(LOCAL_SLURM), "--nodes", str(len(self.nodes)), *args]
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=env)
        assert out.returncode == 0, f"local-slurm.sh {' '.join(args)}: {out.stderr}"
        return out.stdout

    def up_nodes(self) -> list[str]:
        states = self.slurm("sinfo", "-h", "-N", "-o", "%N %T").split()
        return sorted(n for n, s in zip(states[::2], states[1::2]) if s in ("idle", "mixed", "allocated"))


def cluster2_unavailable(conf: Path) -> str | None:
    """Why the 2-node cluster at `conf` cannot run the multi-node tests, or None."""
    if not conf.is_file():
        return f"no multi-node Slurm config at {conf}"
    if not (conf.parent / "site-setup.sh").is_file():
        return f"{conf.parent}/site-setup.sh missing (not a local-slurm.sh --nodes cluster?)"
    env = {**os.environ, "SLURM_CONF": str(conf)}
    try:
        out = subprocess.run(["sinfo", "-h", "-N", "-o", "%N %T"], capture_output=True, text=True, timeout=20, env=env)
    except (FileNotFoundError, subprocess.TimeoutExpired) as exc:
        return f"sinfo against {conf}: {exc}"
    if out.returncode != 0:
        return f"no controller answers for {conf} (sinfo: {(out.stderr.strip().splitlines() or ['?'])[-1]})"
    states = out.stdout.split()
    up = [n for n, s in zip(states[::2], states[1::2]) if s in ("idle", "mixed", "allocated")]
    if len(up) < 2:
        return f"{conf}: {len(up)} node(s) up, 2 needed (sinfo: {' '.join(states) or 'no nodes'})"
    return None


@pytest.fixture(scope="session")
def slurm2() -> Cluster:
    """The 2-node local Slurm ($BRAINWAM_SLURM2_CONF, else /tmp/brainwam-slurm2), or a
    skip (a failure when BRAINWAM_REQUIRE_SLURM=1)."""
    conf = Path(os.environ.get("BRAINWAM_SLURM2_CONF") or LOCAL_CONF2)
    why = cluster2_unavailable(conf)
    if why:
        if os.environ.get("BRAINWAM_REQUIRE_SLURM") == "1":
            pytest.fail(f"BRAINWAM_REQUIRE_SLURM=1 but {why}")
        pytest.skip(f"{why} (start one: bash ops/slurm/local-slurm.sh --nodes 2 start)")
    env = {**os.environ, "SLURM_CONF": str(conf)}
    nodes = subprocess.run(["sinfo", "-h", "-N", "-o", "%N"], capture_output=True, text=True, timeout=20, env=env)
    return Cluster(conf, sorted(set(nodes.stdout.split())))
