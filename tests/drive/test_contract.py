"""A generated log, read with the plain mcap reader, is what docs/logs.md says."""

from __future__ import annotations

import json

import cv2
import numpy as np

DOCUMENTED = {
    "/cam_front/image_rect_compressed": ("foxglove.CompressedImage", "protobuf"),
    "/cam_front/camera_info": ("foxglove.CameraCalibration", "protobuf"),
    "/tf": ("foxglove.FrameTransform", "protobuf"),
    "/markers/agents": ("foxglove.SceneUpdate", "protobuf"),
    "/ego/dynamics": ("brainwam.EgoDynamics", "json"),
    "/ego/command": ("brainwam.DrivingCommand", "json"),
    "/traffic_lights": ("brainwam.TrafficLightStates", "json"),
    "/map": ("brainwam.Map", "json"),
    "/route": ("brainwam.Route", "json"),
}


def test_plain_reader_sees_documented_topics_and_schemas(log_paths):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    from drive.logs.schemas import validator

    with open(log_paths[0], "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        seen = {ch.topic: (summary.schemas[ch.schema_id].name, ch.message_encoding) for ch in summary.channels.values()}
        assert seen == DOCUMENTED
        for schema in summary.schemas.values():
            assert schema.encoding == ("protobuf" if schema.name.startswith("foxglove.") else "jsonschema")
        counts = summary.statistics.channel_message_counts
        by_topic = {summary.channels[c].topic: n for c, n in counts.items()}
        assert by_topic["/cam_front/image_rect_compressed"] == 21  # 10 s at 2 Hz, both ends
        assert by_topic["/ego/dynamics"] == 101  # 10 s at 10 Hz
        assert by_topic["/map"] == 1 and by_topic["/route"] == 1
        images = 0
        for schema, _channel, _message, decoded in reader.iter_decoded_messages(
            topics=["/cam_front/image_rect_compressed", "/tf", "/markers/agents"]
        ):
            if schema.name == "foxglove.CompressedImage":
                img = cv2.imdecode(np.frombuffer(decoded.data, np.uint8), cv2.IMREAD_COLOR)
                assert img is not None and img.shape == (64, 128, 3)
                assert decoded.format == "jpeg" and decoded.frame_id == "cam_front"
                assert img.std() > 5.0  # a rendered scene, not a flat frame
                images += 1
            elif schema.name == "foxglove.FrameTransform":
                assert decoded.parent_frame_id in ("map", "base_link")
            else:
                for e in decoded.entities:
                    meta = {kv.key: kv.value for kv in e.metadata}
                    assert meta["category"] in ("vehicle", "pedestrian", "traffic_cone", "barrier")
                    float(meta["vx"]), float(meta["vy"])
                    assert len(e.cubes) == 1 and e.frame_id == "map"
        assert images == 21
        # every JSON message validates against its schema
        for schema, channel, message in reader.iter_messages(
            topics=[t for t, (_, e) in DOCUMENTED.items() if e == "json"]
        ):
            obj = json.loads(message.data)
            assert not list(validator(schema.name).iter_errors(obj)), channel.topic
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["log-info"]["log_id"] == log_paths[0].stem


def test_manifest_lists_every_log_with_digest(logset):
    import hashlib

    out, manifest = logset
    on_disk = json.loads((out / "log_set.json").read_text())
    assert on_disk == manifest
    assert manifest["format"] == "brainwam.log-set" and len(manifest["logs"]) == 8
    assert {e["layout"] for e in manifest["logs"]} == {"straight", "curve", "intersection", "t_junction"}
    for e in manifest["logs"]:
        data = (out / e["file"]).read_bytes()
        assert hashlib.sha256(data).hexdigest() == e["sha256"] and len(data) == e["bytes"]


def test_reader_decodes_streams(log_paths):
    from drive.logs.reader import open_log

    log = open_log(log_paths[2])
    assert log.camera_names == ("front",)
    assert len(log.pose_times) == 101 and log.poses.shape == (101, 3)
    assert log.map.lanes and log.route_lane_ids[0] in log.map.lanes
    cal = log.cameras["front"].calibration
    assert (cal["width"], cal["height"]) == (128, 64) and cal["K"][0, 0] > 0
    trans, quat = log.cameras["front"].extrinsic
    assert np.isclose(np.linalg.norm(quat), 1.0) and trans[2] > 1.0
    # the ego pose moves consistently with the logged speed
    step = np.linalg.norm(np.diff(log.poses[:, :2], axis=0), axis=1)
    assert np.allclose(step, 0.5 * (log.velocity[:-1, 0] + log.velocity[1:, 0]) * 0.1, atol=0.02)
