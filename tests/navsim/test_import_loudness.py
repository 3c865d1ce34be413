"""What import_navsim tells its user, on fixtures in the exact NAVSIM format: missing
blobs and dropped source frames printed by `brainwam run` (live and cached) and carried
in --json; scenes kept beside a time gap whose edge frames jitter by less than MATCH_NS;
a scene filter cut for another window refused in one line; the docs' list of what the
unpickler admits equal to the code's."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

from drive.logs.cutting import MATCH_NS, TIME_GAP, scenes_from_log
from drive.logs.reader import open_log
from drive.navsim import source
from drive.navsim.importer import Importer, Layout, plan_import
from drive.navsim.scene_filter import read_scene_filter
from drive.navsim.source import NavsimError
from tests.navsim import fixture as F

REPO = Path(__file__).resolve().parents[2]

IMPORT_ONLY = """
[pipeline]
name = "navsim-loud"
seed = 0

[stages.navsim_logs]
program = "import_navsim"
params = {{ root = "{root}", split = "mini" }}
"""


@pytest.mark.process
def test_missing_blobs_and_dropped_frames_are_printed_by_run(tmp_path, cli):
    ds = F.write_navsim_dataset(
        tmp_path / "data",
        n_logs=2,
        frames_per_log=16,
        image_size=(64, 36),
        missing_blobs=3,
        drop_frames=2,
        with_lidar=False,
    )
    spec = tmp_path / "spec.toml"
    spec.write_text(IMPORT_ONLY.format(root=ds.root))
    res = cli("run", spec, "--json")
    assert res.rc == 0, res.err[-3000:]
    stage = res.json()["stages"]["navsim_logs"]
    images, frames = stage["left_out"]

    missing = sorted(
        F.frames_of(ds, name)[k]["cams"][cam]["data_path"]
        for name, log in ds.logs.items()
        for k, cam in log.missing_blobs
    )
    assert len(missing) == 3
    assert (images["what"], images["count"], images["detail"], images["more"]) == (
        "camera images",
        3,
        "missing blob 3",
        0,
    )
    assert sorted(line.rsplit("missing ", 1)[1] for line in images["first"]) == missing

    (gapped,) = [name for name, log in ds.logs.items() if log.dropped_frames]
    pos = ds.logs[gapped].dropped_frames[0] - 1  # the last frame before the gap, in the pickle's list
    before = F.frames_of(ds, gapped)[pos]
    assert (frames["what"], frames["count"], frames["more"]) == ("source frames", 2, 0)
    assert frames["detail"] == "absent from the pickles: 1 time gap in 1 log; no scene crosses a gap"
    assert frames["first"] == [
        f"{gapped}: 2 frames missing between frame {pos} (token {before['token']}) and frame {pos + 1}, 1.50 s apart"
    ]

    # printed with the count and the first few, in the run and again when cached
    for human in (res.err, cli("run", spec).err):
        assert "navsim_logs: 3 camera images left out (missing blob 3); first 3:" in human
        assert all(path in human for path in missing)
        assert "navsim_logs: 2 source frames left out (absent from the pickles: 1 time gap in 1 log;" in human
        assert frames["first"][0] in human
    assert "navsim_logs: cached" in cli("run", spec).err


def _gapped_log(tmp_path: Path, jitter_us: int):
    """One 40-frame log whose source frames 13 and 14 are dropped (a 1.5 s gap after frame
    12), the frames at the gap's edges moved `jitter_us` outwards; converted and opened."""
    ds = F.write_navsim_dataset(
        tmp_path / f"data-{jitter_us}",
        n_logs=1,
        frames_per_log=40,
        image_size=(32, 18),
        drop_frames=2,
        with_lidar=False,
    )
    (name,) = ds.logs
    frames = F.frames_of(ds, name)
    assert ds.logs[name].dropped_frames == [13, 14]
    frames[12]["timestamp"] -= jitter_us  # the last frame before the gap
    frames[13]["timestamp"] += jitter_us  # source frame 15, the first after it
    F.rewrite_log(ds, name, frames)
    entry, _ = Importer(Layout(ds.root, ds.split, ds.maps_root), tmp_path / f"out-{jitter_us}", 120.0).convert(
        ds.log_path(name), None
    )
    log = open_log(tmp_path / f"out-{jitter_us}" / entry["file"])
    stats: dict[str, int] = {}
    # every frame an anchor (no 2 Hz grid), so only the gap test tells the cases apart
    tokens = [s.token for s in scenes_from_log(log, log_split="test", stats=stats, scene_rate_hz=None)]
    # the scenes whose windows end at the gap's start (t0 = frame 4) and start at its end
    # (t0 = source frame 19, list index 17): they touch it and cross it not
    edges = (frames[4]["token"], frames[17]["token"])
    return tokens, stats, edges, log


