"""Writes logs in the contract of drive/logs/reader.py: Foxglove protobuf + project JSON.

Everything is built in memory and returned as bytes so the caller can write it
atomically; the bytes depend only on the messages (no wall-clock fields).
"""

from __future__ import annotations

import io
import json

import numpy as np

from drive.logs import reader as L
from drive.logs.schemas import schema_bytes

LIBRARY = "brainwam-drive/1"


def quat_from_yaw(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, float(np.sin(yaw / 2.0)), float(np.cos(yaw / 2.0)))


def _stamp(msg_stamp, t_ns: int) -> None:
    msg_stamp.FromNanoseconds(int(t_ns))


class LogWriter:
    """Raw mcap writer with schemas registered once per name."""

    def __init__(self, chunk_size: int = 32 * 1024, stream=None, compress: bool = True) -> None:
        """Into memory (`finish()` returns the bytes), or into `stream`, an open binary
        file, for logs too large to hold (`finish()` then returns b"").  `compress=False`
        writes plain chunks: for logs that are mostly JPEG bytes, zstd buys nothing."""
        from mcap.writer import CompressionType, Writer

        self._buf = io.BytesIO() if stream is None else stream
        # zstd: most bytes in these logs are JSON and agent markers; small JPEGs barely grow.
        # Small chunks: a damaged file loses little, and a time window reads little.
        self._w = Writer(
            self._buf, chunk_size=chunk_size, compression=CompressionType.ZSTD if compress else CompressionType.NONE
        )
        self._w.start(profile="", library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}

    def _channel(self, topic: str, schema: str, schema_encoding: str, data: bytes, msg_encoding: str) -> int:
        if topic in self._channels:
            return self._channels[topic]
        if schema not in self._schemas:
            self._schemas[schema] = self._w.register_schema(name=schema, encoding=schema_encoding, data=data)
        cid = self._w.register_channel(topic=topic, message_encoding=msg_encoding, schema_id=self._schemas[schema])
        self._channels[topic] = cid
        return cid

    def proto(self, topic: str, msg, t_ns: int) -> None:
        from mcap_protobuf.schema import build_file_descriptor_set

        name = type(msg).DESCRIPTOR.full_name
        if topic not in self._channels:
            fds = build_file_descriptor_set(type(msg)).SerializeToString()
            self._channel(topic, name, "protobuf", fds, "protobuf")
        self._w.add_message(
            channel_id=self._channels[topic], log_time=int(t_ns), publish_time=int(t_ns), data=msg.SerializeToString()
        )

    def frame_token(self, token: str, t_ns: int) -> None:
        """The source dataset's id of the frame at t_ns (scenes anchored there take it)."""
        self.json(L.FRAME_TOKEN_TOPIC, "brainwam.FrameToken", {"timestamp_ns": int(t_ns), "token": token}, t_ns)

    def json(self, topic: str, schema: str, obj: dict, t_ns: int) -> None:
        cid = self._channels.get(topic)
        if cid is None:  # the schema's bytes are built once per log, not per message
            cid = self._channel(topic, schema, "jsonschema", schema_bytes(schema), "json")
        data = json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()
        self._w.add_message(channel_id=cid, log_time=int(t_ns), publish_time=int(t_ns), data=data)

    def metadata(self, name: str, values: dict[str, str]) -> None:
        self._w.add_metadata(name, {k: str(v) for k, v in values.items()})

    def finish(self) -> bytes:
        self._w.finish()
        return self._buf.getvalue() if isinstance(self._buf, io.BytesIO) else b""

    # ------------------------------------------------------------- foxglove helpers
    def image(self, camera: str, jpeg: bytes, t_ns: int) -> None:
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

        m = CompressedImage(frame_id=L.camera_frame(camera), format="jpeg", data=jpeg)
        _stamp(m.timestamp, t_ns)
        self.proto(L.image_topic(camera), m, t_ns)

    def calibration(self, camera: str, width: int, height: int, K: np.ndarray, t_ns: int, D=None) -> None:
        from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration

        P = np.zeros((3, 4))
        P[:, :3] = K
        m = CameraCalibration(
            frame_id=L.camera_frame(camera),
            width=int(width),
            height=int(height),
            distortion_model="plumb_bob",
            D=[float(v) for v in (np.zeros(5) if D is None else np.asarray(D).ravel())],
            K=[float(v) for v in np.asarray(K).ravel()],
            R=[float(v) for v in np.eye(3).ravel()],
            P=[float(v) for v in P.ravel()],
        )
        _stamp(m.timestamp, t_ns)
        self.proto(L.calibration_topic(camera), m, t_ns)

    def transform(self, parent: str, child: str, xyz, quat, t_ns: int) -> None:
        from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

        m = FrameTransform(parent_frame_id=parent, child_frame_id=child)
        _stamp(m.timestamp, t_ns)
        m.translation.x, m.translation.y, m.translation.z = (float(v) for v in xyz)
        m.rotation.x, m.rotation.y, m.rotation.z, m.rotation.w = (float(v) for v in quat)
        self.proto(L.TF_TOPIC, m, t_ns)

    def agents(
        self,
        entities: list[dict],
        deleted: list[str],
        t_ns: int,
        lifetime_ns: int = 200_000_000,
        frame_id: str = L.MAP_FRAME,
    ) -> None:
        """entities: dicts with id, category (one of drive.logs.reader.CATEGORIES), x, y, z, heading,
        length, width, height, vx, vy, color; poses and velocities in `frame_id` (`map`, or
        `base_link`: the ego rear axle at t_ns)."""
        if frame_id not in L.ENTITY_FRAMES:
            raise ValueError(f"agents: frame_id {frame_id!r} is not one of {list(L.ENTITY_FRAMES)}")
        from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
        from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

        m = SceneUpdate()
        for tid in deleted:
            d = m.deletions.add()
            _stamp(d.timestamp, t_ns)
            d.type = SceneEntityDeletion.MATCHING_ID
            d.id = tid
        # What every entity of this update shares, set once and copied (one C call) into
        # each: a protobuf field set from Python costs about as much as the copy.
        shared = SceneEntity(frame_id=frame_id)
        _stamp(shared.timestamp, t_ns)
        shared.lifetime.FromNanoseconds(lifetime_ns)  # shown until the next refresh
        for key in ("category", "vx", "vy"):
            shared.metadata.add().key = key
        shared.cubes.add().color.a = 1.0
        for a in entities:
            e = m.entities.add()
            e.CopyFrom(shared)
            e.id = a["id"]
            category, vx, vy = e.metadata
            category.value, vx.value, vy.value = a["category"], f"{a['vx']:.4f}", f"{a['vy']:.4f}"
            c = e.cubes[0]
            position, orientation, size, color = c.pose.position, c.pose.orientation, c.size, c.color
            position.x, position.y, position.z = a["x"], a["y"], a.get("z", a["height"] / 2.0)
            orientation.x, orientation.y, orientation.z, orientation.w = quat_from_yaw(a["heading"])
            size.x, size.y, size.z = a["length"], a["width"], a["height"]
            color.r, color.g, color.b = a.get("color", (0.6, 0.6, 0.6))
        self.proto(L.AGENTS_TOPIC, m, t_ns)
