"""Multi-node runs on the 2-node local Slurm (`ops/slurm/local-slurm.sh --nodes 2`: two
network namespaces, each its own slurmd and hostname, one store on the shared disk).

- A training stage with `nodes = 2, nproc_per_node = 1` runs one rank per node (c10d
  rendezvous on the first node, gloo between the namespaces) and commits the same bytes
  as the stage run by the local executor with 2 ranks.
- Two users' pipelines (two spec files, one store) run side by side across both nodes,
  sharing one upstream stage: one artifact per stage, `verify` clean.
- Node loss: one node dies (its slurmd, job step and rank killed) while the ranks hold
  after a committed checkpoint; Slurm requeues the job (NODE_FAIL), the node comes back,
  the next attempt resumes from that checkpoint to the reference bytes, and
  `brainwam status` tells of the node failure.

The job side's part of node loss (Slurm requeued the job under it) is also tested
without a cluster, at the end.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from artifacts.store import Store
from pipeline import jobrun
from pipeline.engine import StageResult
from pipeline.executors import slurm
from pipeline.executors.slurm import JobState
from pipeline.submission import Submission, requeue_text
from tests.conftest import REPO, Result
from tests.plugins.bwfault import held_marker, is_held, release
from tests.slurm.conftest import PLUGINS, finish, wait_for

PROGRAMS = "t_gated_train=bwslurm.gated,t_node_train=bwslurm.nodes"
STEPS, SAVE_EVERY = 12, 4

SPEC = """
[pipeline]
name = "{name}"
seed = 5

[stages.data]
program = "smoke_data"
params = {{ samples = 256 }}
resources = {{ time_limit = "00:05:00" }}

