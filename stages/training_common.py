"""What the three BrainWAM training stages share: params, data, objective, validation, output.

Each stage (`train_wam`, `train_vla`, `train_coord`) describes how to build its network
and which loss it optimises as a `StagePlan`; `run_stage` turns that into a `TrainTask`
for the shared trainer loop (`stages/trainer.py`) and, once training ends, writes the
final model through `stages.model_io` (so eval loads it) and the validation record.

Pieces, each small:

* `common_params` — the params every training stage declares (recipe, cadence, switches).
* `CacheSource` — the trainer's `DataSource` over `drive.cache.loader.CacheLoader` (train split);
  its position is (epoch, offset) and follows from the global sample count, so a run
  saved on 2 ranks resumes on 1.
* `make_objective` — wraps the model so that one `forward(batch, generator)` computes the
  stage loss: DDP (and FSDP2) see a real module call.
* `freeze_unreached` — a probe backward pass; parameters the stage loss never reaches get
  `requires_grad=False` (DDP cannot wrap parameters that never receive a gradient).
* `apply_activation_checkpointing` — recompute per-layer FFNs in backward.
* `shard_zero2` — FSDP2 `fully_shard(reshard_after_forward=False)`: parameters, gradients
  and optimizer state sharded, parameters kept gathered between forward and backward.
* `Validator` — the mean stage loss over a fixed slice of the val split with fixed noise,
  so successive values compare the weights and nothing else.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from base.errors import UserError
from pipeline.program import Param, StageContext

VAL_FILE = "val.jsonl"       # in checkpoint_dir (kept across attempts) and in out/run/
SHARDINGS = ("auto", "ddp", "zero2")


def common_params(**defaults: Any) -> dict[str, Param]:
    """The params of every training stage; `defaults` overrides a default per stage."""
    d = {
        "model": "tiny", "steps": 100_000, "batch_size": 48, "lr": 5e-5, "warmup": 200,
        "min_lr_ratio": 0.0, "weight_decay": 0.01, "save_every": 3000, "keep_last": 2,
        "grad_clip": 1.0, "grad_accum": 1, "bf16": False, "activation_checkpointing": False,
        "sharding": "auto", "val_every": 1000, "val_samples": 256, "log_every": 1,
        "sleep_per_step": 0.0, "nan_at_step": -1,
    }
    unknown = set(defaults) - set(d)
    if unknown:
        raise KeyError(f"common_params: unknown default {sorted(unknown)[0]!r}")
    d.update(defaults)
    return {
        "model": Param(str, d["model"], "model config", choices=("tiny", "small", "paper")),
        "steps": Param(int, d["steps"], "optimizer steps"),
        "batch_size": Param(int, d["batch_size"], "global batch per micro-batch, all ranks together "
                            "(per-rank batch = batch_size / world size)"),
        "lr": Param(float, d["lr"], "peak AdamW learning rate"),
        "warmup": Param(int, d["warmup"], "linear warmup steps before the cosine decay"),
        "min_lr_ratio": Param(float, d["min_lr_ratio"], "cosine floor as a fraction of the peak lr"),
        "weight_decay": Param(float, d["weight_decay"], "AdamW weight decay (matrices only)"),
        "save_every": Param(int, d["save_every"], "DCP checkpoint every N steps", affects_result=False),
        "keep_last": Param(int, d["keep_last"], "complete checkpoints kept (>= 2)", affects_result=False),
        "grad_clip": Param(float, d["grad_clip"], "max global gradient norm (<= 0 disables)"),
        "grad_accum": Param(int, d["grad_accum"], "micro-batches per optimizer step"),
        "bf16": Param(bool, d["bf16"], "bfloat16 autocast of the forward pass"),
        "activation_checkpointing": Param(bool, d["activation_checkpointing"],
                                          "recompute per-layer FFN activations in backward"),
        "sharding": Param(str, d["sharding"], "ddp (replicated), zero2 (FSDP2, reshard_after_forward=False); "
                          "auto: zero2 for the paper config, else ddp", choices=SHARDINGS),
        "val_every": Param(int, d["val_every"], "validation loss every N steps (and at the start and end)", affects_result=False),
        "val_samples": Param(int, d["val_samples"], "val-split samples per validation (0: all)", affects_result=False),
        "log_every": Param(int, d["log_every"], "metrics.jsonl / TensorBoard every N steps", affects_result=False),
        "sleep_per_step": Param(float, d["sleep_per_step"], "seconds to sleep per step (fault-injection tests)"),
        "nan_at_step": Param(int, d["nan_at_step"], "make the loss NaN at this step (fault-injection tests; -1 never)"),
    }


def check_params(p: dict[str, Any], stage: str) -> None:
    """Range checks the types alone cannot express; one line naming the key."""
    where = f"stage {stage}.params"
    for key in ("steps", "batch_size", "grad_accum", "val_every", "log_every", "save_every"):
        if p[key] < 1:
            raise UserError(f"{where}.{key}: must be >= 1, got {p[key]}")
    for key in ("warmup", "val_samples"):
        if p[key] < 0:
            raise UserError(f"{where}.{key}: must be >= 0, got {p[key]}")
    if not p["lr"] > 0:
        raise UserError(f"{where}.lr: must be > 0, got {p['lr']}")
    if not 0.0 <= p["min_lr_ratio"] <= 1.0:
        raise UserError(f"{where}.min_lr_ratio: must be in [0, 1], got {p['min_lr_ratio']}")
    if p["weight_decay"] < 0:
        raise UserError(f"{where}.weight_decay: must be >= 0, got {p['weight_decay']}")


def resolve_sharding(p: dict[str, Any]) -> str:
    return ("zero2" if p["model"] == "paper" else "ddp") if p["sharding"] == "auto" else p["sharding"]


# -- learning-rate schedule ------------------------------------------------------------


def lr_factor(k: int, steps: int, warmup: int, floor: float) -> float:
    """Multiplier of the peak lr for optimizer step k (0-based): linear warmup, then cosine."""
    if k < warmup:
        return (k + 1) / warmup
    frac = min(1.0, (k - warmup) / max(1, steps - warmup))
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * frac))


def build_adamw(model, steps: int, p: dict[str, Any]):
    """AdamW over the parameters that require grad; decay on matrices, not on biases/norms."""
    import torch

    decay, no_decay = [], []
    for param in model.parameters():
        if param.requires_grad:
            (decay if param.ndim >= 2 else no_decay).append(param)
    if not decay and not no_decay:
        raise UserError("optimizer: the model has no trainable parameters")
    groups = [{"params": decay, "weight_decay": p["weight_decay"]},
              {"params": no_decay, "weight_decay": 0.0}]
    opt = torch.optim.AdamW([g for g in groups if g["params"]], lr=p["lr"], betas=(0.9, 0.999), eps=1e-8)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda k: lr_factor(k, steps, p["warmup"], p["min_lr_ratio"]))
    return opt, sched


# -- data ----------------------------------------------------------------------------


class CacheSource:
    """The trainer's DataSource over the latent cache's train split.

    `global_batch` samples per micro-batch across all ranks; rank r gets its slice.
    The position is (epoch, offset) of the loader; `seek` recomputes it from the global
    sample count, which is what a resume on another world size needs.
    """

    def __init__(self, cache, global_batch: int, seed: int, rank: int, world_size: int,
                 split: str = "train", where: str = "data"):
        from drive.cache.loader import CacheLoader

        if global_batch < 1 or global_batch % world_size:
            raise UserError(f"{where}: batch_size {global_batch} is not a positive multiple of "
                            f"world size {world_size}")
        self.global_batch = global_batch
        self.loader = CacheLoader(cache, global_batch // world_size, seed=seed, split=split,
                                  rank=rank, world_size=world_size, workers=0)
        self._it = None

    def next_batch(self) -> dict:
        if self._it is None:
            self._it = self.loader.forever()
        return next(self._it)

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.loader.epoch, "offset": self.loader.offset, "global_batch": self.global_batch}

    def load_state_dict(self, state: dict[str, int]) -> None:
        if int(state["global_batch"]) != self.global_batch:
            raise UserError(f"data position was saved for batch size {state['global_batch']}, "
                            f"this run uses {self.global_batch}")
        full = self.loader.state_dict()
        full.update(epoch=int(state["epoch"]), offset=int(state["offset"]))
        self.loader.load_state_dict(full)
        self._it = None  # the next batch is planned from the restored position

    def seek(self, samples_seen: int) -> None:
        if samples_seen % self.global_batch:
            raise UserError(f"data position: {samples_seen} samples is not a whole number of "
                            f"batches of {self.global_batch}")
        per_epoch = len(self.loader) * self.global_batch
        epoch, offset = divmod(samples_seen, per_epoch)
        self.load_state_dict({"epoch": epoch, "offset": offset, "global_batch": self.global_batch})


def open_cache(artifact, cfg) -> Any:
    """Open the latent cache and check one row against the model's batch contract."""
    from drive.cache.store import LatentCache
    from model import validate_batch

    cache = LatentCache.open(artifact.path)
    if len(cache) == 0:
        raise UserError(f"latent cache {artifact.path}: holds no samples")
    try:
        validate_batch(cache.gather([0]), cfg)
    except UserError as exc:
        raise UserError(f"latent cache {artifact.path} does not fit model config {cfg.name!r}: {exc}") from None
    return cache


