"""Rank start-up: how long a stage's rank takes from exec to its first progress record,
against the floor of a bare `python -c "import torch"`.

A rank's start-up is the interpreter, the imports (with the cycle collector paused, as
pipeline/collector.py runs them; two more floors import that way), the context, the
inputs opened and the model built: everything before the first `progress.json` the rank writes (the
trainer's step-0 record, a program's `ctx.progress(0, ...)`). The benchmark takes the
stages of a finished run from a store (their `context.json`), rewrites each as one rank
whose work, output and checkpoint folders are a scratch folder (the store is only
read), starts it as `python -m pipeline.entry --context F`, and kills it as soon as the
record appears. Every variant runs once per round, interleaved with the floor
(base.timing.paired), so each ratio compares processes that met the same machine.

`--code NAME=DIR` (repeatable) times the same stages from other checkouts of the code
(a `git worktree` of an older commit), paired in the same rounds.

    .venv/bin/python -m ops.bench.bench_startup --store STORE [--pairs 30] [--stages a,b]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from base.timing import paired

GOAL = 1.5  # rank start-up / the import-torch floor
POLL_S = 0.002
TIMEOUT_S = 300.0
ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}


class NoProgress(Exception):
    """The rank finished without writing a progress record: it has no start-up to time."""


def stage_contexts(store: Path, names: list[str] | None) -> dict[str, dict]:
    """The newest context.json of every stage (or of `names`) in the store's work area."""
    found: dict[str, tuple[float, dict]] = {}
    for path in (store / "work").glob("*/*/context.json"):
        data = json.loads(path.read_text())
        stage = data["stage"]
        if names and stage not in names:
            continue
        mtime = path.stat().st_mtime
        if stage not in found or mtime > found[stage][0]:
            found[stage] = (mtime, data)
    missing = sorted(set(names or ()) - set(found))
    if missing:
        raise SystemExit(f"error: {store}: no context.json for stage(s) {', '.join(missing)}")
    if not found:
        raise SystemExit(f"error: {store}: no stage contexts under work/ (run a spec into this store first)")
    return {stage: data for stage, (_, data) in sorted(found.items())}


def one_rank(context: dict, scratch: Path) -> dict:
    """The context as rank 0 of 1, writing only under `scratch`, holding no stage lock."""
    ctx = json.loads(json.dumps(context))
    ctx.update(
        world_size=1,
        rank=0,
        local_rank=0,
        work_dir=str(scratch),
        out_dir=str(scratch / "out"),
        checkpoint_dir=str(scratch / "checkpoints"),
    )
    ctx["extra"] = {k: v for k, v in ctx.get("extra", {}).items() if k not in ("lock", "lock_token")}
    return ctx


def start_rank(code: Path, context: dict, root: Path) -> None:
    """Start one rank from `code`, wait for its first progress record, kill it."""
    scratch = Path(tempfile.mkdtemp(dir=root))
    try:
        ctx_file = scratch / "context.json"
        ctx_file.write_text(json.dumps(one_rank(context, scratch)))
        env = {**ENV, "PYTHONPATH": str(code), "OMP_NUM_THREADS": "1"}
        proc = subprocess.Popen(
            [sys.executable, "-m", "pipeline.entry", "--context", str(ctx_file)],
            cwd=code,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            start_new_session=True,
        )
        deadline = time.monotonic() + TIMEOUT_S
        record = scratch / "progress.json"
        while not record.exists():
            if proc.poll() == 0:
                raise NoProgress(context["stage"])
            if proc.poll() is not None:
                err = proc.stderr.read().decode(errors="replace").strip().splitlines()
                raise SystemExit(
                    f"error: stage {context['stage']} exited {proc.returncode} before its first "
                    f"progress record: {err[-1] if err else '(no output)'}"
                )
            if time.monotonic() > deadline:
                proc.kill()
                raise SystemExit(f"error: stage {context['stage']}: no progress record in {TIMEOUT_S:.0f} s")
            time.sleep(POLL_S)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        proc.stderr.close()
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