[stages.train]
program = "{program}"
inputs = {{ dataset = "data" }}
params = {{ steps = {steps}, save_every = {save_every}, batch_size = 16, hidden = {hidden}{hold} }}
resources = {{ nodes = 2, nproc_per_node = 1, cpus_per_task = 1, time_limit = "00:05:00" }}
"""
# The local reference: the same stage on one node with two ranks.
ONE_NODE = ["--set", "train.resources.nodes=1", "--set", "train.resources.nproc_per_node=2"]


def write_spec(folder: Path, name: str, *, program="t_node_train", hidden=32, hold_step=-1, events=None) -> Path:
    hold = f', hold_at_step = {hold_step}, hold_dir = "{events}"' if events else ""
    path = folder / f"{name}.toml"
    path.write_text(
        SPEC.format(name=name, program=program, steps=STEPS, save_every=SAVE_EVERY, hidden=hidden, hold=hold)
    )
    return path


def brainwam(cluster, *args) -> subprocess.Popen:
    """`brainwam ARGS` as a real process, its Slurm commands going to `cluster`."""
    env = {**os.environ, **cluster.env, "PYTHONPATH": f"{PLUGINS}:{REPO}", "BRAINWAM_PROGRAMS": PROGRAMS}
    return subprocess.Popen(
        [sys.executable, "-m", "pipeline.cli", *map(str, args)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )


def run(cluster, *args, timeout: float = 120) -> Result:
    return finish(brainwam(cluster, *args), timeout)


def manifest(store: Path, artifact: str) -> dict:
    return json.loads((store / "artifacts" / artifact / "MANIFEST.json").read_text())


def model_sha(m: dict) -> str:
    return m["files"]["model.safetensors"]["sha256"]


def node_of(pid: int) -> str:
    """The network namespace (= node) a process runs in."""
    out = subprocess.run(["ip", "netns", "identify", str(pid)], capture_output=True, text=True, timeout=10)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def held_nodes(events: Path, stage: str, step: int) -> list[str]:
    """The node of each held rank, rank 0 first (the marker holds the rank's pid)."""
    return [node_of(int(held_marker(events, stage, step, r).read_text())) for r in range(2)]


def wait_all(what: str, predicate, procs: dict[str, subprocess.Popen], timeout: float = 240):
    """wait_for, failing early (with its stderr) if any of `procs` ends first."""

    def check():
        for name, proc in procs.items():
            if proc.poll() is not None:
                raise AssertionError(f"{name} ended (rc {proc.returncode}) before {what}:\n{proc.stderr.read()}")
        return predicate()

    return wait_for(what, check, timeout=timeout, poll=0.3)


@pytest.fixture(scope="module")
def runs(slurm2, tmp_path_factory):
    """User A's and user B's pipelines through the 2-node Slurm into one store, side by
    side (each holds its two ranks at step 5 until both are held), and A's spec run
    locally on one node with 2 ranks as the reference."""
    root = tmp_path_factory.mktemp("multinode")
    shared, local = root / "shared", root / "local"
    ev_a, ev_b = root / "events-a", root / "events-b"
    spec_a = write_spec(root, "mna", hold_step=5, events=ev_a)
    spec_b = write_spec(root, "mnb", hidden=24, hold_step=5, events=ev_b)
    procs = {
        "local": brainwam(slurm2, "run", write_spec(root, "mnlocal"), "--store", local, "--json", "--quiet", *ONE_NODE),
        "a": brainwam(slurm2, "run", spec_a, "--executor", "slurm", "--store", shared, "--json"),
        "b": brainwam(slurm2, "run", spec_b, "--executor", "slurm", "--store", shared, "--json"),
    }
    slurm_procs = {k: procs[k] for k in ("a", "b")}
    wait_all(
        "both users' ranks holding", lambda: is_held(ev_a, "train", 5, 2) and is_held(ev_b, "train", 5, 2), slurm_procs
    )
    # All four ranks are alive now: where each one runs.
    nodes = {"a": held_nodes(ev_a, "train", 5), "b": held_nodes(ev_b, "train", 5)}
    release(ev_a)
    release(ev_b)
    results = {k: finish(p, timeout=240) for k, p in procs.items()}
    for name, res in results.items():
        assert res.rc == 0, f"{name}: {res.err[-4000:]}"
    return {
        "cluster": slurm2,
        "root": root,
        "shared": shared,
        "local": local,
        "specs": {"a": spec_a, "b": spec_b},
        "json": {k: r.json() for k, r in results.items()},
        "nodes": nodes,
    }


@pytest.mark.process
def test_two_nodes_one_rank_each_match_two_local_ranks(runs):
    cluster, shared, local = runs["cluster"], runs["shared"], runs["local"]
    by_slurm, by_local = runs["json"]["a"]["stages"], runs["json"]["local"]["stages"]
    assert by_slurm["train"]["status"] == by_local["train"]["status"] == "ran"
    a, ref = manifest(shared, by_slurm["train"]["artifact"]), manifest(local, by_local["train"]["artifact"])
    # Bit-identical: the same payload digest and weights, the same fingerprint.
    assert (a["digest"], model_sha(a), a["fingerprint"]) == (ref["digest"], model_sha(ref), ref["fingerprint"])
    assert a["id"] == ref["id"]
    env, ref_env = a["environment"], ref["environment"]
    assert (env["executor"], env["nodes"], env["world_size"]) == ("slurm", 2, 2)
    assert (ref_env["executor"], ref_env["nodes"], ref_env["world_size"]) == ("local", 1, 2)

    # One rank on each node, seen by the ranks themselves and by the processes' namespaces.
    assert sorted(runs["nodes"]["a"]) == cluster.nodes
    [attempt] = a["attempts"]
    assert (
        attempt["exit_code"] == 0
        and attempt["nodes"] == cluster.slurm("scontrol", "show", "hostlist", ",".join(cluster.nodes)).strip()
    )
    log = (shared / attempt["log"]).read_text()
    hosts = dict(re.findall(r"^rank (\d) of 2 on host (\S+)$", log, re.M))
    assert sorted(hosts) == ["0", "1"] and sorted(hosts.values()) == cluster.nodes, log[-3000:]
    assert [hosts["0"], hosts["1"]] == runs["nodes"]["a"]
    launch = log.splitlines()[0]
    assert "+ srun --nodes=2 --ntasks=2 --ntasks-per-node=1" in launch, launch
    assert "--nnodes 2 --nproc-per-node 1" in launch, launch
    # The rendezvous is on the first node of the allocation, by the name its peers resolve.
    head = re.search(r"--rdzv-endpoint (\S+):\d+", launch).group(1)
    assert head == cluster.nodes[0], launch


@pytest.mark.process
def test_two_users_share_one_store_across_both_nodes(runs):
    cluster, shared = runs["cluster"], runs["shared"]
    a, b = runs["json"]["a"]["stages"], runs["json"]["b"]["stages"]
    # Both 2-node jobs held together: four ranks alive at once, each job on both nodes.
    assert sorted(runs["nodes"]["a"]) == sorted(runs["nodes"]["b"]) == cluster.nodes
    # The same data stage in both specs: computed once, the other run found it.
    assert sorted([a["data"]["status"], b["data"]["status"]]) == ["cached", "ran"]
    assert a["data"]["artifact"] == b["data"]["artifact"]
    assert a["train"]["status"] == b["train"]["status"] == "ran"
    assert a["train"]["artifact"] != b["train"]["artifact"]
    listing = run(cluster, "artifacts", "--store", shared, "--json")
    assert listing.rc == 0, listing.err
    by_stage: dict[str, list[str]] = {}
    for m in listing.json():
        by_stage.setdefault(m["stage"], []).append(m["id"])
    assert sorted(by_stage["data"]) == [a["data"]["artifact"]]
    assert sorted(by_stage["train"]) == sorted([a["train"]["artifact"], b["train"]["artifact"]])
    verify = run(cluster, "verify", "--store", shared)
    assert verify.rc == 0 and " 0 corrupt" in verify.out, verify.out + verify.err
    for user in ("a", "b"):
        status = run(cluster, "status", runs["specs"][user], "--store", shared, "--json")
        assert status.rc == 0, status.err
        assert status.json()["run_id"] == runs["json"][user]["run_id"]


@pytest.mark.process
def test_node_loss_requeues_and_resumes_to_the_reference(runs):
    cluster, shared, root = runs["cluster"], runs["shared"], runs["root"]
    reference = manifest(runs["local"], runs["json"]["local"]["stages"]["train"]["artifact"])
    events = root / "events-loss"
    # Another program (the same training code), so the stage trains again; data is cached.
    # Checkpoint 8 is committed when the ranks hold at the start of step 9.
    spec = write_spec(root, "mnloss", program="t_gated_train", hold_step=9, events=events)
    proc = brainwam(cluster, "run", spec, "--executor", "slurm", "--store", shared, "--json")
    wait_all("both ranks holding in step 9", lambda: is_held(events, "train", 9, 2), {"run": proc})
    [job] = cluster.slurm("squeue", "-h", "-n", "bw-mnloss-train", "-o", "%i").split()
    batch_host = re.search(r"BatchHost=(\S+)", cluster.slurm("scontrol", "-o", "show", "job", job)).group(1)
    ranks_on = held_nodes(events, "train", 9)
    assert sorted(ranks_on) == cluster.nodes
    [lost] = [n for n in cluster.nodes if n != batch_host]  # the node of the other rank

    def requeued() -> bool:
        # Requeued (restart count 1) and pending again: its first incarnation has ended.
        info = cluster.slurm("scontrol", "-o", "show", "job", job)
        return "Restarts=1 " in info and "JobState=PENDING " in info

    try:
        cluster.script("down", lost)
        wait_for("Slurm to requeue the job", requeued, timeout=120, poll=0.5)
        release(events)  # the next attempt runs step 9 again: no second hold
    finally:
        cluster.script("up", lost)
        wait_for(f"{lost} back in service", lambda: lost in cluster.up_nodes(), timeout=60, poll=0.5)
    res = finish(proc, timeout=240)
    assert res.rc == 0, res.err[-4000:]
    train = res.json()["stages"]["train"]
    assert (train["status"], train["resumed_from_step"], train["job_id"]) == ("resumed", 8, job), train

    final = manifest(shared, train["artifact"])
    assert (final["digest"], model_sha(final)) == (reference["digest"], model_sha(reference))
    assert final["resumed_from"]["step"] == 8
    attempts = final["attempts"]
    assert [a["slurm_restart_count"] for a in attempts] == [0, 1]
    assert {a["slurm_job_id"] for a in attempts} == {job}
    assert attempts[0]["exit_code"] != 0 and attempts[1]["exit_code"] == 0

    status = run(cluster, "status", spec, "--store", shared, "--json")
    assert status.rc == 0, status.err
    st = status.json()["stages"]["train"]
    assert (st["status"], st["requeues"], st["job_id"]) == ("resumed", 1, job)
    [record] = st["requeue_history"]
    assert (record["kind"], record["restart"], sorted(record["nodes"])) == ("node_fail", 0, [lost])
    text = run(cluster, "status", spec, "--store", shared)
    assert text.rc == 0 and f"requeued by Slurm after node failure ({lost} down" in text.out, text.out
    log = Path(st["log"]).read_text()
    assert log.count("== job") == 2 and "DUE TO NODE FAILURE" in log, log
    assert run(cluster, "verify", "--store", shared).rc == 0


# -- the job side, without a cluster -------------------------------------------------------


def _job(restart: int) -> SimpleNamespace:
    """What the job side reads of its executor: the job id and restart count."""
    return SimpleNamespace(job_id="7", restart=restart)


def _sub(tmp_path) -> Submission:
    record = {"run_id": "r1", "created": 0.0, "stages": {"train": {"depends_on": [], "job_id": "7"}}}
    sub = Submission.create(Store(tmp_path / "store"), record)
    sub.save()
    return sub


def test_failed_nodes_reads_down_and_not_responding(monkeypatch):
    seen = []

    def fake_run(cmd, what):
        seen.append(cmd)
        return "bwn1|mixed|none\nbwn2|down*|Not responding\nbwn3|idle*|none\nbwn4|drained|maint\n"

    monkeypatch.setattr(slurm, "_run", fake_run)
    assert slurm.failed_nodes(["bwn1", "bwn2", "bwn3", "bwn4"]) == {"bwn2": "down*: Not responding", "bwn3": "idle*"}
    assert seen[0][:4] == ["sinfo", "-h", "-N", "-n"] and seen[0][4] == "bwn1,bwn2,bwn3,bwn4"
    assert slurm.failed_nodes([]) == {}


def test_stage_failure_after_slurm_requeued_the_job_is_a_requeue(tmp_path, monkeypatch):
    sub = _sub(tmp_path)
    failed = StageResult("failed", reason="exit code 1: rank 0 on bwn1: RuntimeError: Connection reset", exit_code=1)
    restarts = {"n": 0}
    monkeypatch.setattr(slurm, "job_states", lambda ids: {"7": JobState("7", "COMPLETING", restarts=restarts["n"])})
    monkeypatch.setattr(slurm, "allocation_hosts", lambda: ["bwn1", "bwn2"])
    monkeypatch.setattr(slurm, "failed_nodes", lambda nodes: {"bwn2": "down*: Not responding"})
    # Still our own incarnation: an ordinary failure, nothing recorded.
    assert not jobrun.requeued_by_slurm(sub, "train", failed, _job(0))
    assert sub.requeues("train") == []
    restarts["n"] = 1
    notes = []
    assert jobrun.requeued_by_slurm(sub, "train", failed, _job(0), note=notes.append)
    [record] = sub.requeues("train")
    assert (record["kind"], record["restart"], record["nodes"]) == ("node_fail", 0, {"bwn2": "down*: Not responding"})
    assert "node bwn2 failed" in notes[0]
    assert requeue_text(record) == "requeued by Slurm after node failure (bwn2 down*: Not responding; job 7 restart 0)"


def test_restart_without_a_record_of_the_attempt_before_records_one(tmp_path):
    sub = _sub(tmp_path)
    jobrun.record_silent_requeue(sub, "train", _job(0))
    assert sub.requeues("train") == []  # the first incarnation has nothing before it
    jobrun.record_silent_requeue(sub, "train", _job(1))
    jobrun.record_silent_requeue(sub, "train", _job(1))  # once only
    [record] = sub.requeues("train")
    assert (record["kind"], record["restart"]) == ("lost", 0)
    assert requeue_text(record).startswith("restarted by Slurm; job 7 restart 0: it left no record")
    # A requeue the attempt recorded itself is not doubled.
    sub.add_requeue("train", {"kind": "preempt", "job_id": "7", "restart": 1})
    jobrun.record_silent_requeue(sub, "train", _job(2))
    assert [r["kind"] for r in sub.requeues("train")] == ["lost", "preempt"]
