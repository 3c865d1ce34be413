"""Shared fixtures: one small generated log set per session, and a log rewriter."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

SEED = 7


@pytest.fixture(scope="session")
def logset(tmp_path_factory) -> tuple[Path, dict]:
    from drive.world import generate

    out = tmp_path_factory.mktemp("logset")
    manifest = generate(out, logs=8, seconds=10.0, seed=SEED, workers=2)
    return out, manifest


@pytest.fixture(scope="session")
def log_paths(logset) -> list[Path]:
    out, manifest = logset
    return [out / e["file"] for e in manifest["logs"]]


Transform = Callable[[str, str, str, int, bytes], "tuple[str, str, str, int, bytes] | None"]


def rewrite(
    src: Path, dst: Path, transform: Transform | None = None, *, chunk_size: int = 1 << 20, compression: str = "zstd"
) -> None:
    """Copy every message of `src` into `dst` with a plain mcap writer; `transform` gets
    (topic, schema name, message encoding, log time, data) and returns the same tuple
    (possibly changed) or None to drop the message."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
    schema_ids: dict[tuple[str, str, bytes], int] = {}
    channel_ids: dict[str, int] = {}
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        w = Writer(g, chunk_size=chunk_size, compression=comp)
        w.start(profile="", library="tests-rewrite")
        for name, rec in ((m.name, m.metadata) for m in reader.iter_metadata()):
            w.add_metadata(name, dict(rec))
        for schema, channel, message in reader.iter_messages():
            item = (channel.topic, schema.name, channel.message_encoding, message.log_time, message.data)
            if transform is not None:
                item = transform(*item)
                if item is None:
                    continue
            topic, sname, enc, t, data = item
            sdata = schema.data
            senc = schema.encoding
            if sname != schema.name or enc != channel.message_encoding:
                senc = "jsonschema" if enc == "json" else schema.encoding
                if enc == "json" and schema.encoding != "jsonschema":
                    sdata = b'{"type": "object"}'
            key = (sname, senc, sdata)
            if key not in schema_ids:
                schema_ids[key] = w.register_schema(name=sname, encoding=senc, data=sdata)
            if topic not in channel_ids:
                channel_ids[topic] = w.register_channel(topic=topic, message_encoding=enc, schema_id=schema_ids[key])
            w.add_message(channel_id=channel_ids[topic], log_time=t, publish_time=t, data=data)
        w.finish()


# (topic, schema name, schema encoding, schema data, message encoding, log time, data)
Message = tuple[str, str, str, bytes, str, int, bytes]


def read_messages(src: Path) -> tuple[list[Message], dict[str, dict]]:
    """Every message of `src` in file order, and its metadata records by name."""
    from mcap.reader import make_reader

    with open(src, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        msgs = [
            (c.topic, s.name, s.encoding, s.data, c.message_encoding, m.log_time, m.data)
            for s, c, m in reader.iter_messages(log_time_order=False)
        ]
    return msgs, meta


def write_messages(dst: Path, msgs: list[Message], meta: dict[str, dict]) -> None:
    """A log of these messages: one channel per (topic, schema, message encoding), so a
    topic written in two encodings ends up on two channels."""
    from mcap.writer import CompressionType, Writer

    schema_ids: dict[tuple[str, str, bytes], int] = {}
    channel_ids: dict[tuple[str, str, str], int] = {}
    with open(dst, "wb") as g:
        w = Writer(g, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        w.start(profile="", library="tests-write")
        for name, values in meta.items():
            w.add_metadata(name, values)
        for topic, sname, senc, sdata, enc, t, data in msgs:
            key = (sname, senc, sdata)
            if key not in schema_ids:
                schema_ids[key] = w.register_schema(name=sname, encoding=senc, data=sdata)
            ckey = (topic, sname, enc)
            if ckey not in channel_ids:
                channel_ids[ckey] = w.register_channel(topic=topic, message_encoding=enc, schema_id=schema_ids[key])
            w.add_message(channel_id=channel_ids[ckey], log_time=t, publish_time=t, data=data)
        w.finish()


def json_message(topic: str, schema: str, obj: dict, t: int) -> Message:
    """A project JSON message carrying its schema from drive/logs/schemas.py."""
    import json

    from drive.logs.schemas import schema_bytes

    return (topic, schema, "jsonschema", schema_bytes(schema), "json", t, json.dumps(obj, sort_keys=True).encode())
