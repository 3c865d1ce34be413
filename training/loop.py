"""The resumable training loop shared by every training program: `train(env, config, task)`.

A program describes its training as a `TrainTask` of hooks (`training.task`, which lists
them in the order the loop calls them) and a `TrainConfig` (`training.config`: the
optimizer and schedule config objects of `training.optim`, cadence, switches), and calls
`train(env, config, task)` with its `RunEnv` (`training.env`).  The loop owns what every
program needs alike:

* seeding: one seed; per-rank generators derived from (seed, step, rank) (`training.rng`);
* gradient accumulation (DDP's no_sync on the inner micro-batches), gradient clipping,
  optional bf16 autocast;
* checkpoints through `CheckpointManager` every `save_every` steps and at the end,
  resume from the newest committed one (`resumed_from_step` in the summary), also on
  another world size when the data source can `seek` (`training.data`);
* preemption and NaN/inf detection (`training.stops`): all ranks stop at one step, a
  preempted run saved, a non-finite one not;
* metrics, a progress line and `progress.json` (`training.reporting`);
* checkpoint selection by validation (`training.selection`): with a `Selection` the best
  validation's weights are exported, and a resumed run chooses as an uninterrupted one
  would;
* with `ema`, a moving average of the weights (`training.average`) is what is validated,
  kept as a best snapshot and exported.

Final outputs in `env.out_dir`: what `export` writes and `train_state.json`.  On CPU a
killed-and-resumed run ends bit-identical to an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import time
from typing import Any

import numpy as np

from artifacts.atomic import write_json
from base.errors import UserError
from base.ranks import Ranks
from base.seeds import derive_seed
from training.average import WeightAverage
from training.config import DataSpec, StepInfo, TrainConfig
from training.env import RunEnv
from training.optim import build_optimizer, build_schedule
from training.reporting import Reporter
from training.rng import capture_rank_state, restore_rank_state, seed_globals, stream_seed
from training.selection import CURVE_KEY, BestSnapshots, Chosen
from training.stops import FiniteWatch, NonFinite, PreemptFlag, TrainingStopped
from training.task import TrainTask


def _build_model(task: TrainTask, seed: int):
    import torch

    # Default initialisers draw from the global generator: fork and seed it so the
    # model is the same on every rank and every attempt, and the global stream of
    # the training steps is unaffected.
    init_seed = derive_seed(seed, "model-init")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(init_seed)
        return task.build_model(torch.Generator().manual_seed(init_seed))


def export_weights(env: RunEnv, model) -> dict[str, Any]:
    """The default `export`: the full state dict as `model.safetensors` (deterministic bytes)."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

    from artifacts.checkpoint import export_safetensors

    full = get_model_state_dict(model, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
    if env.is_rank0:
        export_safetensors(env.out_dir / "model.safetensors", full)
    return {}


def train(env: RunEnv, cfg: TrainConfig, task: TrainTask) -> dict[str, Any]:
    """Run (or resume) training to `cfg.steps`; returns the stage summary.

    Raises TrainingStopped(env.exit_preempted) after a signal-triggered save and
    TrainingStopped(env.exit_nonfinite) on a NaN/inf loss or gradient norm.
    """
    cfg.check()
    wall0 = time.monotonic()
    # Installed first so a signal during setup or load is acted on at the first step
    # boundary instead of killing the process.
    flag = PreemptFlag()
    flag.install()
    try:
        run = _Run(env, cfg, task)
        reporter = Reporter(env, cfg, run.step, active=run.where.rank == 0)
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


def _loop(run: _Run, reporter: Reporter, flag: PreemptFlag) -> None:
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


class _Run:
    """One attempt's training state: model, optimizer, data, RNG stream, checkpoints."""

    def __init__(self, env: RunEnv, cfg: TrainConfig, task: TrainTask):
        import torch

        from artifacts.checkpoint import CheckpointManager

        self.env, self.cfg, self.task = env, cfg, task
        self.where = where = env.placement
        seed_globals(env.seed, where.rank, 0)
        self.stream = torch.Generator(device=where.device)
        self.stream.manual_seed(stream_seed(env.seed, where.rank, 0))
        self.model = _build_model(task, env.seed).to(where.device)
        # The optimizer is built after parallelize: under FSDP2 it holds the sharded parameters.
        self.module = task.parallelize(self.model, where)
        self.optimizer = build_optimizer(self.model, cfg.optimizer)
        self.scheduler = build_schedule(self.optimizer, cfg.schedule, cfg.steps)
        self.data = task.build_data(DataSpec(env.seed, where.rank, where.world_size))
        self.samples_per_step = self.data.global_batch * cfg.grad_accum
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        self.average = WeightAverage(self.model, self.params, cfg.ema) if cfg.ema > 0 else None
        self.manager = CheckpointManager(
            env.checkpoint_dir,
            cfg.save_every,
            cfg.keep_last,
            registered_by_engine=env.registers_checkpoints,
            log=env.log,
        )
        self.manager.prepare()
        self.saved: list[int] = []
        self.ranks = Ranks(where.world_size)
        self.watch = FiniteWatch(where.device)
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
        self.best = BestSnapshots(env.checkpoint_dir, where.rank)
        self.chosen: Chosen | None = None
        self.resumed_from = self._resume()
        self.step = self.resumed_from or 0
        if self.selection is not None:
            self.best.prune(self._needed_snapshots())

    def _resume(self) -> int | None:
        latest = self.manager.resume_step(log=self.env.log)
        if latest is None:
            return None
        env, where = self.env, self.where
        folder = self.manager.step_dir(latest)
        if latest > self.cfg.steps:
            raise UserError(f"{folder}: checkpoint step {latest} is beyond steps={self.cfg.steps}")
        restored = self.manager.load(
            latest,
            model=self.model,
            optimizer=self.optimizer,
            scheduler=self.scheduler,
            rank_state=capture_rank_state(self.stream, self.data),
            average=self._average_state(),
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
        seed_globals(env.seed, where.rank, latest)
        self.stream.manual_seed(stream_seed(env.seed, where.rank, latest))
        if where.rank == 0:
            env.log(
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

    def agree_signal(self, flag: PreemptFlag) -> int:
        """All ranks together: the signal any rank got (0: none), so that all stop at one step."""
        return int(self.ranks.max(np.array([flag.signum], dtype=np.int64))[0])

    def check_finite(self, reporter: Reporter) -> None:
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
        if self.average is not None:
            self.average.update(self.step)
        return lr

    def _average_state(self) -> dict[str, Any] | None:
        return None if self.average is None else self.average.state()

    def _averaged(self):
        """The weights that are validated and exported: the average, where one is kept."""
        return contextlib.nullcontext() if self.average is None else self.average.swapped_in()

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
            average=self._average_state(),
            extra={
                "samples_seen": self.step * self.samples_per_step,
                "samples_per_step": self.samples_per_step,
                "seed": self.env.seed,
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
        with self._averaged():
            with self._autocast():
                values = self.task.validate(self.model, self.step)
            if self.selection is not None:
                self._add_to_curve(values)  # a best snapshot holds the weights just validated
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
        if self.average is not None:
            self.average.apply()  # from here on the model is the average: validated, then exported
        self.validate()
        if self.where.rank == 0:
            self.env.out_dir.mkdir(parents=True, exist_ok=True)
        state = {"step": self.step, "samples_seen": self.step * self.samples_per_step, "seed": self.env.seed}
        if self.selection is None:
            export = self.task.export or (lambda model: export_weights(self.env, model))
            extra = export(self.model) or {}
        else:
            best = self.selection.best(self.curve)
            if best["step"] != self.step:
                self.best.load_into(best["step"], self.model)
            self.chosen = Chosen(
                best["step"], self.selection.metric, best[self.selection.metric], self.selection.by, self.curve
            )
            if self.task.export is None:
                extra = export_weights(self.env, self.model)
            else:
                extra = self.task.export(self.model, self.chosen) or {}
            state["exported_step"] = best["step"]
        if self.where.rank == 0:
            write_json(self.env.out_dir / "train_state.json", state)
        return extra

    def stop_nonfinite(self, reporter: Reporter, bad: NonFinite) -> TrainingStopped:
        from artifacts.checkpoint import step_name

        last = self.saved[-1] if self.saved else self.manager.latest_step()
        kept = step_name(last) if last is not None else "none"
        message = f"{bad.describe()}; stopped without saving, last checkpoint {kept} kept"
        if self.where.rank == 0:
            print(f"error: {self.env.name}: {message}", file=sys.stderr, flush=True)
        reporter.progress(
            bad.step - 1, None, state="nonfinite", force=True, exit_code=self.env.exit_nonfinite, message=message
        )
        return TrainingStopped(self.env.exit_nonfinite, message)

    def stop_preempted(self, reporter: Reporter, signum: int, loss: float | None) -> TrainingStopped:
        from artifacts.checkpoint import step_name

        message = f"preempted by {signal.Signals(signum).name} at step {self.step}; saved {step_name(self.step)}"
        if self.where.rank == 0:
            self.env.log(message)
        reporter.progress(
            self.step,
            loss,
            state="preempted",
            force=True,
            exit_code=self.env.exit_preempted,
            message=message,
            signal=signal.Signals(signum).name,
        )
        return TrainingStopped(self.env.exit_preempted, message)
