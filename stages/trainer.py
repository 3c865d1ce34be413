"""The resumable training loop shared by every training stage.

A stage describes its training as a `TrainTask` (callbacks that build the model, the
optimizer/scheduler and the data source, and a step function returning loss terms) and
calls `train(ctx, config, task)`.  The loop owns what every stage needs alike:

* seeding: one seed; per-rank generators derived from (seed, step, rank);
* DDP wrapping when world_size > 1, gradient accumulation (no_sync on the inner
  micro-batches), gradient clipping, optional bf16 autocast;
* checkpoints through `CheckpointManager` every `save_every` steps and at the end,
  resume from the newest committed one (`resumed_from_step` in the summary);
* preemption: SIGTERM/SIGUSR2 only set a flag; at the next step boundary all ranks
  agree through all_reduce(MAX), save together and exit with EXIT_PREEMPTED;
* NaN/inf detection: stop with one line naming the step, exit EXIT_NONFINITE, save
  nothing after it;
* metrics (run/metrics.jsonl, TensorBoard under run/tb/), a progress line on rank 0
  and `progress.json` in the work directory for the engine.

Final outputs in `ctx.out_dir`: `model.safetensors` (deterministic bytes) and
`train_state.json`.  On CPU a killed-and-resumed run ends bit-identical to an
uninterrupted one.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import random
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Protocol

from artifacts.atomic import write_json, write_text
from base.errors import UserError
from pipeline.program import EXIT_NONFINITE, EXIT_PREEMPTED, StageContext

PREEMPT_SIGNALS = (signal.SIGTERM, signal.SIGUSR2)


def derive_seed(seed: int, *parts: Any) -> int:
    """A 63-bit seed for one named stream, stable across runs and machines."""
    digest = hashlib.sha256(repr((int(seed),) + parts).encode()).digest()
    return int.from_bytes(digest[:8], "little") & ((1 << 63) - 1)


class TrainingStopped(SystemExit):
    """Ends the stage process early with an exit code the engine understands."""

    def __init__(self, code: int, message: str):
        super().__init__(code)
        self.message = message


@dataclass
class TrainConfig:
    steps: int
    save_every: int = 3000
    keep_last: int = 2
    grad_clip: float = 1.0          # max global grad norm; <= 0 disables clipping
    grad_accum: int = 1             # micro-batches per optimizer step
    bf16: bool = False              # autocast the step function to bfloat16
    log_every: int = 1              # metrics.jsonl / TensorBoard every N steps
    progress_every_s: float = 5.0   # progress line and progress.json cadence

    def validate(self) -> None:
        for name in ("steps", "grad_accum", "log_every"):
            if getattr(self, name) < 1:
                raise UserError(f"trainer {name} must be >= 1, got {getattr(self, name)}")


class DataSource(Protocol):
    """Batches in a deterministic order with an exactly restorable position.

    `global_batch` is the number of samples all ranks together take per micro-batch.
    A source that also defines `seek(samples_seen)` can be resumed on another world
    size (its position is a function of the global sample count).
    """

    global_batch: int

    def next_batch(self) -> Any: ...

    def state_dict(self) -> dict[str, int]: ...

    def load_state_dict(self, state: dict[str, int]) -> None: ...


@dataclass(frozen=True)
class DataSpec:
    seed: int
    rank: int
    world_size: int


@dataclass
class StepInfo:
    step: int          # 1-based index of the optimizer step being computed
    micro: int         # micro-batch index within the step
    rank: int
    world_size: int
    device: Any
    generator: Any     # this rank's torch.Generator (noise, timesteps, dropout masks)


@dataclass
class TrainTask:
    build_model: Callable[[Any], Any]                        # (init generator) -> nn.Module
    build_optimizer: Callable[[Any, int], tuple[Any, Any]]   # (model, steps) -> (optim, sched|None)
    build_data: Callable[[DataSpec], DataSource]
    step: Callable[[Any, Any, StepInfo], dict[str, Any]]     # -> loss terms, "loss" is optimized
    name: str = "train"


class ShuffledSource:
    """Epoch-shuffled batches over `num_samples` indexed samples, split across ranks.

    Each epoch's order is a permutation drawn from a generator seeded by
    (seed, epoch), so the position is just (epoch, batch) and depends only on the
    global number of samples consumed.  Rank r takes its slice of each global batch.
    The ragged tail of an epoch is skipped so every global batch is whole.
    """

    def __init__(
        self,
        fetch: Callable[[Any], Any],
        num_samples: int,
        global_batch: int,
        spec: DataSpec,
        where: str = "data",
    ):
        if global_batch < 1 or global_batch % spec.world_size:
            raise UserError(
                f"{where}: batch size {global_batch} is not a positive multiple of "
                f"world size {spec.world_size}"
            )
        if num_samples < global_batch:
            raise UserError(f"{where}: {num_samples} samples < batch size {global_batch}")
        self.fetch = fetch
        self.num_samples = num_samples
        self.global_batch = global_batch
        self.local_batch = global_batch // spec.world_size
        self.batches_per_epoch = num_samples // global_batch
        self.seed = spec.seed
        self.rank = spec.rank
        self.epoch = 0
        self.batch = 0
        self._order: tuple[int, Any] | None = None

    def _permutation(self):
        import torch

        if self._order is None or self._order[0] != self.epoch:
            gen = torch.Generator().manual_seed(derive_seed(self.seed, "data-order", self.epoch))
            self._order = (self.epoch, torch.randperm(self.num_samples, generator=gen))
        return self._order[1]

    def next_batch(self) -> Any:
        start = self.batch * self.global_batch + self.rank * self.local_batch
        indices = self._permutation()[start : start + self.local_batch]
        self.batch += 1
        if self.batch == self.batches_per_epoch:
            self.epoch, self.batch = self.epoch + 1, 0
        return self.fetch(indices)

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "batch": self.batch, "global_batch": self.global_batch}

    def load_state_dict(self, state: dict[str, int]) -> None:
        if int(state["global_batch"]) != self.global_batch:
            raise UserError(
                f"data position was saved for batch size {state['global_batch']}, "
                f"this run uses {self.global_batch}"
            )
        self.epoch, self.batch = int(state["epoch"]), int(state["batch"])

    def seek(self, samples_seen: int) -> None:
        if samples_seen % self.global_batch:
            raise UserError(
                f"data position: {samples_seen} samples is not a whole number of "
                f"batches of {self.global_batch}"
            )
        self.epoch, self.batch = divmod(samples_seen // self.global_batch, self.batches_per_epoch)


# -- per-rank state ----------------------------------------------------------------


def _seed_globals(seed: int, rank: int, step: int) -> None:
    """Seed the process-global RNGs that library code may still draw from."""
    import numpy as np
    import torch

    torch.manual_seed(derive_seed(seed, "torch-global", rank, step))
    np.random.seed(derive_seed(seed, "numpy-global", rank, step) % 2**32)
    random.seed(derive_seed(seed, "python-global", rank, step))


def _stream_seed(seed: int, rank: int, step: int) -> int:
    return derive_seed(seed, "rank-stream", rank, step)


def capture_rank_state(stream, data: DataSource) -> dict[str, Any]:
    """This rank's RNG states and data position as tensors (for per-rank keys)."""
    import numpy as np
    import torch

    _, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state()
    py_version, py_internal, py_gauss = random.getstate()
    state = {
        "rng.torch": torch.get_rng_state(),
        "rng.stream": stream.get_state(),
        "rng.numpy_keys": torch.from_numpy(np_keys.astype(np.int64)),
        "rng.numpy_meta": torch.tensor([np_pos, np_has_gauss, np_gauss], dtype=torch.float64),
        "rng.python": torch.tensor(py_internal, dtype=torch.int64),
        "rng.python_meta": torch.tensor(
            [py_version, py_gauss is not None, py_gauss or 0.0], dtype=torch.float64
        ),
    }
    if torch.cuda.is_available():
        state["rng.cuda"] = torch.cuda.get_rng_state()
    for key, value in data.state_dict().items():
        state[f"data.{key}"] = torch.tensor(int(value), dtype=torch.int64)
    return state