# -- the objective and its preparation -----------------------------------------------


def make_objective(net, stage: str, anchor: bool = False):
    """`forward(batch, generator)` = the stage's loss terms; an nn.Module for DDP / FSDP2.

    `anchor` adds a zero scalar parameter that enters the loss with weight 0: the shared
    trainer always wraps DDP, and with FSDP2 sharding every real parameter is hidden from
    DDP, which refuses a module without any parameter of its own to synchronise.
    """
    import torch
    import torch.nn as nn

    class _Body(nn.Module):
        """The model and its stage loss as a forward (the root unit under FSDP2)."""

        def __init__(self) -> None:
            super().__init__()
            self.net = net

        def forward(self, batch: dict, generator) -> dict:
            return self.net.loss(stage, batch, generator)

    class _Objective(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.body = _Body()
            self.anchor = nn.Parameter(torch.zeros(1)) if anchor else None

        @property
        def net(self):
            return self.body.net

        def forward(self, batch: dict, generator) -> dict:
            terms = self.body(batch, generator)
            if self.anchor is not None:
                terms["loss"] = terms["loss"] + 0.0 * self.anchor.sum()
            return terms

    return _Objective()


def freeze_unreached(objective, cfg, stage: str, device) -> list[str]:
    """Freeze the parameters one stage-loss backward pass leaves without a gradient.

    Which parameters the loss reaches is fixed by the architecture (the prefix mask leaves
    the VLM's last layer's outputs unread, stage 1 never runs the VLA branch, ...), so one
    probe on a random batch decides it.  They would not move anyway (AdamW skips
    parameters without a gradient); frozen, DDP accepts the module.  Returns their names.
    """
    import torch

    from model import random_batch

    gen = torch.Generator().manual_seed(0)
    batch = random_batch(cfg, batch_size=1, generator=gen)
    batch = {k: v.to(device) for k, v in batch.items()}
    terms = objective(batch, gen)
    terms["loss"].backward()
    frozen = []
    for name, param in objective.named_parameters():
        if param.requires_grad and param.grad is None:
            param.requires_grad_(False)
            frozen.append(name)
        param.grad = None
    return frozen


def apply_activation_checkpointing(module) -> int:
    """Recompute every per-layer FFN (`…layers.N.mlp`, `…blocks.N.ffn`, expert FFNs) in
    backward instead of storing its wide hidden activations.  Returns how many."""
    import functools

    import torch
    from torch.utils.checkpoint import checkpoint

    def wrapped(forward, *args, **kwargs):
        if not torch.is_grad_enabled():
            return forward(*args, **kwargs)
        return checkpoint(forward, *args, use_reentrant=False, **kwargs)

    count = 0
    for name, sub in module.named_modules():
        parts = name.split(".")
        if len(parts) >= 2 and parts[-1] in ("ffn", "mlp") and parts[-2].isdigit():
            sub.forward = functools.partial(wrapped, sub.forward)
            count += 1
    return count


def shard_zero2(objective) -> int:
    """FSDP2 over every leaf module with parameters, then the root (the rest).

    The model calls the submodules of a backbone block one by one (norm, q/k/v, FFN)
    rather than the block's forward, so the unit of sharding is the leaf module, whose
    forward is what runs; raw parameters (e.g. AdaLN tables) belong to the root unit,
    gathered at the objective's forward.  `reshard_after_forward=False` keeps gathered
    parameters until backward: gradients and optimizer state stay sharded (ZeRO-2).
    """
    from torch.distributed.fsdp import fully_shard

    count = 0
    for name, sub in list(objective.body.named_modules()):
        if name and not list(sub.children()) and any(True for _ in sub.parameters(recurse=False)):
            fully_shard(sub, reshard_after_forward=False)
            count += 1
    fully_shard(objective.body, reshard_after_forward=False)
    # Everything FSDP2 owns is hidden from the trainer's DDP wrapper (only the anchor syncs).
    objective._ddp_params_and_buffers_to_ignore = (
        [n for n, _ in objective.named_parameters() if n != "anchor"]
        + [n for n, _ in objective.named_buffers()]
    )
    return count


# -- validation ----------------------------------------------------------------------


class Validator:
    """Mean stage loss over the first `samples` rows of the val split, fixed noise.

    Val batch j (of `batch` rows, cache order) is evaluated by rank j mod world size with
    a generator seeded from (seed, j): the figure depends only on the weights.
    """

    def __init__(self, cache, seed: int, samples: int, batch: int, rank: int, world_size: int):
        import torch

        rows = cache.rows_of("val")
        if len(rows) == 0:
            raise UserError(f"latent cache {cache.path}: the val split is empty (validation needs it)")
        if samples > 0:
            rows = rows[:samples]
        chunks = list(torch.split(rows, max(1, batch)))
        self.cache = cache
        self.seed = seed
        self.rank = rank
        self.world_size = world_size
        self.mine = [(j, c) for j, c in enumerate(chunks) if j % world_size == rank]
        self.samples = len(rows)

    def evaluate(self, objective, device) -> dict[str, float]:
        """All ranks call this together; returns the global mean of every loss term."""
        import torch
        import torch.distributed as dist

        from stages.trainer import derive_seed

        sums: dict[str, float] = {}
        count = 0
        with torch.no_grad():
            for j, rows in self.mine:
                batch = {k: v.to(device) for k, v in self.cache.gather(rows).items()}
                gen = torch.Generator().manual_seed(derive_seed(self.seed, "val", j))
                terms = objective(batch, gen)
                n = len(rows)
                for key, value in terms.items():
                    sums[key] = sums.get(key, 0.0) + float(value.detach().float()) * n
                count += n
        keys = sorted(sums) if sums else []
        if dist.is_available() and dist.is_initialized():
            # A rank without a val batch has no term names; it takes them from the others.
            keys = _agree_keys(keys)
            vec = torch.tensor([sums.get(k, 0.0) for k in keys] + [float(count)], dtype=torch.float64)
            dist.all_reduce(vec)
            values, count = vec[:-1].tolist(), int(vec[-1].item())
        else:
            values = [sums[k] for k in keys]
        return {k: v / max(1, count) for k, v in zip(keys, values)}


def _agree_keys(keys: list[str]) -> list[str]:
    """The union of term names across ranks (ranks with no val batch have none)."""
    import torch.distributed as dist

    gathered: list[Any] = [None] * dist.get_world_size()
    dist.all_gather_object(gathered, keys)
    return sorted({k for ks in gathered for k in ks})


@dataclass
class ValLog:
    """Validation records: appended in checkpoint_dir (survives attempts), copied to out/run."""

    ctx: StageContext
    tb: Any = None
    records: list[dict] = field(default_factory=list)

    @property
    def path(self) -> Path:
        return self.ctx.checkpoint_dir / VAL_FILE

    def add(self, step: int, terms: dict[str, float]) -> None:
        if not self.ctx.is_rank0:
            return
        from artifacts.atomic import write_text

        record = {"step": step, **{f"val.{k}" if k != "loss" else "val_loss": v for k, v in terms.items()}}
        lines = self.path.read_text().splitlines() if self.path.is_file() else []
        lines.append(json.dumps(record, sort_keys=True))
        self.path.parent.mkdir(parents=True, exist_ok=True)
        write_text(self.path, "\n".join(lines) + "\n")
        if self.tb is None:
            from torch.utils.tensorboard import SummaryWriter

            self.ctx.run_dir.mkdir(parents=True, exist_ok=True)
            self.tb = SummaryWriter(log_dir=str(self.ctx.run_dir / "tb"), filename_suffix=".val")
        for key, value in record.items():
            if key != "step":
                self.tb.add_scalar(key.replace(".", "/"), value, step)
        self.tb.flush()

    def history(self) -> list[dict]:
        """One record per step (the last written wins), ascending."""
        if not self.path.is_file():
            return []
        by_step: dict[int, dict] = {}
        for line in self.path.read_text().splitlines():
            if line.strip():
                rec = json.loads(line)
                by_step[int(rec["step"])] = rec
        return [by_step[s] for s in sorted(by_step)]

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
            self.tb = None


# -- the stage -----------------------------------------------------------------------


@dataclass
class StagePlan:
    """What differs between the three stages."""

    stage: str                                  # model loss: wam | vla | fuse
    config: Any                                 # the ModelConfig (variant applied)
    config_name: str
    variant: str
    build_net: Callable[[], Any]                # -> the model with its starting weights
    build_kwargs: dict[str, Any]                # recorded by model_io.save_model
    prepare: Callable[[Any], list[str]] | None = None   # (net) -> frozen module names, stage 3
    extra: dict[str, Any] = field(default_factory=dict)  # recorded in model.json
    build_replica: Callable[[], Any] | None = None      # a net to receive final weights (default build_net)


def run_branch_stage(ctx: StageContext, *, stage: str, variant: str, pretrained_key: str) -> dict[str, Any]:
    """Stage 1 or 2: one branch alone (`wam-only` or `vla-only`), from the pretrained folder
    named by the `pretrained_key` param or from random init, on the latent cache."""
    import model

    p = ctx.params
    check_params(p, ctx.stage)
    cfg = model.with_variant(model.get_config(p["model"]), variant)
    if "ego_token" in p:
        cfg = dataclasses.replace(cfg, ego_token=p["ego_token"])
    kwargs = {"seed": ctx.seed, pretrained_key: p[pretrained_key] or None}
    plan = StagePlan(stage=stage, config=cfg, config_name=p["model"], variant=variant,
                     build_net=lambda: model.build(cfg, **kwargs), build_kwargs=kwargs)
    return run_stage(ctx, plan, ctx.inputs["cache"])


def run_stage(ctx: StageContext, plan: StagePlan, cache_artifact) -> dict[str, Any]:
    """Train `plan` with the shared loop, then write model.json/model.safetensors + val record."""
    import torch

    from stages.trainer import DataSpec, TrainConfig, TrainTask, train

    p = ctx.params
    sharding = resolve_sharding(p)
    cache = open_cache(cache_artifact, plan.config)
    holder: dict[str, Any] = {}
    val_log = ValLog(ctx)

    def device_of():
        if torch.cuda.is_available():
            return torch.device("cuda", ctx.local_rank)
        return torch.device("cpu")

    def build_model(_gen):
        device = device_of()
        net = plan.build_net()
        frozen_branches = plan.prepare(net) if plan.prepare is not None else []
        objective = make_objective(net, plan.stage, anchor=sharding == "zero2").to(device)
        unreached = freeze_unreached(objective, plan.config, plan.stage, device)
        if p["activation_checkpointing"]:
            holder["checkpointed_ffns"] = apply_activation_checkpointing(objective)
        if sharding == "zero2":
            if not (torch.distributed.is_available() and torch.distributed.is_initialized()):
                raise UserError(f"stage {ctx.stage}.params.sharding: zero2 needs torch.distributed "
                                "(run with nproc_per_node >= 2)")
            holder["sharded_units"] = shard_zero2(objective)
        holder.update(objective=objective, unreached=unreached, frozen_branches=frozen_branches)
        return objective

    def build_optimizer(model, steps):
        return build_adamw(model, steps, p)

    def build_data(spec: DataSpec):
        holder["validator"] = Validator(cache, spec.seed, p["val_samples"], p["batch_size"] // spec.world_size
                                        or 1, spec.rank, spec.world_size)
        return CacheSource(cache, p["batch_size"], spec.seed, spec.rank, spec.world_size,
                           where=f"stage {ctx.stage}")

    def step(model, batch, info):
        if info.micro == 0:
            if (info.step - 1) % p["val_every"] == 0:
                # Weights after step-1 optimizer steps: the first record is the starting value.
                val_log.add(info.step - 1, holder["validator"].evaluate(holder["objective"], info.device))
            if p["sleep_per_step"] > 0:
                time.sleep(p["sleep_per_step"])
        batch = {k: v.to(info.device) for k, v in batch.items()}
        terms = model(batch, info.generator)
        if info.step == p["nan_at_step"]:
            terms["loss"] = terms["loss"] * float("nan")
        return terms

    cfg = TrainConfig(steps=p["steps"], save_every=p["save_every"], keep_last=p["keep_last"],
                      grad_clip=p["grad_clip"], grad_accum=p["grad_accum"], bf16=p["bf16"],
                      log_every=p["log_every"], progress_every_s=2.0)
    try:
        summary = train(ctx, cfg, TrainTask(build_model, build_optimizer, build_data, step, name=ctx.stage))
        objective = holder["objective"]
        device = device_of()
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=p["bf16"]):
            final = holder["validator"].evaluate(objective, device)
        history = val_log.history()
        if not history or history[-1]["step"] != summary["step"]:
            val_log.add(summary["step"], final)
            history = val_log.history()
        full = _full_state(objective, sharding)
        if ctx.is_rank0:
            _write_outputs(ctx, plan, full, history, holder, sharding)
    finally:
        val_log.close()
    first, last = history[0], history[-1]
    summary.update(
        stage_loss=plan.stage, model=plan.config_name, variant=plan.variant, sharding=sharding,
        val_samples=holder["validator"].samples,
        val_loss_initial=first["val_loss"], val_loss_initial_step=first["step"],
        val_loss_final=last["val_loss"], val_loss_final_step=last["step"],
        val_loss_ratio=last["val_loss"] / first["val_loss"] if first["val_loss"] else None,
        trainable_parameters=_count(objective, True), frozen_parameters=_count(objective, False),
        unreached_parameters=len(holder["unreached"]),
    )
    return summary


