"""A seeded fault campaign: `python -m tests.faults.campaign SEED N [--root DIR] [--keep]`.

It runs a small five-stage spec (a 3-log synthetic world -> its metric cache; smoke data ->
a 2-rank smoke_train through the fault-injection wrapper -> its report) once without
faults, then N faults drawn from `random.Random(SEED)`, each in a fresh store that holds
copies of the reference's artifacts upstream of the faulted stage.  A fault is a stage,
a point (for the training stage: a step its ranks hold at, tests/plugins/bwfault; for
the others: a random delay after the stage's ranks started; for damage at rest: once
the run is done) and a kind:

  kill_tree    SIGKILL of the engine, the torchrun agent and every rank
  kill_agent   SIGKILL of the torchrun agent only
  kill_engine  SIGKILL of `brainwam run` only (agent and ranks run on, orphaned)
  kill_rank    SIGKILL of one rank
  sigterm      SIGTERM to `brainwam run`
  sigint       SIGINT to `brainwam run` (Ctrl-C)
  enospc       the store on a small tmpfs, filled to less than one checkpoint
  flip         one flipped byte in a random file of a stored artifact or of the newest
               checkpoint in the work folder (the one a rerun resumes from)
  truncate     the same file cut short

After each fault it reruns the spec to completion and checks: exit 0; every stage's final
artifact id equals the reference's; `brainwam verify` is clean; no process whose command
line names the fault's store is left; a damaged file is named on stderr (by `verify`
before the rerun for a stored artifact, and by the rerun itself); and, where the point is
a hold (so what the fault must do is known), the interrupted run's exit code.  It prints
the plan, one row per fault and a summary line, and exits 1 if any fault failed.

The same SEED gives the same plan.  ENOSPC needs root (a tmpfs is mounted with
mount(2)); without it those faults are skipped with the reason printed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import pytest

from artifacts.locks import FileLock
from tests.conftest import REPO
from tests.pipeline.test_full_disk_writes import PAGE, fill, mount_tmpfs, unmount
from tests.pipeline.test_resume import kill_everything_under
from tests.pipeline.test_supervision import alive
from tests.plugins.bwfault import programs_env, release, wait_held

SPEC = """
[pipeline]
name = "faults"
seed = 7

[stages.world]
program = "world_generate"
params = {{ logs = 3, seconds = 7.0, workers = 1 }}

[stages.metric]
program = "metric_cache"
inputs = {{ logs = "world" }}

[stages.data]
program = "smoke_data"
params = {{ samples = 256 }}

[stages.train]
program = "t_fault_smoke"
inputs = {{ dataset = "data" }}
params = {{ steps = {steps}, save_every = {save_every}, keep_last = 3, batch_size = 16, hidden = 128{hold} }}
resources = {{ nproc_per_node = 2 }}

