"""What running through Slurm costs over the local executor, on the `smoke` spec.

Needs a running Slurm (bash ops/slurm/local-slurm.sh start; SLURM_CONF set).  Prints:

* wall time of `brainwam run smoke` locally and with `--executor slurm` (fresh stores);
* per stage on Slurm: the gap from its upstream's result (or the submission) to the
  job having decided its stage (dependency release, scheduling, interpreter start),
  and the stage's own run time;
* a preemption: the gap from the requeue to the next attempt having decided its stage
  (the requeue hold, `AuthInfo=cred_expire`, plus the start).  The preempted run is the
  `smoke` spec with its train stage run by the test plugin `t_fault_smoke`
  (tests/plugins/bwfault), which holds both ranks in step 11 until the USR2 arrives;
* a fully cached rerun with `--executor slurm` (no job submitted).

    .venv/bin/python ops/slurm/bench_overhead.py
"""

from __future__ import annotations

import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
BRAINWAM = [sys.executable, "-m", "pipeline.cli"]
# smoke_train with test-only fault knobs, for the preemption (see tests/plugins/bwfault).
FAULT_ENV = {"BRAINWAM_PROGRAMS": "t_fault_smoke=tests.plugins.bwfault.smoke", "PYTHONPATH": str(REPO)}
HOLD = 11  # checkpoint 10 committed, both ranks in step 11


def brainwam(*args: str, wait: bool = True):
    proc = subprocess.Popen(
        [*BRAINWAM, *args],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **FAULT_ENV},
    )
    if not wait:
        return proc
    out, err = proc.communicate()
    if proc.returncode != 0:
        raise SystemExit(f"brainwam {' '.join(args)} failed:\n{err}")
    return json.loads(out)


def timed(*args: str) -> tuple[float, dict]:
    t0 = time.perf_counter()
    out = brainwam(*args)
    return time.perf_counter() - t0, out


def stage_gaps(store: Path, run_id: str) -> dict[str, tuple[float, float]]:
    run_dir = store / "slurm" / run_id
    sub = json.loads((run_dir / "submission.json").read_text())
    out = {}
    for name, rec in sub["stages"].items():
        if not rec.get("job_id"):
            continue
        state = json.loads((run_dir / "stages" / f"{name}.json").read_text())
        result = json.loads((run_dir / "results" / f"{name}.json").read_text())
        ups = [
            json.loads((run_dir / "results" / f"{u}.json").read_text())["time"]
            for u in rec["depends_on"]
            if sub["stages"][u].get("job_id")
        ]
        ready = max(ups) if ups else sub["created"]
        out[name] = (state["time"] - ready, result["time"] - state["time"])
    return out


def held_smoke_spec(root: Path) -> tuple[Path, Path]:
    """The `smoke` spec whose train stage holds at step HOLD; (spec, hold folder)."""
    from pipeline.spec import read_spec_text

    events = root / "events"
    _, text = read_spec_text("smoke")
    text = re.sub(r'(\[stages\.train\]\nprogram = )"smoke_train"', r'\1"t_fault_smoke"', text)
    text = re.sub(
        r"(\[stages\.train\]\n(?:.*\n)*?params = \{ )", rf'\1hold_at_step = {HOLD}, hold_dir = "{events}", ', text
    )
    spec = root / "smoke-held.toml"
    spec.write_text(text)
    return spec, events


def main() -> None:
    from pipeline.executors.slurm import slurm_unavailable

    why = slurm_unavailable()
    if why:
        raise SystemExit(f"needs Slurm: {why}")
    print(f"# {platform.machine()} {os.cpu_count()}-core, python {platform.python_version()}")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        local_s, _ = timed("run", "smoke", "--store", str(root / "local"), "--json", "--quiet")
        slurm_store = root / "slurm"
        slurm_s, res = timed("run", "smoke", "--executor", "slurm", "--store", str(slurm_store), "--json", "--quiet")
        print(f"smoke local                 {local_s:6.1f} s")
        print(f"smoke --executor slurm      {slurm_s:6.1f} s")
        for name, (start, ran) in stage_gaps(slurm_store, res["run_id"]).items():
            print(f"  {name:<8} ready -> decided {start:5.1f} s, stage ran {ran:5.1f} s")

        spec, events = held_smoke_spec(root)
        proc = brainwam(
            "run", str(spec), "--executor", "slurm", "--store", str(slurm_store), "--json", "--quiet", wait=False
        )
        while not all((events / f"held.train.step-{HOLD}.rank-{r}").exists() for r in range(2)):
            time.sleep(0.1)
            if proc.poll() is not None:
                raise SystemExit(proc.communicate()[1])
        job = subprocess.run(
            ["squeue", "-h", "-n", "bw-smoke-train", "-o", "%i"], capture_output=True, text=True
        ).stdout.split()[0]
        subprocess.run(["scancel", "--signal=USR2", job], check=True)
        out, err = proc.communicate()
        if proc.returncode != 0:
            raise SystemExit(err)
        run_id = json.loads(out)["run_id"]
        run_dir = slurm_store / "slurm" / run_id
        [requeue] = [json.loads(x) for x in (run_dir / "requeues" / "train.jsonl").read_text().splitlines()]
        resumed = json.loads((run_dir / "stages" / "train.json").read_text())
        print(
            f"preemption: requeue -> next attempt decided {resumed['time'] - requeue['time']:5.1f} s "
            f"(restart {resumed['restart']})"
        )

        cached_s, res = timed("run", "smoke", "--executor", "slurm", "--store", str(slurm_store), "--json", "--quiet")
        assert all(v["status"] == "cached" for v in res["stages"].values())
        print(f"cached rerun --executor slurm {cached_s:5.1f} s")


if __name__ == "__main__":
    main()
