"""The process torchrun starts for every stage: `python -m pipeline.entry --context F`.

It sets up torch.distributed when there is more than one rank (gloo on CPU, NCCL on
CUDA), builds the `StageContext`, runs the program's `main`, and on rank 0 writes the
returned summary to `out/run/summary.json` for the engine.  User errors become exit 2
with their one-line message; nothing else is swallowed.

A rank never outlives the torchrun agent that started it: it asks the kernel for
SIGKILL when its parent dies (an OOM-killed agent would otherwise leave ranks that go
on committing checkpoints nobody registers, racing the rerun), and it lists itself in
the stage lock so a rerun waits for it rather than racing it.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import signal
import sys
import threading
from pathlib import Path

from artifacts.locks import register_worker
from base.errors import RunError, UserError
from pipeline import collector
from pipeline.program import EXIT_BAD_INPUT, StageContext, load_program

PR_SET_PDEATHSIG = 1  # linux/prctl.h
PARENT_POLL_S = 1.0
_BEATS: list = []  # this rank's registrations in the stage lock (WorkerBeat), left at exit


def die_with_parent() -> None:
    """SIGKILL this process when its parent (the torchrun agent) dies.  Linux's
    parent-death signal where there is one, a watchdog thread elsewhere; a parent
    that died before the signal was armed is caught by comparing parent pids."""
    parent = os.getppid()
    armed = False
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        armed = libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0
    if os.getppid() != parent:
        os.kill(os.getpid(), signal.SIGKILL)
    if not armed:

        def watch() -> None:
            while os.getppid() == parent:
                threading.Event().wait(PARENT_POLL_S)
            os.kill(os.getpid(), signal.SIGKILL)

        threading.Thread(target=watch, daemon=True, name="parent-watchdog").start()


def _init_distributed(world_size: int) -> None:
    if world_size <= 1:
        return
    import torch
    import torch.distributed as dist

    if torch.cuda.is_available():
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
        dist.init_process_group("cuda:nccl,cpu:gloo")
    else:
        dist.init_process_group("gloo")


def _shutdown_distributed(clean: bool) -> None:
    """Leave the process group.  After a clean finish the ranks meet first: a rank that
    tears down its gloo connections while a peer still uses them makes that peer abort
    ("terminate called without an active exception")."""
    if "torch" not in sys.modules:
        return
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        if clean:
            dist.barrier()
        dist.destroy_process_group()


# What decides which CPU kernels run, and so the last bits of every result: the vector
# extensions the (virtual) CPU exposes, and the variables that cap what torch's own kernels
# (ATen), oneDNN (convolutions) and MKL may use.
VECTOR_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "avx512_fp16", "amx_tile", "amx_bf16")
KERNEL_CAPS = ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA", "MKL_ENABLE_INSTRUCTIONS", "MKL_CBWR")


def _cpu() -> dict:
    """The first processor's name (with family and model: a virtual machine's name
    alone, "AMD EPYC", hides the generation) and its vector extensions, from
    /proc/cpuinfo; empty where there is none."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return {}
    fields: dict[str, str] = {}
    for line in text.splitlines():
        if not line.strip():
            break  # the first processor's block is enough
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    if "model name" not in fields:
        return {}
    flags = set(fields.get("flags", "").split())
    return {
        "cpu": f"{fields['model name']} (family {fields.get('cpu family')}, model {fields.get('model')})",
        "cpu_vector": " ".join(f for f in VECTOR_FLAGS if f in flags),
    }


def _environment(world_size: int) -> dict:
    """What only the stage process can see: CPU, torch build, device, threads.  A program
    that never imported torch is not made to pay for importing it here."""
    record = {
        "world_size": world_size,
        "restart_count": int(os.environ.get("TORCHELASTIC_RESTART_COUNT", 0)),
        **_cpu(),
        "kernel_caps": " ".join(f"{k}={os.environ[k]}" for k in KERNEL_CAPS if k in os.environ),
    }
    torch = sys.modules.get("torch")
    if torch is not None:
        cuda = torch.cuda.is_available()
        record.update(
            torch=torch.__version__,
            cuda=torch.version.cuda,
            device=torch.cuda.get_device_name(0) if cuda else "cpu",
            threads=torch.get_num_threads(),
            # The vector width ATen's kernels (softmax and attention among them) run at.
            cpu_capability=torch.backends.cpu.get_cpu_capability(),
        )
    return record


def stage_said(stage: str, exc: Exception) -> str:
    """A stage's error, once prefixed with its name: many stages already say
    "stage NAME: ..." (or "stage NAME.params...") themselves."""
    text = str(exc)
    return text if text.startswith((f"stage {stage}:", f"stage {stage}.")) else f"stage {stage}: {text}"


def run(context_path: Path) -> int:
    data = json.loads(Path(context_path).read_text())
    ctx = StageContext.from_json(data)
    if ctx.extra.get("lock"):
        _BEATS.append(register_worker(Path(ctx.extra["lock"]), ctx.extra["lock_token"], role=f"rank {ctx.rank}"))
    loaded = load_program(ctx.program, f"stage {ctx.stage}")
    _init_distributed(ctx.world_size)
    clean = False
    try:
        summary = loaded.main(ctx) or {}
        clean = True
    except UserError as exc:
        print(f"error: {stage_said(ctx.stage, exc)}", file=sys.stderr, flush=True)
        return EXIT_BAD_INPUT
    except RunError as exc:  # a failure with a one-line message of its own (a full disk)
        print(f"error: {stage_said(ctx.stage, exc)}", file=sys.stderr, flush=True)
        return exc.exit_code
    finally:
        _shutdown_distributed(clean)
    if ctx.is_rank0:
        from artifacts.atomic import write_json

        write_json(ctx.run_dir / "summary.json", summary)
        write_json(ctx.run_dir / "environment.json", _environment(ctx.world_size))
    return 0


def main(argv: list[str] | None = None) -> int:
    collector.pause_for_startup()  # until the first progress record (pipeline/collector.py)
    parser = argparse.ArgumentParser(prog="pipeline.entry")
    parser.add_argument("--context", required=True, type=Path)
    args = parser.parse_args(argv)
    if "TORCHELASTIC_RUN_ID" in os.environ:  # started by a torchrun agent
        die_with_parent()
    return run(args.context)


def exit_now(code: int) -> None:
    """End the rank once its work is committed and its process group destroyed: join our
    own threads (the lock heartbeat), flush, and leave without interpreter finalization.

    Why not a plain return: after a DistributedDataParallel model existed,
    `destroy_process_group` no longer frees the gloo backend (a reference torch keeps in
    C++ outlives the Python objects), so its worker threads (pt_gloo_runloop,
    gloo_tcp_loop) are still running at exit and cannot be joined from Python.  Tearing
    them down in the interpreter's and the C++ runtime's exit sequence is the likely way
    a finished rank aborted ("terminate called without an active exception", SIGABRT);
    `os._exit` skips that sequence.  Nothing is left to write by then: rank 0 wrote
    summary.json, checkpoints are committed, the process group is destroyed."""
    for beat in _BEATS:
        beat.leave()
    _BEATS.clear()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


if __name__ == "__main__":
    import faulthandler

    faulthandler.enable(all_threads=True)  # a crash on a rank prints every thread's stack
    exit_now(main())
