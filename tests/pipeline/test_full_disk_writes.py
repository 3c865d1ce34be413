"""Writes that meet a full disk, on a real tmpfs: one line naming the path and the free
space, no temporary left behind, the previous bytes intact, and the same write working
once there is room again.

The tmpfs is mounted with mount(2) itself (no `mount` process), which needs root; without
it the tests skip, unless BRAINWAM_REQUIRE_SLURM=1 (CI, which runs as root) makes that a
failure.  `tests/pipeline/test_enospc.py` uses the same helpers for whole runs.
"""

from __future__ import annotations

import ctypes
import errno
import os
import shutil
from pathlib import Path

import pytest

from artifacts.atomic import disk_full_as_error, format_size, mount_point, write_bytes, write_json
from base.errors import DiskFullError, RunError

PAGE = 4096  # tmpfs hands out space a page at a time
MNT_DETACH = 2


def _libc():
    return ctypes.CDLL(None, use_errno=True)  # the C library this process already has


def mount_tmpfs(folder: Path, size_kib: int) -> Path:
    """A tmpfs of `size_kib` KiB on `folder` (created), or a skip saying why not (a failure
    when BRAINWAM_REQUIRE_SLURM=1)."""
    folder.mkdir(parents=True, exist_ok=True)
    why = None
    if os.geteuid() != 0:
        why = "mounting a tmpfs needs root"
    elif _libc().mount(b"tmpfs", os.fsencode(folder), b"tmpfs", 0, f"size={size_kib}k".encode()) != 0:
        code = ctypes.get_errno()
        why = f"cannot mount a tmpfs on {folder}: {os.strerror(code)}"
    if why:
        if os.environ.get("BRAINWAM_REQUIRE_SLURM") == "1":
            pytest.fail(f"BRAINWAM_REQUIRE_SLURM=1 but {why}")
        pytest.skip(why)
    return folder


def unmount(folder: Path) -> None:
    libc = _libc()
    if libc.umount2(os.fsencode(folder), 0) != 0:
        libc.umount2(os.fsencode(folder), MNT_DETACH)  # still busy: detach it


@pytest.fixture
def small_disk(tmp_path):
    """`small_disk(size_kib)`: a fresh tmpfs below tmp_path, unmounted at teardown."""
    mounted: list[Path] = []

    def make(size_kib: int) -> Path:
        folder = mount_tmpfs(tmp_path / f"disk{len(mounted)}", size_kib)
        mounted.append(folder)
        return folder

    yield make
    for folder in reversed(mounted):
        unmount(folder)


def fill(disk: Path, leave: int = 0, name: str = "ballast") -> Path:
    """Write a ballast file until at most `leave` bytes (whole pages) stay free."""
    ballast = disk / name
    fd = os.open(ballast, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        while (room := shutil.disk_usage(disk).free - leave) > 0:
            try:
                if os.write(fd, bytes(min(room, 1 << 20))) == 0:
                    break
            except OSError as exc:
                if exc.errno != errno.ENOSPC:
                    raise
                break
    finally:
        os.close(fd)
    assert shutil.disk_usage(disk).free <= leave, shutil.disk_usage(disk)
    return ballast


def room_text(disk: Path) -> str:
    usage = shutil.disk_usage(disk)
    return f"{format_size(usage.free)} free of {format_size(usage.total)} on {disk}"


def test_atomic_write_on_a_full_disk_names_path_and_room_and_keeps_the_old_file(small_disk):
    disk = small_disk(64)
    path = disk / "records" / "state.json"
    write_json(path, {"version": 1})
    old = path.read_bytes()
    ballast = fill(disk, leave=2 * PAGE)

    with pytest.raises(DiskFullError) as caught:
        write_bytes(path, b"x" * 40_000)
    message = str(caught.value)
    assert message == f"no space left on device writing {path} (40.0 kB): {room_text(disk)}"
    assert "\n" not in message and isinstance(caught.value, RunError)
    assert message.endswith("8.2 kB free of 65.5 kB on " + str(disk))  # the temporary's pages came back
    assert path.read_bytes() == old
    assert sorted(p.name for p in path.parent.iterdir()) == ["state.json"]  # no temporary left

    ballast.unlink()
    write_bytes(path, b"x" * 40_000)
    assert path.read_bytes() == b"x" * 40_000
    assert sorted(p.name for p in path.parent.iterdir()) == ["state.json"]


def test_a_quota_and_a_chained_enospc_are_named_and_other_errors_pass_through(tmp_path):
    target = tmp_path / "out" / "model.safetensors"
    with pytest.raises(DiskFullError) as caught:
        with disk_full_as_error(target, what="artifact"):
            raise OSError(errno.EDQUOT, os.strerror(errno.EDQUOT))
    usage = shutil.disk_usage(tmp_path)
    room = f"{format_size(usage.free)} free of {format_size(usage.total)} on {mount_point(tmp_path)}"
    assert str(caught.value) == f"disk quota exceeded writing artifact {target}: {room}"

    # An ENOSPC that surfaces while handling another error (a close after a failed write).
    with pytest.raises(DiskFullError, match=r"^no space left on device writing "):
        with disk_full_as_error(target):
            try:
                raise ValueError("short write")
            except ValueError:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)) from None
    with pytest.raises(PermissionError):
        with disk_full_as_error(target):
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES))


