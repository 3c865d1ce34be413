"""Logs from other writers in the documented contract are ingested like generated ones."""

from __future__ import annotations

import base64
import json

import numpy as np

from drive.logs.cutting import scenes_from_log
from tests.drive.conftest import rewrite

FOXGLOVE = None


def _classes():
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    return {c.DESCRIPTOR.full_name: c for c in (CameraCalibration, CompressedImage, FrameTransform, SceneUpdate)}


def _same_scenes(a, b) -> None:
    sa, sb = list(scenes_from_log(a)), list(scenes_from_log(b))
    assert len(sa) == len(sb) > 0
    for x, y in zip(sa, sb):
        assert x.token == y.token and x.command == y.command and x.instruction == y.instruction
        assert np.allclose(x.target, y.target, atol=1e-5) and np.allclose(x.ego_history, y.ego_history, atol=1e-5)
        assert np.allclose(x.ego_status, y.ego_status)
        assert x.images == y.images and x.future_front == y.future_front
        assert x.agents.track_ids == y.agents.track_ids
        assert np.allclose(x.agents.boxes, y.agents.boxes, atol=1e-4)
        assert np.array_equal(x.traffic_lights.states, y.traffic_lights.states)


def test_log_written_with_mcap_protobuf_support(log_paths, tmp_path):
    """Foxglove messages rebuilt with foxglove-schemas-protobuf and registered with
    mcap-protobuf-support's schema helper, no chunk compression, one topic after another."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer
    from mcap_protobuf.schema import register_schema

    src = log_paths[2]
    classes = _classes()
    dst = tmp_path / "foreign_pb.mcap"
    with open(src, "rb") as f:
        r = make_reader(f)
        msgs = [(c.topic, s.name, c.message_encoding, s.data, m.log_time, m.data) for s, c, m in r.iter_messages()]
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
    msgs.sort(key=lambda m: (m[0], m[4]))  # grouped by topic: chunks overlap in time
    with open(dst, "wb") as g:
        w = Writer(g, compression=CompressionType.NONE, chunk_size=64 * 1024)
        w.start(profile="", library="another-writer")
        w.add_metadata("log-info", meta["log-info"])
        channels = {}
        for topic, sname, enc, sdata, t, data in msgs:
            if topic not in channels:
                if enc == "protobuf":
                    sid = register_schema(w, classes[sname])
                else:
                    sid = w.register_schema(name=sname, encoding="jsonschema", data=sdata)
                channels[topic] = w.register_channel(topic=topic, message_encoding=enc, schema_id=sid)
            if enc == "protobuf":
                data = classes[sname].FromString(data).SerializeToString()
            w.add_message(channel_id=channels[topic], log_time=t, publish_time=t, data=data)
        w.finish()
    _same_scenes(src, dst)


def _to_foxglove_json(sname: str, data: bytes) -> bytes:
    """Foxglove's JSON encoding: field names as in the schema, bytes as base64, time as
    {sec, nsec}."""
    from google.protobuf.json_format import MessageToDict

    msg = _classes()[sname].FromString(data)
    d = MessageToDict(msg, preserving_proto_field_name=True)

    def fix(node, proto):
        for f, v in list(proto.ListFields()):
            if f.message_type is not None and f.message_type.full_name == "google.protobuf.Timestamp":
                node[f.name] = {"sec": v.seconds, "nsec": v.nanos}
            elif f.message_type is not None and getattr(f, "is_repeated", False):
                for sub_node, sub in zip(node[f.name], v):
                    fix(sub_node, sub)
            elif f.message_type is not None and f.message_type.full_name != "google.protobuf.Duration":
                fix(node[f.name], v)

    fix(d, msg)
    if sname == "foxglove.CompressedImage":
        assert base64.b64decode(d["data"]) == msg.data
    return json.dumps(d).encode()


def test_log_with_json_encoded_foxglove_schemas(log_paths, tmp_path):
    dst = tmp_path / "foreign_json.mcap"

    def to_json(topic, sname, enc, t, data):
        if enc == "protobuf":
            return topic, sname, "json", t, _to_foxglove_json(sname, data)
        return topic, sname, enc, t, data

    rewrite(log_paths[3], dst, to_json, compression="lz4")
    from drive.logs.reader import open_log

    log = open_log(dst)
    assert log.schemas["/tf"] == ("foxglove.FrameTransform", "json")
    assert log.schemas["/cam_front/image_rect_compressed"] == ("foxglove.CompressedImage", "json")
    _same_scenes(log_paths[3], dst)
