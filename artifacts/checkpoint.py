"""Sharded, atomically committed training checkpoints (torch.distributed.checkpoint).

On-disk contract (the engine watches `checkpoint_dir` and registers each complete
checkpoint as an artifact):

    checkpoint_dir/
      step-000003000.partial/   being written; ignored and removed on the next start
      step-000003000/           complete: renamed into place after COMMITTED.json
        __0_0.distcp ...        one DCP shard file per rank
        .metadata               DCP's index
        state.json              rank 0: step, world size, scheduler, optimizer groups
        COMMITTED.json          {"step", "world_size", "time", "files"}; written last, atomically
      step-000000900.damaged/   set aside at resume: its files do not match their digests

Only `step-{N:09d}` folders holding COMMITTED.json count. COMMITTED.json carries the
sha256 and size of every other file of the folder (`files`), hashed after they were
written and synced: a resume re-reads them before loading (`CheckpointManager.
resume_step`), and the engine checks them before registering the folder, so a damaged
checkpoint is never resumed from or registered silently.  The DCP payload holds
tensors only (model, optimizer tensors, per-rank state under `rank{r}.` keys); every
non-tensor value goes to state.json, so loading never unpickles a stored value.
Retention deletes the oldest complete folders only after a newer one has committed,
renaming each to `.deleting` first so a crash mid-delete never leaves a folder that
looks complete but is missing files.  Under an engine (`registered_by_engine`) it deletes
only folders the engine has registered, as said by `registered/step-N.json` beside them
(written by the engine after the store holds the copy, naming the digest of the
folder's COMMITTED.json); an unregistered one is kept, however many that makes.
"""

from __future__ import annotations

import contextlib
import errno
import json
import re
import shutil
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from artifacts.atomic import NO_SPACE, disk_full, fsync_dir, fsync_tree, no_space_errno, write_json
from base.errors import FieldError, RunError, UserError
from base.ranks import Ranks, distributed

COMMIT_FILE = "COMMITTED.json"
STATE_FILE = "state.json"
STEP_DIR_RE = re.compile(r"^step-(\d{9})$")
LEFTOVER_SUFFIXES = (".partial", ".deleting", ".damaged")
DAMAGED_SUFFIX = ".damaged"
STATE_FORMAT = 1
REGISTERED_DIR = "registered"  # beside the step folders: files inside one would change its digests


class CheckpointError(UserError):
    """A checkpoint folder that cannot be read back as written."""


def step_name(step: int) -> str:
    return f"step-{step:09d}"


def step_dir(checkpoint_dir: Path | str, step: int) -> Path:
    return Path(checkpoint_dir) / step_name(step)


def complete_steps(checkpoint_dir: Path | str) -> list[int]:
    """Steps of every committed checkpoint in the folder, ascending (no torch needed: the
    engine and the planner read the same layout the manager writes)."""
    try:
        children = list(Path(checkpoint_dir).iterdir())
    except (FileNotFoundError, NotADirectoryError):
        return []
    steps = []
    for child in children:
        match = STEP_DIR_RE.match(child.name)
        if match and child.is_dir() and (child / COMMIT_FILE).is_file():
            steps.append(int(match.group(1)))
    return sorted(steps)


def checkpoint_problems(folder: Path | str) -> list[str]:
    """What is wrong with a committed checkpoint folder's files, against the digests its
    COMMITTED.json records (every file re-read); [] when it is intact."""
    from artifacts.manifest import check_files

    folder = Path(folder)
    try:
        commit = json.loads((folder / COMMIT_FILE).read_text())
        files = commit["files"]
        if not isinstance(files, dict):
            raise TypeError("files is not an object")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return [f"{folder / COMMIT_FILE}: no file digests ({type(exc).__name__}: {exc})"]
    problems = check_files(folder, files, None)
    # COMMITTED.json itself is not in its own list.
    return [p for p in problems if not p.startswith(f"{folder / COMMIT_FILE}:")]


def _registration_path(checkpoint_dir: Path | str, step: int) -> Path:
    return Path(checkpoint_dir) / REGISTERED_DIR / f"{step_name(step)}.json"


