"""Wall time of a fully cached rerun (`brainwam run SPEC` when every stage is cached).

Runs SPEC once to fill a store (or takes `--store`), then times the real console command
as separate processes, interleaved with two floors: the bare interpreter (`python -c
pass`) and importing the CLI (`python -c "import pipeline.cli"`).  Every process runs with
bytecode caching on (PYTHONDONTWRITEBYTECODE unset), as an installed project does.

    .venv/bin/python -m ops.bench.bench_cached_rerun [--spec tiny] [--pairs 30] [--store DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

from base.timing import paired

GOAL_S = 0.5
ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}


def brainwam(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *args], capture_output=True, text=True, env=ENV)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spec", default="tiny")
    ap.add_argument("--pairs", type=int, default=30)
    ap.add_argument("--store", type=Path, default=None, help="a store that already holds the spec's artifacts")
    args = ap.parse_args()
    store = args.store or Path(tempfile.mkdtemp(prefix="bench-cached-"))
    first = brainwam("run", args.spec, "--store", str(store), "--json", "--quiet")
    if first.returncode != 0:
        sys.exit(f"first run failed: {first.stderr.strip().splitlines()[-1:]}")
    stages = json.loads(first.stdout)["stages"]
    files = sum(
        len(json.loads((d / "MANIFEST.json").read_text())["files"])
        for d in (store / "artifacts").iterdir()
        if (d / "MANIFEST.json").is_file()
    )

    def rerun() -> None:
        out = brainwam("run", args.spec, "--store", str(store), "--json", "--quiet")
        statuses = {v["status"] for v in json.loads(out.stdout)["stages"].values()}
        if statuses != {"cached"}:
            sys.exit(f"a rerun was not fully cached: {statuses}")

    result = paired(
        {
            "cached rerun": rerun,
            "import pipeline.cli": lambda: subprocess.run(
                [sys.executable, "-c", "import pipeline.cli"], env=ENV, check=True
            ),
            "python -c pass": lambda: subprocess.run([sys.executable, "-c", "pass"], env=ENV, check=True),
        },
        pairs=args.pairs,
        warmup=2,
        cpu_clock=None,
    )
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"python {platform.python_version()}"
    )
    print(f"spec {args.spec}: {len(stages)} stages, {files} artifact files, every stage cached")
    print(f"{result.pairs} interleaved rounds; {result.load.text()}")
    print(f"{'variant':<22}{'median s':>10}{'min s':>10}")
    for name in result.names:
        print(f"{name:<22}{result.median(name):>10.3f}{result.min(name):>10.3f}")
    over = result.ratio("cached rerun", "python -c pass")
    print(f"cached rerun / bare interpreter, per round: {over.text()}")
    verdict = "met" if result.median("cached rerun") <= GOAL_S else "NOT met"
    print(f"goal: cached rerun p50 <= {GOAL_S} s: {verdict} (p50 {result.median('cached rerun'):.3f} s)")


if __name__ == "__main__":
    main()