# What a BrainWAM rank cannot start without: the network's libraries (Qwen3-VL from
# transformers, the Wan DiT and timestep embeddings from diffusers) and the cache's
# tensordict; the latter two import torch._dynamo as they load.
LIBRARIES = (
    "import torch, tensordict, scipy.signal, diffusers.models.embeddings, "
    "transformers.models.qwen3_vl.modeling_qwen3_vl"
)


# A rank imports with the cycle collector paused (pipeline/collector.py); these floors
# import the same way, so start-up / them is the rank's own work beyond its imports.
PAUSED = "import gc; gc.disable(); "


def import_torch(paused: bool = False) -> None:
    subprocess.run([sys.executable, "-c", (PAUSED if paused else "") + "import torch"], check=True, env=ENV)


def import_libraries(paused: bool = False) -> None:
    subprocess.run([sys.executable, "-c", (PAUSED if paused else "") + LIBRARIES], check=True, env=ENV)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, required=True, help="a store holding a finished run (e.g. of tiny)")
    ap.add_argument("--stages", default="", help="comma-separated stage names (default: every stage found)")
    ap.add_argument("--code", action="append", default=[], help="NAME=DIR: also time the code in DIR")
    ap.add_argument("--pairs", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=1, help="untimed rounds after the first start of each stage")
    args = ap.parse_args()
    contexts = stage_contexts(args.store, [s for s in args.stages.split(",") if s] or None)
    codes = {"this": Path(__file__).resolve().parents[2]}
    for item in args.code:
        name, _, folder = item.partition("=")
        if not name or not folder or not Path(folder, "pipeline", "entry.py").is_file():
            raise SystemExit(f"error: --code {item!r}: want NAME=DIR, DIR a checkout holding pipeline/entry.py")
        codes[name] = Path(folder).resolve()
    root = Path(tempfile.mkdtemp(prefix="bench-startup-"))
    for stage, ctx in list(contexts.items()):  # one untimed start each: warms the page cache, finds the silent
        try:
            start_rank(codes["this"], ctx, root)
        except NoProgress:
            print(f"skipped: stage {stage} finished without a progress record (no start-up to time)")
            del contexts[stage]
    variants = {
        "import torch": import_torch,
        "libraries": import_libraries,
        "import torch, paused": lambda: import_torch(paused=True),
        "libraries, paused": lambda: import_libraries(paused=True),
    }
    for stage, ctx in contexts.items():
        for name, code in codes.items():
            variants[f"{stage} [{name}]"] = lambda code=code, ctx=ctx: start_rank(code, ctx, root)
    try:
        result = paired(variants, pairs=args.pairs, warmup=args.warmup, cpu_clock=None)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; {result.load.text()}")
    print(f"rounds: {result.pairs} (+{args.warmup} warm-up), interleaved; OMP_NUM_THREADS=1 in every rank")
    floor = result.spread("import torch")
    print(f"floor, python -c 'import torch': {floor.text(3)} s")
    print(
        f"libraries floor, python -c '{LIBRARIES}': {result.spread('libraries').text(3)} s, "
        f"{result.ratio('libraries', 'import torch').text(2)} × the torch floor"
    )
    for what in ("import torch", "libraries"):
        paused = f"{what}, paused"
        print(
            f"{what} with the cycle collector paused, as a rank imports: {result.spread(paused).text(3)} s, "
            f"{result.ratio(paused, what).text(2)} × the same with it on"
        )
    print(
        "| stage | code | start-up (s), median (IQR, min-max) | start-up / floor, paired (goal ≤ 1.5) "
        "| start-up / libraries floor | start-up / libraries floor, collector paused |"
    )
    print("|---|---|---|---|---|---|")
    for stage in contexts:
        for name in codes:
            key = f"{stage} [{name}]"
            ratio = result.ratio(key, "import torch")
            mark = "met" if ratio.median <= GOAL else "not met"
            libs, libs_paused = result.ratio(key, "libraries"), result.ratio(key, "libraries, paused")
            print(
                f"| {stage} | {name} | {result.spread(key).text(3)} | {ratio.text(2)} {mark} | {libs.text(2)} "
                f"| {libs_paused.text(2)} |"
            )


if __name__ == "__main__":
    main()