def _count(module, trainable: bool) -> int:
    total = 0
    for name, param in module.named_parameters():
        if name == "anchor":
            continue
        if param.requires_grad == trainable:
            total += param.numel()
    return total


def _full_state(objective, sharding: str) -> dict[str, Any]:
    """The model's full state dict on CPU, `body.net.` prefix stripped (collective under zero2)."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

    if sharding == "zero2":
        state = get_model_state_dict(objective, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
    else:
        state = objective.state_dict()
    prefix = "body.net."
    return {k[len(prefix):]: v.detach().to("cpu") for k, v in state.items() if k.startswith(prefix)}


def _write_outputs(ctx: StageContext, plan: StagePlan, full: dict, history: list[dict], holder: dict,
                   sharding: str) -> None:
    """Rank 0: model.json + model.safetensors through model_io, and run/val.jsonl."""
    from artifacts.atomic import write_text
    from stages.model_io import save_model

    # A plain replica carries the final weights (under FSDP2 the trained one holds DTensors).
    net = (plan.build_replica or plan.build_net)()
    net.load_state_dict(full, strict=True)
    extra = {"stage": ctx.stage, "stage_loss": plan.stage, "sharding": sharding,
             "frozen_modules": holder["frozen_branches"], "unreached_parameters": holder["unreached"],
             **plan.extra}
    save_model(ctx.out_dir, net, plan.config_name, plan.variant, extra=extra, **plan.build_kwargs)
    ctx.run_dir.mkdir(parents=True, exist_ok=True)
    write_text(ctx.run_dir / VAL_FILE, "".join(json.dumps(r, sort_keys=True) + "\n" for r in history))
