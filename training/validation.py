"""Validation the training stages share: a fixed val loss (`Validator`) and its log (`ValLog`).

`Validator` is the mean loss over a fixed slice of the val split with fixed noise, so
successive values compare the weights and nothing else; `ValLog` keeps every
validation's figures in `val.jsonl`, in the checkpoint folder (kept across attempts),
and in TensorBoard.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from base.errors import UserError
from training.env import RunEnv

VAL_FILE = "val.jsonl"  # in checkpoint_dir (kept across attempts) and in out/run/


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
        import numpy as np
        import torch

        from base.ranks import Ranks
        from base.seeds import derive_seed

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
        ranks = Ranks.current()
        if ranks.world_size > 1:
            # A rank without a val batch has no term names; it takes them from the others.
            keys = sorted({k for ks in ranks.gather(keys) for k in ks})
            vec = ranks.sum(np.array([sums.get(k, 0.0) for k in keys] + [float(count)], dtype=np.float64))
            values, count = vec[:-1].tolist(), int(vec[-1])
        else:
            values = [sums[k] for k in keys]
        return {k: v / max(1, count) for k, v in zip(keys, values)}


@dataclass
class ValLog:
    """Validation records: appended in checkpoint_dir (survives attempts), copied to out/run."""

    env: RunEnv
    tb: Any = None
    records: list[dict] = field(default_factory=list)

    @property
    def path(self) -> Path:
        return self.env.checkpoint_dir / VAL_FILE

    def add(self, step: int, terms: dict[str, float], scores: dict[str, float] | None = None) -> None:
        if not self.env.is_rank0:
            return
        from artifacts.atomic import write_text

        record = {"step": step, **{f"val.{k}" if k != "loss" else "val_loss": v for k, v in terms.items()}}
        record.update(scores or {})
        lines = self.path.read_text().splitlines() if self.path.is_file() else []
        lines.append(json.dumps(record, sort_keys=True))
        self.path.parent.mkdir(parents=True, exist_ok=True)
        write_text(self.path, "\n".join(lines) + "\n")
        if self.tb is None:
            from torch.utils.tensorboard import SummaryWriter

            self.env.run_dir.mkdir(parents=True, exist_ok=True)
            self.tb = SummaryWriter(log_dir=str(self.env.run_dir / "tb"), filename_suffix=".val")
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
