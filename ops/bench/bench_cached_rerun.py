"""Wall time of a fully cached rerun (`brainwam run SPEC` when every stage is cached).

Runs SPEC once to fill a fresh store, then times N cached reruns of the real console
command as separate processes (interpreter start, spec parsing, program declarations,
code versions, stat-checking every artifact file) and prints p50 / max.

    .venv/bin/python ops/bench/bench_cached_rerun.py [--spec smoke] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BRAINWAM = [sys.executable, "-m", "pipeline.cli"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--spec", default="smoke")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--store", type=Path, default=None, help="reuse a filled store")
    args = ap.parse_args()
    store = args.store or Path(tempfile.mkdtemp(prefix="bench-cached-"))
    first = subprocess.run([*BRAINWAM, "run", args.spec, "--store", str(store), "--json",
                            "--quiet"], capture_output=True, text=True)
    if first.returncode != 0:
        sys.exit(f"first run failed: {first.stderr.strip().splitlines()[-1:]}")
    files = sum(len(json.loads((d / "MANIFEST.json").read_text())["files"])
                for d in (store / "artifacts").iterdir() if d.name[0] != ".")
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        out = subprocess.run([*BRAINWAM, "run", args.spec, "--store", str(store), "--json",
                              "--quiet"], capture_output=True, text=True, check=True)
        times.append(time.perf_counter() - t0)
        statuses = {v["status"] for v in json.loads(out.stdout)["stages"].values()}
        assert statuses == {"cached"}, statuses
    stages = len(json.loads(out.stdout)["stages"])
    print(f"machine: {platform.machine()} {os.cpu_count()} cores, python {platform.python_version()}")
    print(f"spec {args.spec}: {stages} stages, {files} artifact files, all cached")
    print(f"cached rerun wall time over {args.repeats} runs: "
          f"p50 {statistics.median(times):.3f} s, max {max(times):.3f} s")


if __name__ == "__main__":
    main()