[stages.report]
program = "smoke_report"
inputs = {{ model = "train", data = "data" }}
"""
STAGES = ("world", "metric", "data", "train", "report")
UPSTREAM = {"world": (), "metric": ("world",), "data": (), "train": ("data",), "report": ("data", "train")}
RANKS = {"train": 2}  # the others run one rank
STEPS, SAVE_EVERY = 24, 6
# The training stage is drawn three times as often: it has the checkpoints.
WEIGHTS = (1, 1, 1, 3, 1)
KINDS = ("kill_tree", "kill_agent", "kill_engine", "kill_rank", "sigterm", "sigint", "enospc", "flip", "truncate")
DAMAGE = ("flip", "truncate")
MAX_DELAY_S = 2.0
DISK_KIB = 8192
# Less room than one checkpoint of the hidden-128 MLP (about 220 kB with AdamW's moments),
# more than the logs and records written until then (as tests/pipeline/test_enospc.py).
LEAVE = 24 * PAGE
RUN_TIMEOUT_S = 300.0


@dataclasses.dataclass(frozen=True)
class Fault:
    index: int
    stage: str
    kind: str
    step: int | None  # hold the training stage's ranks at the start of this step
    delay: float | None  # else act this long after the stage's ranks started
    pick: int  # seeds the choices made at the point (which rank, which file, which byte)

    @property
    def at_rest(self) -> bool:
        return self.kind in DAMAGE and self.step is None

    @property
    def point(self) -> str:
        if self.step is not None:
            return f"step {self.step}"
        if self.at_rest:
            return "at rest"
        return f"+{self.delay:.2f} s"


@dataclasses.dataclass
class Row:
    seed: int
    fault: Fault
    stop_rc: int | None = None  # the interrupted run's exit code
    rerun_rc: int | None = None
    ids_equal: bool = False
    verify_clean: bool = False
    survivors: int = 0
    damage_named: bool | None = None  # None: no damage
    seconds: float = 0.0
    hit: bool = True  # False: the stage ended before the point (a delay fault)
    skipped: str = ""  # why the fault was not run
    problems: list[str] = dataclasses.field(default_factory=list)

    @property
    def ok(self) -> bool:
        return bool(self.skipped) or not self.problems


def draw_plan(seed: int, n: int) -> list[Fault]:
    """N faults from random.Random(seed): the kinds in shuffled rounds of all nine (so any
    nine consecutive faults cover every kind), a stage and a point for each."""
    rng = random.Random(seed)
    kinds: list[str] = []
    while len(kinds) < n:
        round_ = list(KINDS)
        rng.shuffle(round_)
        kinds += round_
    plan = []
    for i, kind in enumerate(kinds[:n]):
        stage = rng.choices(STAGES, weights=WEIGHTS)[0]
        step = delay = None
        if stage == "train":
            step = rng.randint(2, STEPS)
        elif kind not in DAMAGE:
            delay = round(rng.uniform(0.0, MAX_DELAY_S), 2)
        plan.append(Fault(i, stage, kind, step, delay, rng.getrandbits(32)))
    return plan


def spec_text(hold: str = "") -> str:
    return SPEC.format(steps=STEPS, save_every=SAVE_EVERY, hold=hold)


def snapshot(code: Path) -> Path:
    """A copy of the working tree (git's tracked and untracked, not ignored, files) that
    every run of the campaign executes: edits made to the repository while it runs would
    change the stages' code versions, hence their fingerprints and ids."""
    listed = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=REPO,
        capture_output=True,
        check=True,
    ).stdout.decode()
    for rel in filter(None, listed.split("\0")):
        src = REPO / rel
        if src.is_file():
            (code / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, code / rel)
    return code


def environment(code: Path) -> dict[str, str]:
    return {**os.environ, **programs_env(), "PYTHONPATH": str(code)}


def launch(code: Path, spec: Path, store: Path, logs: Path) -> subprocess.Popen:
    """`brainwam run SPEC --json` from the snapshot `code`, in its own session, its output
    into LOGS.out and LOGS.err (files, not pipes: nobody reads a pipe while a run holds)."""
    with open(logs.with_suffix(".out"), "w") as out, open(logs.with_suffix(".err"), "w") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "pipeline.cli", "run", str(spec), "--store", str(store), "--json"],
            cwd=code,
            stdout=out,
            stderr=err,
            env=environment(code),
            start_new_session=True,
        )
    proc.logs = logs
    return proc


def output(proc: subprocess.Popen) -> tuple[str, str]:
    return proc.logs.with_suffix(".out").read_text(), proc.logs.with_suffix(".err").read_text()


def run_to_end(proc: subprocess.Popen, timeout: float = RUN_TIMEOUT_S) -> tuple[int, dict, str]:
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        kill_everything_under(Path(proc.args[proc.args.index("--store") + 1]))
        proc.wait()
        return 124, {}, output(proc)[1] + f"\n(campaign: no end within {timeout:.0f} s, killed)"
    out, err = output(proc)
    try:
        result = json.loads(out) if out.strip() else {}
    except ValueError:
        result = {}
    return proc.returncode, result, err


def final_ids(result: dict) -> dict[str, str | None]:
    return {name: stage.get("artifact") for name, stage in result.get("stages", {}).items()}


def cli(code: Path, *args) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "pipeline.cli", *map(str, args)],
        cwd=code,
        capture_output=True,
        text=True,
        env=environment(code),
    )


def processes_under(store: Path) -> list[str]:
    """'PID CMDLINE' of every live process (not a zombie) whose command line names the store."""
    found = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode().strip()
        except OSError:
            continue
        if str(store) in cmdline and alive(int(pid)):
            found.append(f"{pid} {cmdline}")
    return found


