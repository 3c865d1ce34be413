"""CheckpointManager on one rank: layout, commit, retention, exact round trip."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from artifacts.checkpoint import (
    COMMIT_FILE,
    STATE_FILE,
    CheckpointError,
    CheckpointManager,
    export_safetensors,
    join_tensors,
    split_tensors,
)
from base.errors import UserError


def make(seed: int = 0, steps: int = 3):
    """A model, AdamW and LambdaLR after a few deterministic steps."""
    gen = torch.Generator().manual_seed(seed)
    model = torch.nn.Sequential(torch.nn.Linear(4, 6), torch.nn.Tanh(), torch.nn.Linear(6, 2))
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=gen))
    opt = torch.optim.AdamW(model.parameters(), lr=0.05)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: 1.0 / (k + 1))
    for _ in range(steps):
        model(torch.randn(5, 4, generator=gen)).pow(2).mean().backward()
        opt.step()
        sched.step()
        opt.zero_grad()
    return model, opt, sched


def fresh():
    model = torch.nn.Sequential(torch.nn.Linear(4, 6), torch.nn.Tanh(), torch.nn.Linear(6, 2))
    opt = torch.optim.AdamW(model.parameters(), lr=0.05)
    return model, opt, torch.optim.lr_scheduler.LambdaLR(opt, lambda k: 1.0 / (k + 1))


def rank_state(value: int = 3):
    return {"rng.torch": torch.Generator().manual_seed(value).get_state(), "data.batch": torch.tensor(value)}


def test_save_layout_and_commit_record(tmp_path):
    model, opt, sched = make()
    mgr = CheckpointManager(tmp_path, save_every=5)
    folder = mgr.save(
        5, model=model, optimizer=opt, scheduler=sched, rank_state=rank_state(), extra={"samples_seen": 40}
    )
    assert folder == tmp_path / "step-000000005"
    assert not list(tmp_path.glob("*.partial"))
    commit = json.loads((folder / COMMIT_FILE).read_text())
    assert commit["step"] == 5 and commit["world_size"] == 1
    assert {p.name for p in folder.iterdir()} == {".metadata", "__0_0.distcp", STATE_FILE, COMMIT_FILE}
    assert mgr.latest_step() == 5 and mgr.due(10) and not mgr.due(7) and not mgr.due(0)


def test_round_trip_restores_everything_exactly(tmp_path):
    model, opt, sched = make()
    mgr = CheckpointManager(tmp_path)
    mgr.save(3, model=model, optimizer=opt, scheduler=sched, rank_state=rank_state(11), extra={"samples_seen": 24})
    m2, o2, s2 = fresh()
    restored = CheckpointManager(tmp_path).load(3, model=m2, optimizer=o2, scheduler=s2, rank_state=rank_state(0))
    for a, b in zip(model.state_dict().values(), m2.state_dict().values()):
        assert torch.equal(a, b)
    sa, sb = opt.state_dict(), o2.state_dict()
    assert sa["param_groups"] == sb["param_groups"]
    for k in sa["state"]:
        for name, value in sa["state"][k].items():
            assert torch.equal(value, sb["state"][k][name]), name
    assert sched.state_dict() == s2.state_dict()
    assert restored.step == 3 and restored.extra == {"samples_seen": 24} and not restored.resharded
    assert torch.equal(restored.rank_state["rng.torch"], rank_state(11)["rng.torch"])
    assert int(restored.rank_state["data.batch"]) == 11
    # and training continues identically
    x = torch.ones(2, 4)
    for m, o in ((model, opt), (m2, o2)):
        m(x).sum().backward()
        o.step()
    assert all(torch.equal(a, b) for a, b in zip(model.parameters(), m2.parameters()))


def test_partial_and_uncommitted_folders_do_not_count_and_are_cleaned(tmp_path):
    model, opt, sched = make()
    mgr = CheckpointManager(tmp_path)
    mgr.save(2, model=model, optimizer=opt, scheduler=sched)
    (tmp_path / "step-000000004.partial").mkdir()
    (tmp_path / "step-000000004.partial" / "__0_0.distcp").write_bytes(b"torn")
    (tmp_path / "step-000000006").mkdir()  # no COMMITTED.json: not complete
    (tmp_path / "step-000000001.deleting").mkdir()
    assert mgr.complete_steps() == [2]
    removed = mgr.prepare()
    assert sorted(p.name for p in removed) == ["step-000000001.deleting", "step-000000004.partial"]
    assert mgr.latest_step() == 2


def test_retention_keeps_last_and_deletes_only_after_a_newer_commit(tmp_path):
    model, opt, sched = make()
    mgr = CheckpointManager(tmp_path, save_every=1, keep_last=2)
    for step in (1, 2, 3):
        mgr.save(step, model=model, optimizer=opt, scheduler=sched)
    assert mgr.complete_steps() == [2, 3]
    with pytest.raises(TypeError):  # a save that fails before committing...
        mgr.save(4, model=model, optimizer=opt, scheduler=sched, rank_state={"bad": 1})
    assert mgr.complete_steps() == [2, 3]  # ...deletes nothing
    assert (tmp_path / "step-000000004.partial").exists()
    mgr.prepare()
    mgr.save(4, model=model, optimizer=opt, scheduler=sched)
    assert mgr.complete_steps() == [3, 4]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["step-000000003", "step-000000004"]


@pytest.mark.parametrize("keep", [0, 1])
def test_keep_last_below_two_is_rejected(tmp_path, keep):
    with pytest.raises(UserError, match="keep_last: must be >= 2"):
        CheckpointManager(tmp_path, keep_last=keep)
    with pytest.raises(UserError, match="save_every"):
        CheckpointManager(tmp_path, save_every=0)


def test_corrupt_records_raise_one_line_user_errors(tmp_path):
    model, opt, sched = make()
    mgr = CheckpointManager(tmp_path)
    folder = mgr.save(2, model=model, optimizer=opt, scheduler=sched)
    (folder / STATE_FILE).write_text("{not json")
    with pytest.raises(CheckpointError) as err:
        mgr.load(2, model=fresh()[0])
    assert str(folder / STATE_FILE) in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(CheckpointError, match="not a committed checkpoint"):
        mgr.load(7, model=fresh()[0])


def test_state_of_another_model_is_refused(tmp_path):
    model, opt, sched = make()
    folder = CheckpointManager(tmp_path).save(2, model=model, optimizer=opt, scheduler=sched)
    other = torch.nn.Sequential(torch.nn.Linear(4, 6), torch.nn.Tanh(), torch.nn.Linear(6, 3))
    with pytest.raises(CheckpointError, match="Size mismatch") as err:
        CheckpointManager(tmp_path).load(2, model=other, optimizer=torch.optim.AdamW(other.parameters()))
    assert str(err.value).startswith(f"{folder}: cannot load") and "\n" not in str(err.value)


def test_dcp_shards_repeat_but_final_safetensors_are_byte_identical(tmp_path):
    digests = []
    for name in ("a", "b"):
        model, opt, sched = make()
        folder = CheckpointManager(tmp_path / name).save(3, model=model, optimizer=opt, scheduler=sched)
        digests.append({p.name: p.read_bytes() for p in folder.iterdir()})
        export_safetensors(tmp_path / name / "model.safetensors", model.state_dict())
    assert digests[0]["__0_0.distcp"] == digests[1]["__0_0.distcp"]
    assert digests[0][STATE_FILE] == digests[1][STATE_FILE]
    a = (tmp_path / "a" / "model.safetensors").read_bytes()
    assert a == (tmp_path / "b" / "model.safetensors").read_bytes()


def test_split_and_join_keep_non_tensor_values_out_of_dcp():
    tree = {
        "state": {"w": {"step": torch.tensor(2.0), "buf": torch.ones(2)}},
        "param_groups": [{"lr": 0.1, "betas": (0.9, 0.99), "params": ["w"]}],
    }
    tensors, skeleton = split_tensors(tree, "optim")
    assert set(tensors) == {"state"} and json.loads(json.dumps(skeleton)) == skeleton
    flat = {"optim.state.w.step": tensors["state"]["w"]["step"], "optim.state.w.buf": tensors["state"]["w"]["buf"]}
    back = join_tensors(json.loads(json.dumps(skeleton)), flat)
    assert back["param_groups"][0]["betas"] == (0.9, 0.99)
    assert torch.equal(back["state"]["w"]["buf"], torch.ones(2))
    with pytest.raises(TypeError):
        split_tensors({"x": object()})


def _flip_byte(path, offset=None):
    data = bytearray(path.read_bytes())
    i = len(data) // 2 if offset is None else offset
    data[i] ^= 0x01
    path.write_bytes(bytes(data))


def test_commit_records_every_files_digest(tmp_path):
    from artifacts.checkpoint import checkpoint_problems
    from artifacts.hashing import sha256_file

    model, opt, sched = make()
    folder = CheckpointManager(tmp_path, save_every=5).save(5, model=model, optimizer=opt, scheduler=sched)
    files = json.loads((folder / COMMIT_FILE).read_text())["files"]
    assert set(files) == {".metadata", "__0_0.distcp", STATE_FILE}
    for name, meta in files.items():
        assert meta == {"sha256": sha256_file(folder / name), "size": (folder / name).stat().st_size}
    assert checkpoint_problems(folder) == []
    _flip_byte(folder / "__0_0.distcp")
    assert checkpoint_problems(folder) == [f"{folder / '__0_0.distcp'}: sha256 mismatch (content changed)"]


def test_resume_step_sets_damaged_checkpoints_aside_and_falls_back(tmp_path):
    model, opt, sched = make()
    mgr = CheckpointManager(tmp_path, save_every=5, keep_last=3)
    for step in (5, 10, 15):
        mgr.save(step, model=model, optimizer=opt, scheduler=sched)
    _flip_byte(mgr.step_dir(15) / "__0_0.distcp")
    meta = mgr.step_dir(10) / ".metadata"
    meta.write_bytes(meta.read_bytes()[:-7])  # truncated
    size = meta.stat().st_size
    lines: list[str] = []
    assert mgr.resume_step(log=lines.append) == 5
    assert lines == [
        f"checkpoint {mgr.step_dir(15)} is damaged: {mgr.step_dir(15) / '__0_0.distcp'}: sha256 mismatch "
        "(content changed); set aside as step-000000015.damaged",
        f"checkpoint {mgr.step_dir(10)} is damaged: {meta}: size {size} != recorded {size + 7}; "
        "set aside as step-000000010.damaged",
        "resuming from step 5, the newest intact checkpoint",
    ]
    assert mgr.complete_steps() == [5]
    assert (tmp_path / "step-000000015.damaged").is_dir()
    # The restored state is step 5's, exactly.
    model2, opt2, sched2 = fresh()
    mgr.load(5, model=model2, optimizer=opt2, scheduler=sched2)
    for a, b in zip(model.parameters(), model2.parameters()):
        assert torch.equal(a, b)
    # The next start clears what was set aside.
    mgr.prepare()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["step-000000005"]


def test_resume_step_without_an_intact_checkpoint_starts_from_scratch(tmp_path):
    model, opt, sched = make()
    mgr = CheckpointManager(tmp_path, save_every=5)
    mgr.save(5, model=model, optimizer=opt, scheduler=sched)
    (mgr.step_dir(5) / STATE_FILE).unlink()
    lines: list[str] = []
    assert mgr.resume_step(log=lines.append) is None
    assert lines[0].endswith(f"{mgr.step_dir(5) / STATE_FILE}: missing; set aside as step-000000005.damaged")
    assert lines[1] == "no intact checkpoint left: starting from step 0"
    assert CheckpointManager(tmp_path / "empty").resume_step(log=lines.append) is None and len(lines) == 2


def test_a_checkpoint_without_digests_is_not_resumed_from(tmp_path):
    model, opt, sched = make()
    mgr = CheckpointManager(tmp_path, save_every=5)
    folder = mgr.save(5, model=model, optimizer=opt, scheduler=sched)
    commit = json.loads((folder / COMMIT_FILE).read_text())
    del commit["files"]
    (folder / COMMIT_FILE).write_text(json.dumps(commit))
    lines: list[str] = []
    assert mgr.resume_step(log=lines.append) is None
    assert "no file digests" in lines[0]


def test_under_an_engine_retention_deletes_only_registered_checkpoints(tmp_path):
    from artifacts.checkpoint import REGISTERED_DIR, checkpoint_problems, is_registered, mark_registered

    model, opt, sched = make()
    lines: list[str] = []
    mgr = CheckpointManager(tmp_path, save_every=1, keep_last=2, registered_by_engine=True, log=lines.append)
    for step in (1, 2, 3, 4):  # no engine registers them (one killed while its ranks go on)
        mgr.save(step, model=model, optimizer=opt, scheduler=sched)
    assert mgr.complete_steps() == [1, 2, 3, 4]
    assert lines == [
        "retention: keeping 3 checkpoints (keep_last=2): step-000000001 not registered yet, "
        "deleted only once the engine has registered them",
        "retention: keeping 4 checkpoints (keep_last=2): step-000000001, step-000000002 not registered yet, "
        "deleted only once the engine has registered them",
    ]
    # The engine registers 1 and 2 (and 3): the next save retires the registered ones
    # beyond keep_last, with their markers; the marker lives beside the folder, which
    # stays exactly as its digests say.
    for step in (1, 2, 3):
        mark_registered(tmp_path, step, f"ckpt-{step}")
    assert is_registered(tmp_path, 2) and checkpoint_problems(mgr.step_dir(2)) == []
    mgr.save(5, model=model, optimizer=opt, scheduler=sched)
    assert mgr.complete_steps() == [4, 5] and len(lines) == 2
    assert sorted(p.name for p in (tmp_path / REGISTERED_DIR).iterdir()) == []
    # A marker speaks for one folder only: a later save of the same step is not registered by it.
    mark_registered(tmp_path, 4, "ckpt-4")
    marker = (tmp_path / REGISTERED_DIR / "step-000000004.json").read_text()
    shutil.rmtree(mgr.step_dir(4))
    (tmp_path / REGISTERED_DIR / "step-000000004.json").write_text(marker)
    mgr.save(4, model=model, optimizer=opt, scheduler=sched)
    assert not is_registered(tmp_path, 4)
    # Without an engine (the trainer called directly) keep_last is all there is.
    plain = CheckpointManager(tmp_path / "plain", save_every=1, keep_last=2)
    for step in (1, 2, 3):
        plain.save(step, model=model, optimizer=opt, scheduler=sched)
    assert plain.complete_steps() == [2, 3]