def _commit_digest(folder: Path) -> str | None:
    import hashlib

    try:
        return hashlib.sha256((folder / COMMIT_FILE).read_bytes()).hexdigest()
    except OSError:
        return None


def mark_registered(checkpoint_dir: Path | str, step: int, artifact_id: str | None, damaged: str | None = None) -> bool:
    """The engine's word that it is done with `step-N` (registered as `artifact_id`, or
    found damaged and never to be registered): retention may delete it.  The marker names
    the digest of the folder's COMMITTED.json, so it never speaks for a later folder of
    the same step.  A no-op when the folder is gone or already marked; False when the
    marker could not be written (a full disk): the folder is kept, the engine tries again."""
    folder = step_dir(checkpoint_dir, step)
    commit = _commit_digest(folder)
    if commit is None or is_registered(checkpoint_dir, step):
        return True
    record = {"step": step, "commit": commit, "id": artifact_id}
    if damaged is not None:
        record["damaged"] = damaged
    path = _registration_path(checkpoint_dir, step)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_json(path, record)
    except OSError:
        return False
    return True


def is_registered(checkpoint_dir: Path | str, step: int) -> bool:
    """Whether the engine has marked this very `step-N` folder (see `mark_registered`)."""
    try:
        record = json.loads(_registration_path(checkpoint_dir, step).read_text())
    except (OSError, ValueError):
        return False
    commit = _commit_digest(step_dir(checkpoint_dir, step))
    return isinstance(record, dict) and commit is not None and record.get("commit") == commit


def _barrier() -> None:
    Ranks.current().barrier()


def _max_over_ranks(value: int) -> int:
    return int(Ranks.current().max(np.array([value], dtype=np.int64))[0])


def _local_bytes(tree: Any) -> int:
    """Bytes of the tensors in a payload as this rank holds them (a DTensor: its shard)."""
    import torch

    if isinstance(tree, torch.Tensor):
        local = tree.to_local() if hasattr(tree, "to_local") else tree
        return local.numel() * local.element_size()
    if isinstance(tree, dict):
        return sum(_local_bytes(v) for v in tree.values())
    return 0


def _failure_code(failed: BaseException, folder: Path, needed: int) -> int:
    """ENOSPC or EDQUOT when a failed write ran out of room, else 1.

    DCP wraps each rank's exception in `failures`.  torch.save's zip writer, which DCP
    uses for each tensor, reports a short write as "unexpected pos" without the OSError,
    so a failed write that leaves less room than this rank's payload counts as a full
    disk too.
    """
    causes = [failed]
    failures = getattr(failed, "failures", None)
    if isinstance(failures, dict):
        causes += [w[0] if isinstance(w, tuple) else w for w in failures.values()]
    for cause in causes:
        code = no_space_errno(cause) if isinstance(cause, BaseException) else None
        if code is not None:
            return code
    if needed:
        try:
            free = shutil.disk_usage(folder if folder.exists() else folder.parent).free
        except OSError:
            return 1
        if free < needed:
            return errno.ENOSPC
    return 1