def test_the_cutter_tolerates_timestamp_jitter_at_a_gap_as_at_the_log_ends(tmp_path):
    exact, exact_stats, edges, _ = _gapped_log(tmp_path, 0)
    assert set(edges) <= set(exact) and exact_stats[TIME_GAP] > 0

    jitter = 20_000  # 20 ms, well inside MATCH_NS (60 ms)
    assert jitter * 1000 < MATCH_NS
    jittered, jittered_stats, _, log = _gapped_log(tmp_path, jitter)
    gap = next(g for g in log.gaps if g.topic == "/tf")
    assert gap.end_ns - gap.start_ns == 1_500_000_000 + 2 * jitter * 1000  # the jitter is in the log
    assert jittered == exact and jittered_stats == exact_stats

    # beyond MATCH_NS the frames are not at their slots: the two scenes cross the gap
    far, far_stats, _, _ = _gapped_log(tmp_path, 80_000)
    assert set(far) == set(exact) - set(edges)
    assert far_stats == {**exact_stats, "scenes": exact_stats["scenes"] - 2, TIME_GAP: exact_stats[TIME_GAP] + 2}


def _filter(tmp_path: Path, **window) -> Path:
    path = tmp_path / "navtest.yaml"
    doc = {"_target_": "navsim.common.dataclasses.SceneFilter", "frame_interval": 1, "has_route": True}
    path.write_text(yaml.safe_dump({**doc, **window, "log_names": ["a"], "tokens": ["0123456789abcdef"]}))
    return path


@pytest.mark.parametrize(
    ("key", "value", "ours"),
    [("num_history_frames", 3, 4), ("num_history_frames", 5, 4), ("num_future_frames", 16, 10)],
)
def test_a_scene_filter_for_another_window_is_one_line(tmp_path, key, value, ours):
    path = _filter(tmp_path, **{key: value})
    with pytest.raises(NavsimError) as exc:
        read_scene_filter(path)
    message = str(exc.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: {key}: {value}, but ours is {ours} (")


def test_navsim_one_stage_windows_are_read(tmp_path):
    for window in ({"num_history_frames": 4, "num_future_frames": 10}, {}):
        filt = read_scene_filter(_filter(tmp_path, **window))
        assert (filt.num_history_frames, filt.num_future_frames) == (4, 10)
        assert filt.log_names == {"a"} and filt.tokens == {"0123456789abcdef"}


def test_the_import_refuses_a_filter_for_another_window_before_converting(tmp_path):
    ds = F.write_navsim_dataset(tmp_path / "data", n_logs=1, frames_per_log=16, image_size=(32, 18), with_lidar=False)
    path = F.write_scene_filter(tmp_path / "navtest_two_stage.yaml", list(ds.logs.values()), num_future=16)
    with pytest.raises(NavsimError, match=re.escape(f"{path}: num_future_frames: 16, but ours is 10")):
        plan_import(Layout(ds.root, ds.split, ds.maps_root), str(path))


def test_the_docs_list_every_global_the_unpickler_admits():
    text = (REPO / "docs" / "navsim.md").read_text()
    section = text.split("## What the importer reports, and what it unpickles", 1)[1].split("\n## ", 1)[0]
    listed = set(re.findall(r"^\| `([\w.]+)` \| `(\w+)` \|", section, flags=re.M))
    assert listed == set(source._ALLOWED)