def _model(width: int = 96):
    import torch

    gen = torch.Generator().manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(64, width), torch.nn.Tanh(), torch.nn.Linear(width, 64))
    opt = torch.optim.AdamW(model.parameters(), lr=0.01)
    model(torch.randn(4, 64, generator=gen)).pow(2).mean().backward()
    opt.step()
    return model, opt


def test_checkpoint_save_on_a_full_disk_leaves_the_previous_one_complete(small_disk):
    import torch

    from artifacts.checkpoint import COMMIT_FILE, CheckpointManager

    disk = small_disk(1024)
    folder = disk / "checkpoints"
    model, opt = _model()  # about 150 kB per checkpoint with AdamW's moments
    mgr = CheckpointManager(folder, save_every=1)
    mgr.save(1, model=model, optimizer=opt)
    saved = {k: v.clone() for k, v in model.state_dict().items()}
    ballast = fill(disk, leave=16 * PAGE)

    with pytest.raises(DiskFullError) as caught:
        mgr.save(2, model=model, optimizer=opt)
    message = str(caught.value)
    assert message == f"no space left on device writing checkpoint {folder / 'step-000000002'}: {room_text(disk)}"
    assert message.endswith("65.5 kB free of 1.0 MB on " + str(disk))  # the partial folder is gone
    assert sorted(p.name for p in folder.iterdir()) == ["step-000000001"]
    assert mgr.complete_steps() == [1] and (folder / "step-000000001" / COMMIT_FILE).is_file()

    fresh, fresh_opt = _model(96)
    with torch.no_grad():
        for p in fresh.parameters():
            p.zero_()
    mgr.load(1, model=fresh, optimizer=fresh_opt)
    for key, value in fresh.state_dict().items():
        assert torch.equal(value, saved[key]), key

    ballast.unlink()
    mgr.save(2, model=model, optimizer=opt)
    assert mgr.complete_steps() == [1, 2]


def test_store_commit_on_a_full_disk_gives_the_output_back(small_disk):
    from artifacts.store import Store

    disk = small_disk(256)
    store = Store(disk / "store")
    assert store.all() == []  # the index exists before the disk fills
    out = store.work_root / "train" / "0123456789abcdef" / "out"
    write_bytes(out / "model.safetensors", b"w" * 10_000)
    # One page left: the store lock takes it, so writing the manifest finds none.
    ballast = fill(disk, leave=PAGE)

    with pytest.raises(DiskFullError) as caught:
        store.commit(out, kind="model", stage="train", fingerprint="f" * 64, record={})
    message = str(caught.value)
    assert message.startswith(f"no space left on device writing artifact train {store.artifacts_dir}/")
    assert message.endswith(f": {room_text(disk)}") and "\n" not in message
    assert (out / "model.safetensors").read_bytes() == b"w" * 10_000  # back where it was
    assert sorted(p.name for p in out.iterdir()) == ["model.safetensors"]
    assert list(store.artifacts_dir.iterdir()) == []  # nothing half-committed
    assert Store(store.root).all() == []

    ballast.unlink()
    manifest, created = store.commit(out, kind="model", stage="train", fingerprint="f" * 64, record={})
    assert created and manifest["version"] == 1 and not out.exists()
    assert store.check(manifest, full=True) == []