def restore_rank_state(state: dict[str, Any], stream, data: DataSource) -> None:
    import numpy as np
    import torch

    torch.set_rng_state(state["rng.torch"])
    stream.set_state(state["rng.stream"])
    meta = state["rng.numpy_meta"].tolist()
    np.random.set_state(
        ("MT19937", state["rng.numpy_keys"].numpy().astype(np.uint32), int(meta[0]), int(meta[1]), meta[2])
    )
    py_meta = state["rng.python_meta"].tolist()
    random.setstate(
        (int(py_meta[0]), tuple(state["rng.python"].tolist()), py_meta[2] if py_meta[1] else None)
    )
    if "rng.cuda" in state:
        torch.cuda.set_rng_state(state["rng.cuda"])
    data.load_state_dict(
        {k[len("data."):]: int(v) for k, v in state.items() if k.startswith("data.")}
    )


# -- signals -----------------------------------------------------------------------


class _PreemptFlag:
    """SIGTERM/SIGUSR2 only record themselves; the loop acts at a step boundary."""

    def __init__(self) -> None:
        self.signum = 0
        self._previous: dict[int, Any] = {}

    def _handle(self, signum, _frame) -> None:
        self.signum = signum

    def install(self) -> None:
        for sig in PREEMPT_SIGNALS:
            self._previous[sig] = signal.signal(sig, self._handle)

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