@contextlib.contextmanager
def _quiet_single_process():
    """DCP warns on every single-process call that it assumes one process; we mean it."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="torch.distributed is disabled")
        yield


def split_tensors(tree: Any, path: str = "") -> tuple[dict[str, Any], Any]:
    """Separate a nested state into (tensor tree, JSON skeleton).

    Tensors keep their nesting in the first result (DCP flattens it); in the skeleton
    each tensor becomes {"__tensor__": dotted path}, everything else stays as is.
    """
    import torch

    if isinstance(tree, torch.Tensor):
        return tree, {"__tensor__": path}
    if isinstance(tree, dict):
        tensors: dict[str, Any] = {}
        skeleton: dict[str, Any] = {}
        for key, value in tree.items():
            if not isinstance(key, str):
                raise TypeError(f"state key {key!r} at {path or '<root>'} is not a string")
            sub_t, sub_s = split_tensors(value, f"{path}.{key}" if path else key)
            if isinstance(value, torch.Tensor) or (isinstance(sub_t, dict) and sub_t):
                tensors[key] = sub_t
            skeleton[key] = sub_s
        return tensors, skeleton
    if isinstance(tree, (list, tuple)):
        items = []
        for i, value in enumerate(tree):
            if isinstance(value, torch.Tensor):
                raise TypeError(f"tensor inside a list at {path}[{i}] cannot be checkpointed")
            items.append(split_tensors(value, f"{path}[{i}]")[1])
        return {}, {"__tuple__": items} if isinstance(tree, tuple) else items
    if tree is None or isinstance(tree, (bool, int, float, str)):
        return {}, tree
    raise TypeError(f"value of type {type(tree).__name__} at {path} cannot be checkpointed")


def join_tensors(skeleton: Any, tensors: dict[str, Any]) -> Any:
    """Inverse of split_tensors: `tensors` maps dotted paths to loaded tensors."""
    if isinstance(skeleton, dict):
        if set(skeleton) == {"__tensor__"}:
            return tensors[skeleton["__tensor__"]]
        if set(skeleton) == {"__tuple__"}:
            return tuple(join_tensors(v, tensors) for v in skeleton["__tuple__"])
        return {k: join_tensors(v, tensors) for k, v in skeleton.items()}
    if isinstance(skeleton, list):
        return [join_tensors(v, tensors) for v in skeleton]
    return skeleton


def _flatten(tree: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in tree.items():
        name = f"{prefix}.{key}" if prefix else key
        if isinstance(value, dict):
            out.update(_flatten(value, name))
        else:
            out[name] = value
    return out


@dataclass
class Restored:
    """What `CheckpointManager.load` brought back."""

    step: int
    saved_world_size: int
    # Per-rank tensors of this rank, or None when the world size changed (the caller
    # re-derives them; DCP has already resharded model and optimizer).
    rank_state: dict[str, Any] | None
    # The JSON `extra` given to save() (identical on all ranks).
    extra: dict[str, Any]

    @property
    def resharded(self) -> bool:
        return self.rank_state is None


def check_cadence(save_every: int, keep_last: int, root: str = "checkpoint") -> None:
    """A save every `save_every` (>= 1) steps, `keep_last` (>= 2) kept: the newest folder
    may still be registering while the next save runs."""
    if int(save_every) < 1:
        raise FieldError(root, "save_every", f"must be >= 1, got {save_every}")
    if int(keep_last) < 2:
        raise FieldError(root, "keep_last", f"must be >= 2, got {keep_last}")


class CheckpointManager:
    """Collective DCP saves every `save_every` steps with atomic commit and retention.

    Every rank calls `prepare`, `save` and `load` together.  Without a process group
    it works as a single rank.
    """

    def __init__(
        self,
        checkpoint_dir: Path | str,
        save_every: int = 3000,
        keep_last: int = 2,
        *,
        registered_by_engine: bool = False,
        log=None,
    ):
        check_cadence(save_every, keep_last)
        self.dir = Path(checkpoint_dir)
        self.save_every = int(save_every)
        self.keep_last = int(keep_last)
        # An engine registers each checkpoint: retention then deletes only registered ones.
        self.registered_by_engine = bool(registered_by_engine)
        self.log = log or (lambda line: print(line, file=sys.stderr, flush=True))
        self._kept_most = 0  # the most unregistered folders retention has kept at once
        dist = distributed()
        self.rank = dist.get_rank() if dist else 0
        self.world_size = dist.get_world_size() if dist else 1

    # -- discovery ---------------------------------------------------------------

    def step_dir(self, step: int) -> Path:
        return step_dir(self.dir, step)

    def complete_steps(self) -> list[int]:
        return complete_steps(self.dir)

    def latest_step(self) -> int | None:
        steps = self.complete_steps()
        return steps[-1] if steps else None

    def resume_step(self, log=print) -> int | None:
        """The newest intact checkpoint (collective; rank 0 checks, every rank gets its
        answer). A damaged one is renamed `step-N.damaged`, named in one line, and the
        next older one is tried; None, said so, when none is left."""
        chosen = -1
        if self.rank == 0:
            set_aside = []
            for step in reversed(self.complete_steps()):
                problems = checkpoint_problems(self.step_dir(step))
                if not problems:
                    chosen = step
                    break
                folder = self.step_dir(step)
                folder.rename(folder.with_name(folder.name + DAMAGED_SUFFIX))
                fsync_dir(self.dir)
                more = f" (+{len(problems) - 1} more)" if len(problems) > 1 else ""
                log(f"checkpoint {folder} is damaged: {problems[0]}{more}; set aside as {folder.name}{DAMAGED_SUFFIX}")
                set_aside.append(step)
            if set_aside:
                log(
                    f"resuming from step {chosen}, the newest intact checkpoint"
                    if chosen >= 0
                    else "no intact checkpoint left: starting from step 0"
                )
        chosen = _max_over_ranks(chosen)
        return chosen if chosen >= 0 else None

    def due(self, step: int) -> bool:
        return step > 0 and step % self.save_every == 0

    def read_state(self, step: int) -> dict[str, Any]:
        return self._read_json(self.step_dir(step) / STATE_FILE, ("format", "step", "world_size", "skeleton", "extra"))

    @staticmethod
    def _read_json(path: Path, keys: tuple[str, ...]) -> dict[str, Any]:
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise CheckpointError(f"{path}: unreadable checkpoint record ({exc})") from None
        if not isinstance(data, dict):
            raise CheckpointError(f"{path}: expected a JSON object")
        for key in keys:
            if key not in data:
                raise CheckpointError(f"{path}: missing key {key!r}")
        return data

    # -- housekeeping ------------------------------------------------------------

    def prepare(self) -> list[Path]:
        """Remove leftovers of interrupted saves and deletes (collective; rank 0 acts)."""
        removed: list[Path] = []
        if self.rank == 0 and self.dir.is_dir():
            for child in sorted(self.dir.iterdir()):
                if child.name.endswith(LEFTOVER_SUFFIXES) and child.name.startswith("step-"):
                    shutil.rmtree(child, ignore_errors=True)
                    removed.append(child)
            if removed:
                fsync_dir(self.dir)
        _barrier()
        return removed

    def _retire(self) -> list[int]:
        """Delete the oldest complete checkpoints beyond keep_last (rank 0); under an
        engine only those it has registered, saying so in one line when that keeps more."""
        steps = self.complete_steps()
        beyond = steps[: max(0, len(steps) - self.keep_last)]
        retired = [s for s in beyond if not self.registered_by_engine or is_registered(self.dir, s)]
        kept = [s for s in beyond if s not in retired]
        if len(kept) > self._kept_most:  # said when it grows: not at each save a watcher is behind
            self._kept_most = len(kept)
            names = ", ".join(step_name(s) for s in kept)
            self.log(
                f"retention: keeping {len(steps) - len(retired)} checkpoints (keep_last={self.keep_last}): "
                f"{names} not registered yet, deleted only once the engine has registered them"
            )
        for step in retired:
            src = self.step_dir(step)
            doomed = src.with_name(src.name + ".deleting")
            src.rename(doomed)
            _registration_path(self.dir, step).unlink(missing_ok=True)
            shutil.rmtree(doomed, ignore_errors=True)
        if retired:
            fsync_dir(self.dir)
        return retired

    # -- save / load -------------------------------------------------------------

    def save(
        self,
        step: int,
        *,
        model,
        optimizer=None,
        scheduler=None,
        rank_state: dict[str, Any] | None = None,
        average: dict[str, Any] | None = None,
        extra: dict[str, Any] | None = None,
    ) -> Path:
        """Collectively write step `step`; returns the committed folder.

        `rank_state` holds this rank's tensors (RNG, data position) and is stored under
        `rank{r}.`; `average` is the weight average by parameter name (sharded like the
        model, `training.average`); `extra` is JSON, taken from rank 0.
        """
        import torch
        import torch.distributed.checkpoint as dcp
        from torch.distributed.checkpoint.api import CheckpointException
        from torch.distributed.checkpoint.state_dict import (
            get_model_state_dict,
            get_optimizer_state_dict,
        )

        final = self.step_dir(step)
        partial = final.with_name(final.name + ".partial")
        if (final / COMMIT_FILE).is_file():
            # Already committed (a rerun that ends exactly on a saved step).
            return final
        failed: BaseException | None = None
        if self.rank == 0:
            try:
                if final.exists():
                    shutil.rmtree(final)  # a folder without COMMITTED.json is not ours to keep
                if partial.exists():
                    shutil.rmtree(partial)
                partial.mkdir(parents=True, exist_ok=True)
            except Exception as exc:
                failed = exc
        self._settle(failed, final, partial)

        payload: dict[str, Any] = {"model": get_model_state_dict(model)}
        skeleton: dict[str, Any] = {}
        if optimizer is not None:
            osd = get_optimizer_state_dict(model, optimizer)
            payload["optim"], skeleton["optim"] = split_tensors(osd, "optim")
        for key, value in (rank_state or {}).items():
            if not isinstance(value, torch.Tensor):
                raise TypeError(f"rank state {key!r} must be a tensor")
        payload[f"rank{self.rank}"] = dict(rank_state or {})
        rank_keys = sorted(rank_state or {})
        state = {
            "format": STATE_FORMAT,
            "step": step,
            "world_size": self.world_size,
            "skeleton": skeleton,
            "scheduler": scheduler.state_dict() if scheduler is not None else None,
            "rank_keys": rank_keys,
            "extra": extra or {},
        }
        if average is not None:
            payload["average"] = dict(average)
            state["average_keys"] = sorted(average)

        # Each write phase ends in `_settle`, where every rank learns whether any failed,
        # so a rank whose write failed never leaves the others waiting in a collective.
        try:
            with _quiet_single_process():
                dcp.save(payload, checkpoint_id=str(partial), no_dist=distributed() is None)
        except (Exception, CheckpointException) as exc:
            failed = exc
        self._settle(failed, final, partial, needed=_local_bytes(payload))
        if self.rank == 0:
            try:
                from artifacts.manifest import hash_files

                write_json(partial / STATE_FILE, state)
                fsync_tree(partial)
                write_json(
                    partial / COMMIT_FILE,
                    {"step": step, "world_size": self.world_size, "time": time.time(), "files": hash_files(partial)},
                )
                partial.rename(final)
                fsync_dir(self.dir)
                self._retire()
            except Exception as exc:
                failed = exc
        self._settle(failed, final, partial)
        return final

    def _settle(self, failed: BaseException | None, final: Path, partial: Path, needed: int = 0) -> None:
        """Collective end of a write phase: when any rank failed, remove the partial folder
        (the space it holds is what the next write needs) and raise on every rank.  A full
        disk (or spent quota) on any rank raises the same one-line `DiskFullError` on all."""
        code = _failure_code(failed, partial, needed) if failed is not None else 0
        code = _max_over_ranks(code)
        if code == 0:
            return
        if self.rank == 0:
            shutil.rmtree(partial, ignore_errors=True)
        _barrier()  # the free space below is measured once the partial folder is gone
        if code in NO_SPACE:
            raise disk_full(final, code, what="checkpoint") from failed
        if failed is not None:
            raise failed
        raise RunError(f"{final}: checkpoint not written, another rank failed (see its error)")

    def load(
        self,
        step: int,
        *,
        model,
        optimizer=None,
        scheduler=None,
        rank_state: dict[str, Any] | None = None,
        average: dict[str, Any] | None = None,
    ) -> Restored:
        """Restore step `step` into the live objects (collective).

        `rank_state` is a template of this rank's tensors (same names and shapes as
        saved); it is filled only when the world size matches the saved one.  `average`
        (the live weight average) is filled in place and must be what was saved.
        """
        import torch.distributed.checkpoint as dcp
        from torch.distributed.checkpoint.state_dict import (
            get_model_state_dict,
            get_optimizer_state_dict,
            set_model_state_dict,
            set_optimizer_state_dict,
        )

        folder = self.step_dir(step)
        if not (folder / COMMIT_FILE).is_file():
            raise CheckpointError(f"{folder}: not a committed checkpoint")
        state = self.read_state(step)
        if state["format"] != STATE_FORMAT or state["step"] != step:
            raise CheckpointError(
                f"{folder / STATE_FILE}: format {state['format']} step {state['step']}, "
                f"expected format {STATE_FORMAT} step {step}"
            )
        saved_ws = int(state["world_size"])
        same_world = saved_ws == self.world_size

        msd = get_model_state_dict(model)
        payload: dict[str, Any] = {"model": msd}
        optim_skeleton = state["skeleton"].get("optim")
        if optimizer is not None:
            if optim_skeleton is None:
                raise CheckpointError(f"{folder}: holds no optimizer state")
            live, _ = split_tensors(get_optimizer_state_dict(model, optimizer), "optim")
            live_flat = _flatten(live, "optim")
            wanted = _tensor_paths(optim_skeleton)
            missing = [p for p in wanted if p not in live_flat]
            if missing:
                raise CheckpointError(f"{folder}: optimizer state {missing[0]!r} has no place in this model")
            payload["optim"] = live
        rank_key = f"rank{self.rank}"
        if same_world and rank_state is not None:
            saved_keys = state.get("rank_keys", [])
            if sorted(rank_state) != sorted(saved_keys):
                raise CheckpointError(f"{folder}: per-rank state keys {saved_keys} differ from {sorted(rank_state)}")
            payload[rank_key] = dict(rank_state)
        saved_average = state.get("average_keys")
        if (average is None) != (saved_average is None) or (average is not None and sorted(average) != saved_average):
            have = "no weight average" if saved_average is None else f"a weight average of {len(saved_average)} tensors"
            want = "none" if average is None else f"one of {len(average)}"
            raise CheckpointError(f"{folder}: holds {have}, this run keeps {want}")
        if average is not None:
            payload["average"] = dict(average)
        from torch.distributed.checkpoint.api import CheckpointException

        try:
            with _quiet_single_process():
                dcp.load(payload, checkpoint_id=str(folder), no_dist=distributed() is None)
        except (Exception, CheckpointException) as exc:
            raise CheckpointError(f"{folder}: cannot load ({_root_cause(exc)})") from exc

        set_model_state_dict(model, msd)
        if optimizer is not None:
            osd = join_tensors(optim_skeleton, _flatten(payload["optim"], "optim"))
            set_optimizer_state_dict(model, optimizer, osd)
        if scheduler is not None:
            if state.get("scheduler") is None:
                raise CheckpointError(f"{folder}: holds no scheduler state")
            scheduler.load_state_dict(state["scheduler"])
        restored_rank = payload.get(rank_key) if same_world and rank_state is not None else None
        return Restored(step, saved_ws, restored_rank, state["extra"])


def _root_cause(exc: BaseException) -> str:
    """One line from DCP's per-rank failure report (it wraps each rank's exception)."""
    failures = getattr(exc, "failures", None)
    if failures:
        exc = next(iter(failures.values()))[0]
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _tensor_paths(skeleton: Any) -> list[str]:
    if isinstance(skeleton, dict):
        if set(skeleton) == {"__tensor__"}:
            return [skeleton["__tensor__"]]
        return [p for v in skeleton.values() for p in _tensor_paths(v)]
    if isinstance(skeleton, list):
        return [p for v in skeleton for p in _tensor_paths(v)]
    return []


def export_safetensors(path: Path, tensors: dict[str, Any], metadata: dict[str, str] | None = None) -> None:
    """Write tensors as safetensors with deterministic bytes, atomically.

    DCP's own files are not byte-stable between identical runs (its .metadata carries a
    fresh save id), so final artifacts are compared through this form instead.
    """
    from safetensors.torch import save

    from artifacts.atomic import write_bytes

    clean = {k: v.detach().to("cpu").contiguous() for k, v in sorted(tensors.items())}
    write_bytes(Path(path), save(clean, metadata=metadata))


def read_safetensors(path: Path | str, what: str = "safetensors file") -> dict[str, Any]:
    """Every tensor of a safetensors file (on CPU), or a one-line UserError naming the path:
    missing, unreadable or not safetensors.  Never unpickles."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: {what} missing")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        lines = str(exc).strip().splitlines()
        raise UserError(f"{path}: unreadable {what} ({lines[0] if lines else type(exc).__name__})") from None
