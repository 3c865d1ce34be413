"""The resumable training loop shared by every training program.

A program describes its training as a `TrainTask` of hooks and a `TrainConfig` and calls
`train(ctx, config, task)`.  The hooks, in the order the loop calls them:

    build_model(generator) -> model        once, under an RNG seeded from the run's seed
    parallelize(model, placement) -> module   DDP / FSDP2 / activation checkpointing;
                                           default: DDP when world_size > 1
    build_data(DataSpec) -> DataSource     the batches, with an exactly restorable position
    validate(model, k) -> values           the weights after k steps, for k % val_every == 0
                                           and after the last step (all ranks; timed apart);
                                           returns the validation figures ({name: float})
    step(module, batch, StepInfo) -> terms one micro-batch's loss terms ("loss" is optimised)
    export(model[, chosen]) -> dict        once at the end: write the exported weights (one
                                           gather, one write); returns summary additions;
                                           default: model.safetensors of the full state

With a `Selection` in the task, the exported weights are those of the best validation,
not the last: `validate`'s figures form the validation curve, which is part of every
checkpoint's state, and the weights of each new best are kept apart (`BestSnapshots`)
until no checkpoint or export can need them; `export(model, chosen)` gets the choice.

The optimizer and LR schedule are config objects in `TrainConfig` (`stages.optim`).  The
loop owns what every program needs alike:

* seeding: one seed; per-rank generators derived from (seed, step, rank);
* gradient accumulation (DDP's no_sync on the inner micro-batches), gradient clipping,
  optional bf16 autocast;
* checkpoints through `CheckpointManager` every `save_every` steps and at the end,
  resume from the newest committed one (`resumed_from_step` in the summary), also on
  another world size when the data source can `seek`;
* preemption: SIGTERM/SIGUSR2 only set a flag; at the next step boundary all ranks
  agree through all_reduce(MAX), save together and exit with EXIT_PREEMPTED;
* NaN/inf detection: a device-side record of the first non-finite loss or grad norm,
  read (no extra host sync) at the next log step, save or validation; stop with one
  line naming the step, the rank and loss or gradient, exit EXIT_NONFINITE, save
  nothing after it;
* metrics (run/metrics.jsonl, TensorBoard under run/tb/), a progress line on rank 0
  and `progress.json` in the work directory for the engine;
* checkpoint selection by validation (a `Selection`): the best validation's weights
  are exported, and a resumed run chooses as an uninterrupted one would.

Final outputs in `ctx.out_dir`: what `export` writes and `train_state.json`.  On CPU a
killed-and-resumed run ends bit-identical to an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import json
import math
import random
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from artifacts.atomic import write_json, write_text
from base.errors import UserError
from base.ranks import Ranks, distributed
from base.seeds import derive_seed
from pipeline.program import EXIT_NONFINITE, EXIT_PREEMPTED, StageContext
from stages.model_io import pick_device
from stages.optim import AdamW, Constant, Schedule, build_optimizer, build_schedule

PREEMPT_SIGNALS = (signal.SIGTERM, signal.SIGUSR2)


class TrainingStopped(SystemExit):
    """Ends the stage process early with an exit code the engine understands."""

    def __init__(self, code: int, message: str):
        super().__init__(code)
        self.message = message


@dataclass
class TrainConfig:
    steps: int
    optimizer: AdamW = field(default_factory=AdamW)
    schedule: Schedule = field(default_factory=Constant)
    save_every: int = 3000
    keep_last: int = 2
    grad_clip: float = 1.0  # max global grad norm; <= 0 disables clipping
    grad_accum: int = 1  # micro-batches per optimizer step
    bf16: bool = False  # autocast the step (and validation) to bfloat16
    log_every: int = 1  # metrics.jsonl / TensorBoard every N steps
    val_every: int = 0  # validate after every N-th step (0: after the last only)
    progress_every_s: float = 5.0  # progress line and progress.json cadence

    def validate(self) -> None:
        for name in ("steps", "grad_accum", "log_every"):
            if getattr(self, name) < 1:
                raise UserError(f"trainer {name} must be >= 1, got {getattr(self, name)}")
        if self.val_every < 0:
            raise UserError(f"trainer val_every must be >= 0, got {self.val_every}")
        self.optimizer.check("trainer optimizer")
        self.schedule.check("trainer schedule")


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


@dataclass(frozen=True)
class Placement:
    """Where this process trains."""

    rank: int
    world_size: int
    device: Any


def placement(ctx: StageContext) -> Placement:
    """This process's rank, the world size and its device (this rank's GPU, else the CPU)."""
    dist = distributed()
    rank, world = (dist.get_rank(), dist.get_world_size()) if dist else (0, 1)
    return Placement(rank, world, pick_device("auto", ctx.local_rank))


@dataclass
class StepInfo:
    step: int  # 1-based index of the optimizer step being computed
    micro: int  # micro-batch index within the step
    rank: int
    world_size: int
    device: Any
    generator: Any  # this rank's torch.Generator (noise, timesteps, dropout masks)


def replicate(model, where: Placement):
    """The default `parallelize`: DDP across ranks, the model itself on one rank."""
    if where.world_size == 1:
        return model
    from torch.nn.parallel import DistributedDataParallel

    return DistributedDataParallel(model, device_ids=[where.device.index] if where.device.type == "cuda" else None)


SELECT_MODES = ("max", "min")


@dataclass(frozen=True)
class Selection:
    """Which validated weights `train` exports: the best validation by `by`, pairs of
    (figure `validate` returns, "max" | "min"); the first decides, the others break its
    ties, and a full tie goes to the earliest step.  A non-finite figure ranks below every
    finite one.  Without a Selection the final weights are exported."""

    by: tuple[tuple[str, str], ...]

    @property
    def metric(self) -> str:
        return self.by[0][0]

    def check(self, where: str) -> None:
        if not self.by:
            raise UserError(f"{where}: selection needs at least one (figure, mode) pair")
        for key, mode in self.by:
            if mode not in SELECT_MODES:
                raise UserError(f"{where}: selection mode for {key!r} is {mode!r}, not one of {list(SELECT_MODES)}")

    def rank(self, record: dict[str, Any]) -> tuple:
        """Sort key of a curve record: the best record sorts first."""
        key: list[Any] = []
        for name, mode in self.by:
            value = record.get(name)
            finite = isinstance(value, (int, float)) and math.isfinite(value)
            key.append((0, value if mode == "min" else -value) if finite else (1, 0.0))
        return (*key, record["step"])

    def best(self, curve: list[dict[str, Any]]) -> dict[str, Any] | None:
        """The chosen record of a validation curve ({"step", figure: value, ...} each)."""
        return min(curve, key=self.rank) if curve else None


@dataclass(frozen=True)
class Chosen:
    """The validation whose weights were exported, and the curve it was chosen from."""

    step: int
    metric: str
    value: float | None
    by: tuple[tuple[str, str], ...]
    curve: list[dict[str, Any]]

    def as_json(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "metric": self.metric,
            "value": self.value,
            "by": [list(pair) for pair in self.by],
            "curve": self.curve,
        }


@dataclass
class TrainTask:
    """The hooks of one training program (see the module docstring for their order)."""

    build_model: Callable[[Any], Any]  # (init generator) -> nn.Module
    build_data: Callable[[DataSpec], DataSource]
    step: Callable[[Any, Any, StepInfo], dict[str, Any]]  # (module, batch, info) -> loss terms
    parallelize: Callable[[Any, Placement], Any] = replicate
    validate: Callable[[Any, int], dict[str, float] | None] | None = None  # (model, steps done) -> figures
    # (model) -> summary additions; with a selection (model, Chosen) -> summary additions
    export: Callable[..., dict[str, Any]] | None = None
    name: str = "train"
    selection: Selection | None = None  # export the best validation's weights, not the last


class EpochSource:
    """A DataSource over `num_samples` indexed samples, in epochs, split across ranks.

    `order(epoch)` is the epoch's permutation of the sample indices (every rank computes
    the same one); global batch b of an epoch is its slice [b*G, (b+1)*G), of which rank
    r takes the r-th 1/world part, handed to `fetch`.  The ragged tail of an epoch is
    skipped so every global batch is whole.  The position (epoch, batch) depends only on
    the global number of samples consumed, so `seek` can reposition for another world size.
    """

    def __init__(
        self,
        order: Callable[[int], Any],
        fetch: Callable[[Any], Any],
        num_samples: int,
        global_batch: int,
        spec: DataSpec,
        where: str = "data",
    ):
        if global_batch < 1 or global_batch % spec.world_size:
            raise UserError(
                f"{where}: batch size {global_batch} is not a positive multiple of world size {spec.world_size}"
            )
        if num_samples < global_batch:
            raise UserError(f"{where}: {num_samples} samples < batch size {global_batch}")
        self.order = order
        self.fetch = fetch
        self.global_batch = global_batch
        self.local_batch = global_batch // spec.world_size
        self.batches_per_epoch = num_samples // global_batch
        self.rank = spec.rank
        self.epoch = 0
        self.batch = 0
        self._order: tuple[int, Any] | None = None

    def _epoch_order(self):
        if self._order is None or self._order[0] != self.epoch:
            self._order = (self.epoch, self.order(self.epoch))
        return self._order[1]

    def next_batch(self) -> Any:
        start = self.batch * self.global_batch + self.rank * self.local_batch
        picked = self._epoch_order()[start : start + self.local_batch]
        self.batch += 1
        if self.batch == self.batches_per_epoch:
            self.epoch, self.batch = self.epoch + 1, 0
        return self.fetch(picked)

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "batch": self.batch, "global_batch": self.global_batch}

    def load_state_dict(self, state: dict[str, int]) -> None:
        if int(state["global_batch"]) != self.global_batch:
            raise UserError(
                f"data position was saved for batch size {state['global_batch']}, this run uses {self.global_batch}"
            )
        self.epoch, self.batch = int(state["epoch"]), int(state["batch"])

    def seek(self, samples_seen: int) -> None:
        if samples_seen % self.global_batch:
            raise UserError(
                f"data position: {samples_seen} samples is not a whole number of batches of {self.global_batch}"
            )
        self.epoch, self.batch = divmod(samples_seen // self.global_batch, self.batches_per_epoch)


class ShuffledSource(EpochSource):
    """An EpochSource whose epoch order is a permutation drawn from (seed, epoch)."""

    def __init__(
        self, fetch: Callable[[Any], Any], num_samples: int, global_batch: int, spec: DataSpec, where: str = "data"
    ):
        def order(epoch: int):
            import torch

            gen = torch.Generator().manual_seed(derive_seed(spec.seed, "data-order", epoch))
            return torch.randperm(num_samples, generator=gen)

        super().__init__(order, fetch, num_samples, global_batch, spec, where)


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
        "rng.python_meta": torch.tensor([py_version, py_gauss is not None, py_gauss or 0.0], dtype=torch.float64),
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
    random.setstate((int(py_meta[0]), tuple(state["rng.python"].tolist()), py_meta[2] if py_meta[1] else None))
    if "rng.cuda" in state:
        torch.cuda.set_rng_state(state["rng.cuda"])
    data.load_state_dict({k[len("data.") :]: int(v) for k, v in state.items() if k.startswith("data.")})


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
                TextColumn(f"{ctx.stage}"),
                BarColumn(),
                TextColumn("step {task.completed}/{task.total}"),
                TextColumn("loss {task.fields[loss]}"),
                TextColumn("{task.fields[rate]} it/s"),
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

    def progress(
        self,
        step: int,
        loss: float | None,
        state: str = "running",
        force: bool = False,
        loss_step: int | None = None,
        **more: Any,
    ) -> None:
        """`loss_step`: the step `loss` was logged at, when an earlier one (log_every > 1)."""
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
            {
                "step": step,
                "total": self.cfg.steps,
                "loss": finite_loss,
                "eta_s": round(eta, 1) if math.isfinite(eta) else None,
                "state": state,
                # the checkpoint step this attempt resumed from: the engine's lineage edge
                # for every checkpoint the attempt commits
                "resumed_from": self.start or None,
                **more,
            },
        )
        loss_text = f"{loss:.5g}" if loss is not None else "-"
        if loss is not None and loss_step is not None and loss_step != step:
            loss_text += f" (step {loss_step})"
        if self.bar is not None:
            self.bar.update(self.task, completed=step, loss=loss_text, rate=f"{rate:.2f}")
        elif step != self.printed:
            self.printed = step
            eta_text = f"{eta:.0f}s" if math.isfinite(eta) else "-"
            print(
                f"[{self.ctx.stage}] step {step}/{self.cfg.steps} loss {loss_text} {rate:.2f} it/s eta {eta_text}",
                flush=True,
            )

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


# -- the best validation's weights ---------------------------------------------------

BEST_DIR = "best"  # in checkpoint_dir
CURVE_KEY = "validation_curve"  # in each checkpoint's state.json extra


class BestSnapshots:
    """The full weights of validations that were the best so far, one safetensors file
    per step in `checkpoint_dir/best/`, written atomically by rank 0.

    A checkpoint holds the validation curve up to its step, so its best step follows from
    it; retention may delete that checkpoint's folder, never the weights its best needs.
    `prune` keeps the snapshot of the current best and of every complete checkpoint's
    best, and removes the rest (a new best's predecessor once no checkpoint names it, a
    killed attempt's snapshots past the checkpoint it resumes from, torn temporaries)."""

    def __init__(self, checkpoint_dir: Path, rank: int):
        self.dir = Path(checkpoint_dir) / BEST_DIR
        self.rank = rank

    def path(self, step: int) -> Path:
        from artifacts.checkpoint import step_name

        return self.dir / f"{step_name(step)}.safetensors"

    def write(self, step: int, model) -> None:
        """All ranks: gather the full weights (collective under FSDP2); rank 0 writes them."""
        from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

        from artifacts.checkpoint import export_safetensors

        full = get_model_state_dict(model, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
        if self.rank == 0:
            export_safetensors(self.path(step), full)

    def load_into(self, step: int, model) -> None:
        """All ranks: replace the model's weights by the snapshot of `step` (bit for bit)."""
        from torch.distributed.checkpoint.state_dict import StateDictOptions, set_model_state_dict

        from artifacts.checkpoint import read_safetensors

        path = self.path(step)
        if not path.is_file():
            raise UserError(f"{path}: the weights of the best validation (step {step}) are missing")
        state = read_safetensors(path, "best-validation weights")
        set_model_state_dict(model, state, options=StateDictOptions(full_state_dict=True, strict=True))

    def prune(self, keep: set[int]) -> None:
        """Rank 0: remove every file of the folder but the snapshots of `keep`."""
        if self.rank != 0 or not self.dir.is_dir():
            return
        wanted = {self.path(step).name for step in keep}
        removed = False
        for child in self.dir.iterdir():
            if child.name not in wanted:
                child.unlink(missing_ok=True)
                removed = True
        if removed:
            from artifacts.atomic import fsync_dir

            fsync_dir(self.dir)


# -- the loop ------------------------------------------------------------------------


def _build_model(task: TrainTask, seed: int):
    import torch

    # Default initialisers draw from the global generator: fork and seed it so the
    # model is the same on every rank and every attempt, and the global stream of
    # the training steps is unaffected.
    init_seed = derive_seed(seed, "model-init")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(init_seed)
        return task.build_model(torch.Generator().manual_seed(init_seed))


def export_weights(ctx: StageContext, model) -> dict[str, Any]:
    """The default `export`: the full state dict as `model.safetensors` (deterministic bytes)."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

    from artifacts.checkpoint import export_safetensors

    full = get_model_state_dict(model, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
    if ctx.is_rank0:
        export_safetensors(ctx.out_dir / "model.safetensors", full)
    return {}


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
        run = _Run(ctx, cfg, task)
        reporter = _Reporter(ctx, cfg, run.step, active=run.where.rank == 0)
        try:
            _loop(run, reporter, flag)
            extra = run.finish()
            if run.chosen is not None:
                extra = {"selection": run.chosen.as_json(), **extra}
            reporter.progress(run.step, run.last_terms.get("loss"), state="done", force=True)
        finally:
            reporter.close()
    finally:
        flag.restore()
    rate = (run.step - (run.resumed_from or 0)) / run.train_s if run.train_s > 0 else None  # this attempt's steps/s
    return {
        "step": run.step,
        "resumed_from_step": run.resumed_from,
        "world_size": run.where.world_size,
        "samples_seen": run.step * run.samples_per_step,
        "final_loss": run.last_terms.get("loss"),
        "final_terms": run.last_terms,
        "checkpoints_saved": run.saved,
        "validation_s": round(run.val_s, 3),
        "wall_s": round(time.monotonic() - wall0, 3),
        # This attempt's steps (a run record, outside every digest); validation and saves excluded.
        "throughput": {
            "samples_per_s": None if rate is None else rate * run.samples_per_step,
            "steps_per_s": rate,
            "train_s": round(run.train_s, 6),
        },
        **extra,
    }


def _loop(run: _Run, reporter: _Reporter, flag: _PreemptFlag) -> None:
    cfg = run.cfg
    reporter.progress(run.step, None, force=True)
    while run.step < cfg.steps:
        if cfg.val_every and run.step % cfg.val_every == 0:
            run.check_finite(reporter)
            run.validate()  # the weights after `step` steps (step 0: the start; again after a resume)
        t0 = time.perf_counter()
        sums, grad_norm, waited = run.forward_backward()
        signum = run.agree_signal(flag)
        run.watch.note(run.step + 1, sums["loss"], grad_norm)
        lr = run.optimizer_step()
        dt = time.perf_counter() - t0
        run.train_s += dt
        log = run.step % cfg.log_every == 0 or run.step == cfg.steps
        save = run.manager.due(run.step) or run.step == cfg.steps or bool(signum)
        if log or save:
            run.check_finite(reporter)  # before anything is logged or saved
        if log:
            reporter.record(run.record(sums, grad_norm, lr, dt, waited))
        loss = run.last_terms.get("loss")
        if save:
            run.save()
        reporter.progress(run.step, loss, loss_step=run.logged_step)
        if signum and run.step < cfg.steps:
            raise run.stop_preempted(reporter, signum, loss)


@dataclass(frozen=True)
class _NonFinite:
    """The first step whose loss or gradient norm was not finite, and the rank that saw it."""

    step: int
    rank: int
    loss_bad: bool
    grad_bad: bool
    loss: float
    grad_norm: float

    def describe(self) -> str:
        # "non-finite loss at step N" whenever the loss was: the words the stage's readers know.
        what = "loss" if self.loss_bad else "gradient"
        finite = "" if self.loss_bad else "; the loss was finite"
        return (
            f"non-finite {what} at step {self.step} on rank {self.rank} "
            f"(loss {self.loss}, grad norm {self.grad_norm}{finite})"
        )


class _FiniteWatch:
    """Which step first had a non-finite loss or grad norm on this rank, kept on the device.

    Noting a step is a few device ops and no host sync; `check` reads the record where the
    host waits anyway (a log step, a save, a validation), so a non-finite step is reported
    at the next of those, before anything is logged or saved.
    """

    LOSS, GRAD = 1.0, 2.0

    def __init__(self, device) -> None:
        import torch

        # step, kind (LOSS + GRAD bits; 0: all finite so far), loss, grad norm
        self.first = torch.zeros(4, dtype=torch.float64, device=device)
        self.pending = False  # steps noted since the last check

    def note(self, step: int, loss, grad_norm) -> None:
        import torch

        loss = loss.detach().to(self.first.device, torch.float64)
        grad_norm = grad_norm.detach().to(self.first.device, torch.float64)
        kind = (~torch.isfinite(loss)).to(torch.float64) * self.LOSS + (~torch.isfinite(grad_norm)).to(
            torch.float64
        ) * self.GRAD
        new = torch.stack([torch.full_like(kind, float(step)), kind, loss, grad_norm])
        self.first = torch.where((self.first[1] == 0) & (kind > 0), new, self.first)
        self.pending = True

    def check(self, ranks: Ranks, rank: int) -> _NonFinite | None:
        """All ranks together: the earliest non-finite step, on the lowest rank that saw it."""
        if not self.pending:
            return None
        self.pending = False
        rows = np.zeros((ranks.world_size, 4), dtype=np.float64)
        rows[rank] = self.first.cpu().numpy()
        rows = ranks.sum(rows.ravel()).reshape(ranks.world_size, 4)  # each rank fills its own row
        seen = [(int(row[0]), r) for r, row in enumerate(rows) if row[1] > 0]
        if not seen:
            return None
        step, r = min(seen)
        kind = int(rows[r][1])
        return _NonFinite(step, r, bool(kind & 1), bool(kind & 2), float(rows[r][2]), float(rows[r][3]))


class _Run:
    """One attempt's training state: model, optimizer, data, RNG stream, checkpoints."""

    def __init__(self, ctx: StageContext, cfg: TrainConfig, task: TrainTask):
        import torch

        from artifacts.checkpoint import CheckpointManager

        self.ctx, self.cfg, self.task = ctx, cfg, task
        self.where = where = placement(ctx)
        _seed_globals(ctx.seed, where.rank, 0)
        self.stream = torch.Generator(device=where.device)
        self.stream.manual_seed(_stream_seed(ctx.seed, where.rank, 0))
        self.model = _build_model(task, ctx.seed).to(where.device)
        # The optimizer is built after parallelize: under FSDP2 it holds the sharded parameters.
        self.module = task.parallelize(self.model, where)
        self.optimizer = build_optimizer(self.model, cfg.optimizer)
        self.scheduler = build_schedule(self.optimizer, cfg.schedule, cfg.steps)
        self.data = task.build_data(DataSpec(ctx.seed, where.rank, where.world_size))
        self.samples_per_step = self.data.global_batch * cfg.grad_accum
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        self.manager = CheckpointManager(
            ctx.checkpoint_dir,
            cfg.save_every,
            cfg.keep_last,
            # Under an engine, retention deletes only what it has registered (docs/checkpoints.md).
            registered_by_engine=bool(ctx.extra.get("registers_checkpoints")),
            log=ctx.log,
        )
        self.manager.prepare()
        self.saved: list[int] = []
        self.ranks = Ranks(where.world_size)
        self.watch = _FiniteWatch(where.device)
        self.last_terms: dict[str, float] = {}
        self.logged_step: int | None = None  # the step of last_terms
        self.val_s = 0.0
        self.train_s = 0.0  # in this attempt's steps (forward, backward, optimizer), for the throughput
        self.selection = task.selection
        if self.selection is not None:
            self.selection.check(f"{task.name}: trainer")
            if task.validate is None:
                raise UserError(f"{task.name}: trainer selection needs a validate hook")
        # The validation figures so far, {"step", figure: value} ascending: part of every
        # checkpoint, so a resumed run chooses among the same validations.
        self.curve: list[dict[str, Any]] = []
        self.best = BestSnapshots(ctx.checkpoint_dir, where.rank)
        self.chosen: Chosen | None = None
        self.resumed_from = self._resume()
        self.step = self.resumed_from or 0
        if self.selection is not None:
            self.best.prune(self._needed_snapshots())

    def _resume(self) -> int | None:
        latest = self.manager.resume_step(log=self.ctx.log)
        if latest is None:
            return None
        ctx, where = self.ctx, self.where
        folder = self.manager.step_dir(latest)
        if latest > self.cfg.steps:
            raise UserError(f"{folder}: checkpoint step {latest} is beyond steps={self.cfg.steps}")
        restored = self.manager.load(
            latest,
            model=self.model,
            optimizer=self.optimizer,
            scheduler=self.scheduler,
            rank_state=capture_rank_state(self.stream, self.data),
        )
        # Validations before `latest` (the one at `latest` itself runs again right away).
        self.curve = [dict(r) for r in restored.extra.get(CURVE_KEY, []) if r["step"] < latest]
        saved_sps = restored.extra.get("samples_per_step")
        if saved_sps != self.samples_per_step:
            raise UserError(
                f"{folder}: saved with {saved_sps} samples per step, this run takes "
                f"{self.samples_per_step} (batch size or grad_accum changed)"
            )
        if restored.rank_state is not None:
            restore_rank_state(restored.rank_state, self.stream, self.data)
            return latest
        # Another world size: model/optimizer were resharded by DCP; the data position
        # follows from the global sample count, RNG streams restart from (seed, step, rank).
        seek = getattr(self.data, "seek", None)
        if seek is None:
            raise UserError(
                f"{folder}: saved with {restored.saved_world_size} ranks; data source "
                f"{type(self.data).__name__} cannot be repositioned for {where.world_size} ranks "
                f"(rerun with {restored.saved_world_size})"
            )
        seek(latest * self.samples_per_step)
        _seed_globals(ctx.seed, where.rank, latest)
        self.stream.manual_seed(_stream_seed(ctx.seed, where.rank, latest))
        if where.rank == 0:
            ctx.log(
                f"notice: {folder.name} was saved with {restored.saved_world_size} ranks, "
                f"resuming on {where.world_size}: model/optimizer resharded, data position recomputed "
                f"from {latest * self.samples_per_step} samples, per-rank RNG re-derived from "
                f"(seed, step {latest}, rank)"
            )
        return latest

    def _autocast(self):
        import torch

        return torch.autocast(self.where.device.type, dtype=torch.bfloat16, enabled=self.cfg.bf16)

    def forward_backward(self) -> tuple[dict[str, Any], Any, float]:
        """One optimizer step's micro-batches: mean loss terms, global grad norm, data wait (s)."""
        import torch

        cfg, where = self.cfg, self.where
        self.optimizer.zero_grad(set_to_none=True)
        no_sync = getattr(self.module, "no_sync", None)  # DDP: reduce gradients once per step
        sums: dict[str, Any] = {}
        waited = 0.0
        for micro in range(cfg.grad_accum):
            t_wait = time.perf_counter()
            batch = self.data.next_batch()
            waited += time.perf_counter() - t_wait
            info = StepInfo(self.step + 1, micro, where.rank, where.world_size, where.device, self.stream)
            inner = no_sync is not None and micro < cfg.grad_accum - 1
            with no_sync() if inner else contextlib.nullcontext():
                with self._autocast():
                    terms = self.task.step(self.module, batch, info)
                if "loss" not in terms:
                    raise KeyError(f"{self.task.name}: step function returned no 'loss' term")
                (terms["loss"].float() / cfg.grad_accum).backward()
            for key, value in terms.items():
                v = value.detach().float() / cfg.grad_accum
                sums[key] = sums[key] + v if key in sums else v
        if cfg.grad_clip > 0:
            grad_norm = torch.nn.utils.clip_grad_norm_(self.params, cfg.grad_clip)
        else:
            grad_norm = torch.nn.utils.get_total_norm([p.grad for p in self.params if p.grad is not None])
        if hasattr(grad_norm, "full_tensor"):  # a DTensor under FSDP2
            grad_norm = grad_norm.full_tensor()
        return sums, grad_norm, waited

    def agree_signal(self, flag: _PreemptFlag) -> int:
        """All ranks together: the signal any rank got (0: none), so that all stop at one step."""
        return int(self.ranks.max(np.array([flag.signum], dtype=np.int64))[0])

    def check_finite(self, reporter: _Reporter) -> None:
        """All ranks together: raise when any rank saw a non-finite loss or grad norm since
        the last check (the first such step, on the lowest rank that saw it)."""
        bad = self.watch.check(self.ranks, self.where.rank)
        if bad is not None:
            raise self.stop_nonfinite(reporter, bad)

    def optimizer_step(self) -> float:
        """Apply the step; returns the lr it used."""
        lr = self.optimizer.param_groups[0]["lr"]
        self.optimizer.step()
        self.scheduler.step()
        self.step += 1
        return lr

    def record(self, sums: dict[str, Any], grad_norm, lr: float, dt: float, waited: float) -> dict[str, Any]:
        keys = sorted(sums)
        means = self.ranks.mean(np.array([float(sums[k]) for k in keys], dtype=np.float64))
        self.last_terms = dict(zip(keys, means.tolist()))
        self.logged_step = self.step
        record = {
            "step": self.step,
            "lr": lr,
            "grad_norm": float(grad_norm),
            "samples_per_s": self.samples_per_step / dt if dt > 0 else 0.0,
            "data_wait_frac": waited / dt if dt > 0 else 0.0,
        }
        record.update({f"loss.{k}" if k != "loss" else "loss": v for k, v in self.last_terms.items()})
        return record

    def save(self) -> None:
        self.manager.save(
            self.step,
            model=self.model,
            optimizer=self.optimizer,
            scheduler=self.scheduler,
            rank_state=capture_rank_state(self.stream, self.data),
            extra={
                "samples_seen": self.step * self.samples_per_step,
                "samples_per_step": self.samples_per_step,
                "seed": self.ctx.seed,
                "steps": self.cfg.steps,
                CURVE_KEY: self.curve,
            },
        )
        self.saved.append(self.step)
        if self.selection is not None:
            self.best.prune(self._needed_snapshots())  # retention may have retired a best's checkpoint

    def validate(self) -> None:
        if self.task.validate is None:
            return
        t0 = time.perf_counter()
        with self._autocast():
            values = self.task.validate(self.model, self.step)
        if self.selection is not None:
            self._add_to_curve(values)
        self.val_s += time.perf_counter() - t0

    def _add_to_curve(self, values: dict[str, float] | None) -> None:
        """Record this validation; keep its weights apart when it is the best so far (and
        not the last step's, which are exported as they are)."""
        missing = [key for key, _ in self.selection.by if key not in (values or {})]
        if missing:
            raise KeyError(f"{self.task.name}: validate returned no {missing[0]!r} (the selection needs it)")
        record = {"step": self.step, **self._agreed(values)}
        self.curve = [r for r in self.curve if r["step"] < self.step] + [record]
        if self.selection.best(self.curve)["step"] == self.step and self.step < self.cfg.steps:
            self.best.write(self.step, self.model)
            self.best.prune(self._needed_snapshots())

    def _agreed(self, values: dict[str, float]) -> dict[str, float]:
        """Rank 0's figures on every rank, so that all ranks choose alike."""
        keys = sorted(values)
        numbers = self.ranks.agree(np.array([float(values[k]) for k in keys], dtype=np.float64))
        return dict(zip(keys, numbers.tolist()))

    def _needed_snapshots(self) -> set[int]:
        """Steps whose best-validation weights a resume or the export may still load: the
        current best's and each complete checkpoint's best's."""
        curves = [self.curve]
        if self.where.rank == 0:
            curves += [self.manager.read_state(s)["extra"].get(CURVE_KEY, []) for s in self.manager.complete_steps()]
        return {best["step"] for best in map(self.selection.best, curves) if best is not None}

    def finish(self) -> dict[str, Any]:
        """The final validation and export, and train_state.json; returns the export's additions."""
        self.validate()
        if self.where.rank == 0:
            self.ctx.out_dir.mkdir(parents=True, exist_ok=True)
        state = {"step": self.step, "samples_seen": self.step * self.samples_per_step, "seed": self.ctx.seed}
        if self.selection is None:
            export = self.task.export or (lambda model: export_weights(self.ctx, model))
            extra = export(self.model) or {}
        else:
            best = self.selection.best(self.curve)
            if best["step"] != self.step:
                self.best.load_into(best["step"], self.model)
            self.chosen = Chosen(
                best["step"], self.selection.metric, best[self.selection.metric], self.selection.by, self.curve
            )
            if self.task.export is None:
                extra = export_weights(self.ctx, self.model)
            else:
                extra = self.task.export(self.model, self.chosen) or {}
            state["exported_step"] = best["step"]
        if self.where.rank == 0:
            write_json(self.ctx.out_dir / "train_state.json", state)
        return extra

    def stop_nonfinite(self, reporter: _Reporter, bad: _NonFinite) -> TrainingStopped:
        from artifacts.checkpoint import step_name

        last = self.saved[-1] if self.saved else self.manager.latest_step()
        kept = step_name(last) if last is not None else "none"
        message = f"{bad.describe()}; stopped without saving, last checkpoint {kept} kept"
        if self.where.rank == 0:
            print(f"error: {self.ctx.stage}: {message}", file=sys.stderr, flush=True)
        reporter.progress(bad.step - 1, None, state="nonfinite", force=True, exit_code=EXIT_NONFINITE, message=message)
        return TrainingStopped(EXIT_NONFINITE, message)

    def stop_preempted(self, reporter: _Reporter, signum: int, loss: float | None) -> TrainingStopped:
        from artifacts.checkpoint import step_name

        message = f"preempted by {signal.Signals(signum).name} at step {self.step}; saved {step_name(self.step)}"
        if self.where.rank == 0:
            self.ctx.log(message)
        reporter.progress(self.step, loss, state="preempted", force=True, exit_code=EXIT_PREEMPTED, message=message)
        return TrainingStopped(EXIT_PREEMPTED, message)