# -- reporting (rank 0) --------------------------------------------------------------


class _Reporter:
    """metrics.jsonl, TensorBoard, the progress line and progress.json.

    The engine clears out/ before each attempt, so the metrics history also lives in
    `checkpoint_dir/metrics.jsonl`; a resumed run carries the records up to its resume
    step into the new run/metrics.jsonl (and TensorBoard), dropping the steps that
    were computed after the last checkpoint and are about to be recomputed.
    """

    def __init__(self, ctx: StageContext, cfg: TrainConfig, start: int, active: bool):
        self.ctx, self.cfg, self.start, self.active = ctx, cfg, start, active
        self.t0 = time.monotonic()
        self.last_emit = -math.inf
        self.printed = -1
        self.metrics = None
        self.tb = None
        self.bar = None
        if not active:
            return
        ctx.run_dir.mkdir(parents=True, exist_ok=True)
        from torch.utils.tensorboard import SummaryWriter

        self.tb = SummaryWriter(log_dir=str(ctx.run_dir / "tb"))
        history_path = ctx.checkpoint_dir / "metrics.jsonl"
        kept = [r for r in _read_records(history_path) if r["step"] <= start] if start else []
        text = "".join(json.dumps(r, sort_keys=True) + "\n" for r in kept)
        write_text(history_path, text)
        (ctx.run_dir / "metrics.jsonl").write_text(text)
        for r in kept:
            self._tb_scalars(r)
        self.history = open(history_path, "a", encoding="utf-8")
        self.metrics = open(ctx.run_dir / "metrics.jsonl", "a", encoding="utf-8")
        if sys.stdout.isatty():
            from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

            self.bar = Progress(
                TextColumn(f"{ctx.stage}"), BarColumn(),
                TextColumn("step {task.completed}/{task.total}"),
                TextColumn("loss {task.fields[loss]}"), TextColumn("{task.fields[rate]} it/s"),
                TimeRemainingColumn(),
            )
            self.bar.start()
            self.task = self.bar.add_task("train", total=cfg.steps, completed=start, loss="-", rate="-")

    def rate_eta(self, step: int) -> tuple[float, float]:
        elapsed = time.monotonic() - self.t0
        done = step - self.start
        rate = done / elapsed if elapsed > 0 and done > 0 else 0.0
        eta = (self.cfg.steps - step) / rate if rate > 0 else float("nan")
        return rate, eta

    def record(self, record: dict[str, Any]) -> None:
        if not self.active:
            return
        line = json.dumps(record, sort_keys=True) + "\n"
        for f in (self.metrics, self.history):
            f.write(line)
            f.flush()
        self._tb_scalars(record)

    def _tb_scalars(self, record: dict[str, Any]) -> None:
        for key, value in record.items():
            if key != "step" and isinstance(value, (int, float)):
                self.tb.add_scalar(key.replace(".", "/"), value, record["step"])

    def progress(self, step: int, loss: float | None, state: str = "running", force: bool = False,
                 **more: Any) -> None:
        if not self.active:
            return
        now = time.monotonic()
        if not force and now - self.last_emit < self.cfg.progress_every_s:
            return
        self.last_emit = now
        rate, eta = self.rate_eta(step)
        finite_loss = loss if loss is not None and math.isfinite(loss) else None
        write_json(
            self.ctx.work_dir / "progress.json",
            {"step": step, "total": self.cfg.steps, "loss": finite_loss,
             "eta_s": round(eta, 1) if math.isfinite(eta) else None, "state": state, **more},
        )
        loss_text = f"{loss:.5g}" if loss is not None else "-"
        if self.bar is not None:
            self.bar.update(self.task, completed=step, loss=loss_text, rate=f"{rate:.2f}")
        elif step != self.printed:
            self.printed = step
            eta_text = f"{eta:.0f}s" if math.isfinite(eta) else "-"
            print(f"[{self.ctx.stage}] step {step}/{self.cfg.steps} loss {loss_text} "
                  f"{rate:.2f} it/s eta {eta_text}", flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()
        if self.tb is not None:
            self.tb.close()
        if self.metrics is not None:
            self.metrics.close()
            self.history.close()


def _read_records(path: Path) -> list[dict[str, Any]]:
    """Metric records from a JSONL history; a torn last line (killed mid-write) is skipped."""
    records = []
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        return records
    for line in lines:
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(record, dict) and isinstance(record.get("step"), int):
            records.append(record)
    return records


# -- the loop ------------------------------------------------------------------------


def _dist():
    import torch.distributed as dist

    return dist if dist.is_available() and dist.is_initialized() else None


def _device(ctx: StageContext):
    import torch

    if torch.cuda.is_available():
        return torch.device("cuda", ctx.local_rank)
    return torch.device("cpu")


def _build_model(task: TrainTask, seed: int):
    import torch

    # Default initialisers draw from the global generator: fork and seed it so the
    # model is the same on every rank and every attempt, and the global stream of
    # the training steps is unaffected.
    init_seed = derive_seed(seed, "model-init")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(init_seed)
        return task.build_model(torch.Generator().manual_seed(init_seed))


def _reduce_mean(values: list[float], device) -> list[float]:
    import torch

    dist = _dist()
    if dist is None:
        return values
    t = torch.tensor(values, dtype=torch.float64, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return (t / dist.get_world_size()).tolist()


def train(ctx: StageContext, cfg: TrainConfig, task: TrainTask) -> dict[str, Any]:
    """Run (or resume) training to `cfg.steps`; returns the stage summary.

    Raises TrainingStopped(EXIT_PREEMPTED) after a signal-triggered save and
    TrainingStopped(EXIT_NONFINITE) on a NaN/inf loss or gradient norm.
    """
    cfg.validate()
    wall0 = time.monotonic()
    # Installed first so a signal during setup or load is acted on at the first step
    # boundary instead of killing the process.
    flag = _PreemptFlag()
    flag.install()
    try:
        return _train(ctx, cfg, task, flag, wall0)
    finally:
        flag.restore()


def _train(ctx: StageContext, cfg: TrainConfig, task: TrainTask, flag: _PreemptFlag,
           wall0: float) -> dict[str, Any]:
    import torch
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

    from artifacts.checkpoint import CheckpointManager, export_safetensors, step_name

    dist = _dist()
    rank, world = (dist.get_rank(), dist.get_world_size()) if dist else (0, 1)
    device = _device(ctx)

    _seed_globals(ctx.seed, rank, 0)
    stream = torch.Generator(device=device)
    stream.manual_seed(_stream_seed(ctx.seed, rank, 0))
    model = _build_model(task, ctx.seed).to(device)
    optimizer, scheduler = task.build_optimizer(model, cfg.steps)
    data = task.build_data(DataSpec(ctx.seed, rank, world))
    samples_per_step = data.global_batch * cfg.grad_accum

    manager = CheckpointManager(ctx.checkpoint_dir, cfg.save_every, cfg.keep_last)
    manager.prepare()
    step, resumed_from = 0, None
    latest = manager.latest_step()
    if latest is not None:
        folder = manager.step_dir(latest)
        if latest > cfg.steps:
            raise UserError(f"{folder}: checkpoint step {latest} is beyond steps={cfg.steps}")
        restored = manager.load(
            latest, model=model, optimizer=optimizer, scheduler=scheduler,
            rank_state=capture_rank_state(stream, data),
        )
        saved_sps = restored.extra.get("samples_per_step")
        if saved_sps != samples_per_step:
            raise UserError(
                f"{folder}: saved with {saved_sps} samples per step, this run takes "
                f"{samples_per_step} (batch size or grad_accum changed)"
            )
        if restored.rank_state is not None:
            restore_rank_state(restored.rank_state, stream, data)
        else:
            # Another world size: model/optimizer were resharded by DCP; the data position
            # follows from the global sample count, RNG streams restart from (seed, step, rank).
            seek = getattr(data, "seek", None)
            if seek is None:
                raise UserError(
                    f"{folder}: saved with {restored.saved_world_size} ranks; data source "
                    f"{type(data).__name__} cannot be repositioned for {world} ranks "
                    f"(rerun with {restored.saved_world_size})"
                )
            seek(latest * samples_per_step)
            _seed_globals(ctx.seed, rank, latest)
            stream.manual_seed(_stream_seed(ctx.seed, rank, latest))
            if rank == 0:
                print(
                    f"notice: {folder.name} was saved with {restored.saved_world_size} ranks, "
                    f"resuming on {world}: model/optimizer resharded, data position recomputed "
                    f"from {latest * samples_per_step} samples, per-rank RNG re-derived from "
                    f"(seed, step {latest}, rank)",
                    file=sys.stderr, flush=True,
                )
        step = resumed_from = latest

    wrapped = model
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        wrapped = DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None
        )
    params = [p for p in model.parameters() if p.requires_grad]

    def save(at: int) -> None:
        manager.save(
            at, model=model, optimizer=optimizer, scheduler=scheduler,
            rank_state=capture_rank_state(stream, data),
            extra={"samples_seen": at * samples_per_step, "samples_per_step": samples_per_step,
                   "seed": ctx.seed, "steps": cfg.steps},
        )
        saved.append(at)

    saved: list[int] = []
    reporter = _Reporter(ctx, cfg, step, active=rank == 0)
    last_terms: dict[str, float] = {}
    try:
        reporter.progress(step, None, force=True)
        while step < cfg.steps:
            t_step = time.perf_counter()
            waited = 0.0
            current = step + 1
            optimizer.zero_grad(set_to_none=True)
            sums: dict[str, Any] = {}
            for micro in range(cfg.grad_accum):
                t_wait = time.perf_counter()
                batch = data.next_batch()
                waited += time.perf_counter() - t_wait
                info = StepInfo(current, micro, rank, world, device, stream)
                inner = world > 1 and micro < cfg.grad_accum - 1
                with wrapped.no_sync() if inner else contextlib.nullcontext():
                    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.bf16):
                        terms = task.step(wrapped, batch, info)
                    if "loss" not in terms:
                        raise KeyError(f"{task.name}: step function returned no 'loss' term")
                    (terms["loss"].float() / cfg.grad_accum).backward()
                for key, value in terms.items():
                    v = value.detach().float() / cfg.grad_accum
                    sums[key] = sums[key] + v if key in sums else v
            if cfg.grad_clip > 0:
                grad_norm = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            else:
                grad_norm = torch.nn.utils.get_total_norm([p.grad for p in params if p.grad is not None])
            if hasattr(grad_norm, "full_tensor"):  # a DTensor under FSDP2
                grad_norm = grad_norm.full_tensor()
            loss_local = float(sums["loss"])
            bad = not (math.isfinite(loss_local) and math.isfinite(float(grad_norm)))
            flags = torch.tensor([float(bad), float(flag.signum)], device=device)
            if dist is not None:
                dist.all_reduce(flags, op=dist.ReduceOp.MAX)
            if flags[0].item() > 0:
                last = saved[-1] if saved else manager.latest_step()
                kept = step_name(last) if last is not None else "none"
                message = (
                    f"non-finite loss at step {current} (loss {loss_local}, grad norm "
                    f"{float(grad_norm)} on rank {rank}); stopped without saving, last "
                    f"checkpoint {kept} kept"
                )
                if rank == 0:
                    print(f"error: {ctx.stage}: {message}", file=sys.stderr, flush=True)
                reporter.progress(step, None, state="nonfinite", force=True,
                                  exit_code=EXIT_NONFINITE, message=message)
                raise TrainingStopped(EXIT_NONFINITE, message)
            lr = optimizer.param_groups[0]["lr"]
            optimizer.step()
            if scheduler is not None:
                scheduler.step()
            step = current

            if step % cfg.log_every == 0 or step == cfg.steps:
                keys = sorted(sums)
                means = _reduce_mean([float(sums[k]) for k in keys], device)
                last_terms = dict(zip(keys, means))
                dt = time.perf_counter() - t_step
                record = {"step": step, "lr": lr, "grad_norm": float(grad_norm),
                          "samples_per_s": samples_per_step / dt if dt > 0 else 0.0,
                          "data_wait_frac": waited / dt if dt > 0 else 0.0}
                record.update({f"loss.{k}" if k != "loss" else "loss": v for k, v in last_terms.items()})
                reporter.record(record)
            loss_now = last_terms.get("loss", loss_local)
            preempt = flags[1].item() > 0
            if manager.due(step) or step == cfg.steps or preempt:
                save(step)
            reporter.progress(step, loss_now)
            if preempt and step < cfg.steps:
                name = signal.Signals(int(flags[1].item())).name
                message = f"preempted by {name} at step {step}; saved {step_name(step)}"
                if rank == 0:
                    print(f"{ctx.stage}: {message}", file=sys.stderr, flush=True)
                reporter.progress(step, loss_now, state="preempted", force=True,
                                  exit_code=EXIT_PREEMPTED, message=message)
                raise TrainingStopped(EXIT_PREEMPTED, message)

        # Final weights in a deterministic form; the last DCP checkpoint stays for resume.
        full = get_model_state_dict(model, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
        if rank == 0:
            ctx.out_dir.mkdir(parents=True, exist_ok=True)
            export_safetensors(ctx.out_dir / "model.safetensors", full)
            write_json(ctx.out_dir / "train_state.json",
                       {"step": step, "samples_seen": step * samples_per_step, "seed": ctx.seed})
        reporter.progress(step, last_terms.get("loss"), state="done", force=True)
    finally:
        reporter.close()

    return {
        "step": step,
        "resumed_from_step": resumed_from,
        "world_size": world,
        "samples_seen": step * samples_per_step,
        "final_loss": last_terms.get("loss"),
        "final_terms": last_terms,
        "checkpoints_saved": saved,
        "wall_s": round(time.monotonic() - wall0, 3),
    }
