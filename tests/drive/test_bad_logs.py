"""Bad input gives one clear line naming file, topic and log time."""

from __future__ import annotations

import json

import pytest

from base.errors import UserError
from drive.logs.reader import LogError, open_log
from tests.drive.conftest import rewrite

T0 = 1_700_000_000 * 1_000_000_000
SEC = 1_000_000_000


def _err(path) -> str:
    with pytest.raises(UserError) as info:
        open_log(path)
    assert isinstance(info.value, LogError)
    msg = str(info.value)
    assert "\n" not in msg and str(path) in msg
    return msg


def test_truncated_file(log_paths, tmp_path):
    data = log_paths[0].read_bytes()
    bad = tmp_path / "truncated.mcap"
    bad.write_bytes(data[: len(data) // 2])
    msg = _err(bad)
    assert "truncated" in msg and "log time" in msg


def test_not_an_mcap_file(tmp_path):
    bad = tmp_path / "notes.mcap"
    bad.write_text("this is not a log\n")
    assert "not an MCAP file" in _err(bad)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert "MCAP" in _err(empty)
    assert "cannot open" in _err(tmp_path / "missing.mcap")


def test_missing_topic(log_paths, tmp_path):
    bad = tmp_path / "no_dynamics.mcap"
    rewrite(log_paths[0], bad, lambda *m: None if m[0] == "/ego/dynamics" else m)
    msg = _err(bad)
    assert "topic /ego/dynamics" in msg and "required topic missing" in msg


def test_wrong_schema(log_paths, tmp_path):
    bad = tmp_path / "wrong_schema.mcap"
    rewrite(
        log_paths[0], bad, lambda topic, s, e, t, d: (topic, "foxglove.PoseInFrame" if topic == "/tf" else s, e, t, d)
    )
    msg = _err(bad)
    assert "topic /tf" in msg and "foxglove.PoseInFrame" in msg and "foxglove.FrameTransform" in msg
    assert "log time 0.000 s" in msg


def test_message_breaking_its_json_schema(log_paths, tmp_path):
    bad = tmp_path / "bad_command.mcap"

    def breaks(topic, s, e, t, d):
        if topic == "/ego/command" and t == T0 + 4 * SEC:
            obj = json.loads(d)
            obj["command"] = "u-turn"
            d = json.dumps(obj).encode()
        return topic, s, e, t, d

    rewrite(log_paths[0], bad, breaks)
    msg = _err(bad)
    assert "topic /ego/command" in msg and "log time 4.000 s" in msg and "command" in msg


@pytest.mark.parametrize("damage", ["garbage", "cut"])
def test_corrupt_jpeg(log_paths, tmp_path, damage):
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    bad = tmp_path / f"jpeg_{damage}.mcap"

    def corrupt(topic, s, e, t, d):
        if topic == "/cam_front/image_rect_compressed" and t == T0 + 3 * SEC:
            m = CompressedImage.FromString(d)
            m.data = b"\x00\x01not a jpeg" if damage == "garbage" else m.data[: len(m.data) // 2]
            d = m.SerializeToString()
        return topic, s, e, t, d

    rewrite(log_paths[0], bad, corrupt)
    msg = _err(bad)
    assert "topic /cam_front/image_rect_compressed" in msg and "log time 3.000 s" in msg
    assert "JPEG" in msg


def test_undecodable_protobuf(log_paths, tmp_path):
    bad = tmp_path / "bad_proto.mcap"
    rewrite(
        log_paths[0],
        bad,
        lambda topic, s, e, t, d: (
            topic,
            s,
            e,
            t,
            b"\xff\xff\xff" if topic == "/markers/agents" and t == T0 + 2 * SEC else d,
        ),
    )
    msg = _err(bad)
    assert "topic /markers/agents" in msg and "log time 2.000 s" in msg and "cannot decode" in msg


def test_repeated_timestamp_is_still_an_error(log_paths, tmp_path):
    bad = tmp_path / "repeated.mcap"

    def repeat(topic, s, e, t, d):
        # the 5.1 s dynamics message is stamped 5.0 s: two messages at one log time
        return topic, s, e, T0 + 5 * SEC if topic == "/ego/dynamics" and t == T0 + 51 * SEC // 10 else t, d

    rewrite(log_paths[0], bad, repeat)
    msg = _err(bad)
    assert "topic /ego/dynamics" in msg and "log time 5.000 s" in msg and "repeated timestamp" in msg


def test_unknown_light_connector_names_its_time(log_paths, tmp_path):
    bad = tmp_path / "unknown_connector.mcap"

    def rename(topic, s, e, t, d):
        if topic == "/traffic_lights" and t == T0 + 3 * SEC:
            obj = json.loads(d)
            obj["states"] = [{"lane_connector_id": "conn_nowhere", "state": "red"}]
            d = json.dumps(obj).encode()
        return topic, s, e, t, d

    rewrite(log_paths[0], bad, rename)
    msg = _err(bad)
    assert "topic /traffic_lights" in msg and "log time 3.000 s" in msg and "'conn_nowhere'" in msg