def stage_holders(store: Path, stage: str) -> dict[str, int]:
    """role -> pid of the live processes in the stage's lock (engine, launcher, rank R)."""
    out = {}
    for path in (store / "locks").glob(f"stage-{stage}-*.lock"):
        for p in FileLock(path).processes():
            if p.get("alive"):
                out[p["role"]] = int(p["pid"])
    return out


def wait_started(store: Path, stage: str, proc: subprocess.Popen, timeout: float = 120) -> dict[str, int] | None:
    """Until the stage's engine, agent and every rank are in its lock; None if the run
    ended first (the stage was cached or failed before its ranks started)."""
    want = {"engine", "launcher", *(f"rank {r}" for r in range(RANKS.get(stage, 1)))}
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        procs = stage_holders(store, stage)
        if want <= set(procs):
            return procs
        if proc.poll() is not None:
            return None
        time.sleep(0.02)
    raise AssertionError(f"stage {stage}: its ranks did not start within {timeout} s")


def seed_store(reference: Path, store: Path, ids: list[str]) -> None:
    """Copies of the reference's artifacts `ids` (bytes, not links)."""
    for aid in ids:
        shutil.copytree(reference / "artifacts" / aid, store / "artifacts" / aid)


def newest_work_checkpoint(store: Path) -> Path | None:
    from artifacts.checkpoint import complete_steps, step_dir

    for ckpt in (store / "work" / "train").glob("*/checkpoints"):
        steps = complete_steps(ckpt)
        if steps:
            return step_dir(ckpt, max(steps))
    return None


def damage(store: Path, fault: Fault, rng: random.Random, containers: list[Path]) -> tuple[Path, str]:
    """Flip one byte of, or truncate, a random non-empty file of a random container."""
    folder = rng.choice(containers)
    files = sorted(p for p in folder.rglob("*") if p.is_file() and p.name != "MANIFEST.json" and p.stat().st_size)
    path = rng.choice(files)
    data = bytearray(path.read_bytes())
    if fault.kind == "flip":
        at = rng.randrange(len(data))
        data[at] ^= rng.randint(1, 255)
        what = f"flipped byte {at} of {len(data)}"
    else:
        keep = rng.randrange(len(data))
        data = data[:keep]
        what = f"cut to {keep} of {len(path.read_bytes())} bytes"
    path.write_bytes(bytes(data))
    return path, what


def expected_stop_rc(fault: Fault) -> set[int] | None:
    """What the interrupted run must exit with, where the point is a hold (else None)."""
    if fault.step is None:
        return None
    if fault.kind in ("kill_tree", "kill_engine", *DAMAGE):
        return {-signal.SIGKILL}
    if fault.kind in ("sigterm", "sigint"):
        return {75}
    if fault.kind in ("kill_agent", "kill_rank"):
        return {1}
    # enospc: a save comes after the fill when the hold is at or before the last save step.
    last_save = (STEPS // SAVE_EVERY) * SAVE_EVERY
    return {1} if fault.step <= last_save else {0, 1}


class Campaign:
    def __init__(self, seed: int, root: Path, out: Callable[[str], None] = print, keep: bool = False):
        self.seed, self.root, self.out, self.keep = seed, Path(root), out, keep
        self.reference: Path | None = None
        self.code = snapshot(self.root / "code")
        self.ref_ids: dict[str, str] = {}

    # -- the reference ---------------------------------------------------------------------
    def run_reference(self) -> float:
        started = time.monotonic()
        folder = self.root / "reference"
        folder.mkdir(parents=True, exist_ok=True)
        spec = folder / "spec.toml"
        spec.write_text(spec_text())
        self.reference = folder / "store"
        rc, result, err = run_to_end(launch(self.code, spec, self.reference, folder / "run"))
        if rc != 0:
            raise RuntimeError(f"the reference run failed (exit {rc}): {err.strip().splitlines()[-1:]}")
        self.ref_ids = final_ids(result)
        return time.monotonic() - started

    # -- one fault -------------------------------------------------------------------------
    def run_fault(self, fault: Fault) -> Row:
        row = Row(self.seed, fault)
        started = time.monotonic()
        folder = self.root / f"fault-{fault.index:03d}"
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
        disk = None
        if fault.kind == "enospc":
            try:
                disk = mount_tmpfs(folder / "disk", DISK_KIB)
            except pytest.skip.Exception as exc:
                row.skipped = str(exc.msg if hasattr(exc, "msg") else exc)
                return row
            store = disk / "store"
        else:
            store = folder / "store"
        try:
            self._fault(fault, row, folder, store, disk)
        except AssertionError as exc:
            row.problems.append(f"campaign: {exc}")
        finally:
            left = processes_under(store)
            if left:
                row.survivors = len(left)
                row.problems.append(f"{len(left)} processes outlived the rerun: " + "; ".join(left)[:400])
                kill_everything_under(store)
            if disk is not None:
                unmount(disk)
            if not self.keep and row.ok:
                shutil.rmtree(folder, ignore_errors=True)
            row.seconds = round(time.monotonic() - started, 1)
        return row

    def _fault(self, fault: Fault, row: Row, folder: Path, store: Path, disk: Path | None) -> None:
        rng = random.Random(fault.pick)
        events = folder / "events"
        spec = folder / "spec.toml"
        hold = f', hold_at_step = {fault.step}, hold_dir = "{events}"' if fault.step is not None else ""
        spec.write_text(spec_text(hold))
        named: list[str] = []  # what must be named on stderr: each a list of needles on one line

        if fault.at_rest:
            # Damage a stored artifact of a finished pipeline, then rerun.
            seed_store(self.reference, store, sorted(p.name for p in (self.reference / "artifacts").iterdir()))
            path, what = damage(store, fault, rng, [store / "artifacts" / self.ref_ids[fault.stage]])
            named.append(str(path))
            row.problems += self._verify_names(store, path)
            self.out(f"  fault {fault.index}: {what} in {path.relative_to(store)}")
        else:
            # What the stage does not affect comes from the reference: the run makes only the
            # stage and what depends on it.
            affected = downstream_of(fault.stage)
            seed_store(self.reference, store, [self.ref_ids[s] for s in STAGES if s not in affected])
            victim = launch(self.code, spec, store, folder / "interrupted")
            try:
                named += self._interrupt(fault, row, victim, store, events, disk, rng)
            finally:
                if victim.poll() is None and fault.kind != "kill_engine":
                    # The fault should have ended the run; a run still going is a finding.
                    try:
                        victim.wait(timeout=RUN_TIMEOUT_S)
                    except subprocess.TimeoutExpired:
                        row.problems.append("the interrupted run did not end")
                        kill_everything_under(store)
            row.stop_rc = victim.wait()
            want = expected_stop_rc(fault)
            if want is not None and row.stop_rc not in want:
                row.problems.append(f"interrupted run exited {row.stop_rc}, expected {sorted(want)}")

        release(events)  # the rerun passes the hold's step (a hold is re-armed on every launch)
        rc, result, err = run_to_end(launch(self.code, spec, store, folder / "rerun"))
        row.rerun_rc = rc
        if rc != 0:
            tail = err.strip().splitlines()[-1:] or ["(no output)"]
            row.problems.append(f"rerun exited {rc}: {tail[0][:300]}")
        ids = final_ids(result)
        row.ids_equal = ids == self.ref_ids
        if not row.ids_equal:
            diff = {s: (self.ref_ids.get(s), ids.get(s)) for s in STAGES if ids.get(s) != self.ref_ids.get(s)}
            row.problems.append(f"final ids differ (reference, rerun): {diff}")
        check = cli(self.code, "verify", "--store", store)
        row.verify_clean = check.returncode == 0
        if not row.verify_clean:
            row.problems.append("verify: " + " | ".join(check.stdout.strip().splitlines())[:400])
        if named:
            lines = err.splitlines()
            missing = [n for n in named if not any(all(part in line for part in n.split("\0")) for line in lines)]
            row.damage_named = not missing
            if missing:
                row.problems.append("not named by the rerun: " + ", ".join(m.replace("\0", " ... ") for m in missing))

    def _verify_names(self, store: Path, path: Path) -> list[str]:
        check = cli(self.code, "verify", "--store", store)
        if check.returncode == 1 and any(str(path) in line for line in check.stdout.splitlines()):
            return []
        return [f"verify before the rerun (exit {check.returncode}) did not name {path}"]

    def _interrupt(
        self,
        fault: Fault,
        row: Row,
        victim: subprocess.Popen,
        store: Path,
        events: Path,
        disk: Path | None,
        rng: random.Random,
    ) -> list[str]:
        """Bring the run to the fault's point and apply the fault; returns what the rerun
        must name."""
        if fault.step is not None:
            wait_held(events, fault.stage, fault.step, RANKS[fault.stage], proc=victim, timeout=RUN_TIMEOUT_S)
            procs = stage_holders(store, fault.stage)
        else:
            procs = wait_started(store, fault.stage, victim)
            if procs is None:
                row.hit = False
                return []
            time.sleep(fault.delay)  # the point itself, drawn at random; nothing to wait for
            if victim.poll() is not None:
                row.hit = False
                return []
            procs = stage_holders(store, fault.stage)
            # The stage's ranks gone: the fault lands on what runs now (kills aimed at one
            # of its processes have nothing to kill).
            row.hit = all(f"rank {r}" in procs for r in range(RANKS.get(fault.stage, 1)))
        kind = fault.kind
        if kind == "kill_tree" or kind in DAMAGE:
            kill_everything_under(store)
        elif kind == "kill_engine":
            victim.send_signal(signal.SIGKILL)
            victim.wait(timeout=30)
            release(events)  # the orphaned ranks train on and exit; the rerun waits for them
        elif kind in ("kill_agent", "kill_rank"):
            role = "launcher" if kind == "kill_agent" else f"rank {rng.randrange(RANKS.get(fault.stage, 1))}"
            if role not in procs:
                if fault.step is not None:  # held: every process of the stage is there
                    raise AssertionError(f"no {role} in the stage lock: {procs}")
                row.hit = False  # it ended during the delay
                return []
            try:
                os.kill(procs[role], signal.SIGKILL)
            except ProcessLookupError:
                row.hit = False  # it ended as we looked
                return []
        elif kind in ("sigterm", "sigint"):
            victim.send_signal(signal.SIGTERM if kind == "sigterm" else signal.SIGINT)
        elif kind == "enospc":
            ballast = fill(disk, leave=LEAVE)
            release(events)
            try:
                victim.wait(timeout=RUN_TIMEOUT_S)
            finally:
                ballast.unlink()
        if kind not in DAMAGE:
            return []
        victim.wait(timeout=60)
        # The damage lands on what a rerun reads: a stored artifact, or the newest complete
        # checkpoint of the work folder (the one it resumes from).
        containers = sorted((store / "artifacts").iterdir())
        newest = newest_work_checkpoint(store)
        if newest is not None:
            containers.append(newest)
        path, what = damage(store, fault, rng, containers)
        self.out(f"  fault {fault.index}: {what} in {path.relative_to(store)}")
        if newest is not None and path.is_relative_to(newest):
            return [f"{newest.name}\0{path.relative_to(newest)}"]  # "set aside as step-N.damaged ...: FILE"
        row.problems += self._verify_names(store, path)
        return [str(path)]


def downstream_of(stage: str) -> set[str]:
    """The stage and every stage that depends on it, at any depth."""
    found = {stage}
    while more := {s for s in STAGES if s not in found and found & set(UPSTREAM[s])}:
        found |= more
    return found


HEADER = (
    f"{'seed':>6} {'#':>3} {'stage':<7} {'kind':<11} {'point':<9} {'stop':>5} {'rerun':>5} "
    f"{'ids=':<5} {'verify':<6} {'surv':>4} {'named':<5} {'s':>6}"
)


def format_row(row: Row) -> str:
    f = row.fault
    if row.skipped:
        return f"{row.seed:>6} {f.index:>3} {f.stage:<7} {f.kind:<11} {f.point:<9} skipped: {row.skipped}"
    named = "-" if row.damage_named is None else ("yes" if row.damage_named else "NO")
    point = f.point if row.hit else f.point + "!"
    stop, rerun = ("-" if rc is None else str(rc) for rc in (row.stop_rc, row.rerun_rc))
    return (
        f"{row.seed:>6} {f.index:>3} {f.stage:<7} {f.kind:<11} {point:<9} {stop:>5} {rerun:>5} "
        f"{'yes' if row.ids_equal else 'NO':<5} {'clean' if row.verify_clean else 'NO':<6} {row.survivors:>4} "
        f"{named:<5} {row.seconds:>6.1f}"
    )


def summary(rows: list[Row], wall_s: float) -> str:
    ran = [r for r in rows if not r.skipped]
    failed = [r for r in ran if not r.ok]
    return (
        f"{len(rows)} faults: {len(ran) - len(failed)} passed, {len(failed)} failed, "
        f"{len(rows) - len(ran)} skipped; {sum(not r.ids_equal for r in ran)} differing ids, "
        f"{sum(not r.verify_clean for r in ran)} unclean verify, {sum(r.survivors for r in ran)} surviving processes, "
        f"{sum(r.damage_named is False for r in ran)} damage not named; {sum(not r.hit for r in ran)} missed "
        f"(the stage's ranks ended before the delay); {wall_s:.0f} s"
    )


def by_kind_and_stage(rows: list[Row]) -> str:
    """A count table: kind x stage, each cell 'passed/run'."""
    run = Counter((r.fault.kind, r.fault.stage) for r in rows if not r.skipped)
    passed = Counter((r.fault.kind, r.fault.stage) for r in rows if not r.skipped and r.ok)
    lines = ["| kind | " + " | ".join(STAGES) + " | all |", "|---" * (len(STAGES) + 2) + "|"]
    for kind in KINDS:
        cells = [f"{passed[kind, s]}/{run[kind, s]}" if run[kind, s] else "" for s in STAGES]
        total_run = sum(run[kind, s] for s in STAGES)
        total_ok = sum(passed[kind, s] for s in STAGES)
        lines.append(f"| {kind} | " + " | ".join(cells) + f" | {total_ok}/{total_run} |")
    cols = [f"{sum(passed[k, s] for k in KINDS)}/{sum(run[k, s] for k in KINDS)}" for s in STAGES]
    lines.append("| all | " + " | ".join(cols) + f" | {sum(passed.values())}/{sum(run.values())} |")
    return "\n".join(lines)


def run_campaign(seed: int, n: int, root: Path, out: Callable[[str], None] = print, keep: bool = False) -> list[Row]:
    """Print the plan, run the reference and the N faults, print a row for each and the
    summary; returns the rows."""
    started = time.monotonic()
    plan = draw_plan(seed, n)
    out(f"fault plan: seed {seed}, {n} faults")
    for f in plan:
        out(f"  {f.index:>3} {f.stage:<7} {f.kind:<11} {f.point}")
    campaign = Campaign(seed, root, out, keep)
    out(f"reference run: {campaign.run_reference():.1f} s, ids {campaign.ref_ids}")
    out(HEADER)
    rows = []
    for fault in plan:
        row = campaign.run_fault(fault)
        rows.append(row)
        out(format_row(row))
        for problem in row.problems:
            out(f"       fault {fault.index}: {problem}")
    out(by_kind_and_stage(rows))
    out(summary(rows, time.monotonic() - started))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.faults.campaign", description=__doc__.split("\n\n")[0])
    parser.add_argument("seed", type=int, help="seeds the fault plan")
    parser.add_argument("n", type=int, help="number of faults")
    parser.add_argument("--root", type=Path, help="work folder (default: a new temporary one)")
    parser.add_argument("--keep", action="store_true", help="keep every fault's store (failed ones are always kept)")
    args = parser.parse_args(argv)
    if args.n < 1:
        parser.error("N must be at least 1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    root = args.root or Path(tempfile.mkdtemp(prefix="bw-faults-"))

    def out(line: str) -> None:
        print(line, flush=True)

    rows = run_campaign(args.seed, args.n, root, out, keep=args.keep)
    failed = [r for r in rows if not r.ok]
    if not args.keep and not failed and args.root is None:
        shutil.rmtree(root, ignore_errors=True)
    elif failed:
        out(f"failed faults kept under {root}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
