"""JSON schemas (jsonschema, draft 2020-12) of the custom log messages.

They travel inside every log as the channel's schema (encoding `jsonschema`) and the
reader validates each message against its own copy, so a log from another writer is
held to the same contract.
"""

from __future__ import annotations

import json
from functools import cache

_XY = {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2}
_POLYLINE = {"type": "array", "items": _XY, "minItems": 2}
_POLYGON = {"type": "array", "items": _XY, "minItems": 3}
_ID = {"type": "string", "minLength": 1}
_STAMP = {"type": "integer", "minimum": 0}

EGO_DYNAMICS = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "brainwam.EgoDynamics",
    "description": "Ego velocity and acceleration in the rear-axle frame (x forward, y left).",
    "type": "object",
    "required": ["timestamp_ns", "velocity", "acceleration"],
    "properties": {
        "timestamp_ns": _STAMP,
        "frame_id": {"type": "string"},
        "velocity": _XY,
        "acceleration": _XY,
        "yaw_rate": {"type": "number"},
    },
}

DRIVING_COMMAND = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "brainwam.DrivingCommand",
    "description": "NAVSIM driving command and a natural-language navigation instruction.",
    "type": "object",
    "required": ["timestamp_ns", "command", "instruction"],
    "properties": {
        "timestamp_ns": _STAMP,
        "command": {"enum": ["left", "straight", "right", "unknown"]},
        "instruction": {"type": "string"},
    },
}

TRAFFIC_LIGHTS = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "brainwam.TrafficLightStates",
    "description": "Signal state of each lane connector controlled by a traffic light.",
    "type": "object",
    "required": ["timestamp_ns", "states"],
    "properties": {
        "timestamp_ns": _STAMP,
        "states": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["lane_connector_id", "state"],
                "properties": {
                    "lane_connector_id": _ID,
                    "state": {"enum": ["green", "yellow", "red", "unknown"]},
                },
            },
        },
    },
}

# Value sets of the enum fields (docs/logs.md lists them; the reader and scenes use them).
DRIVABLE_AREA_TYPES = ("roadblock", "car_park", "generic")
STOP_LINE_TYPES = ("pedestrian_crossing", "stop_sign", "traffic_light", "turn_stop", "yield", "unknown")

_LANE_COMMON = {
    "id": _ID,
    "centerline": _POLYLINE,
    "left_boundary": _POLYLINE,
    "right_boundary": _POLYLINE,
    "speed_limit": {"type": "number", "exclusiveMinimum": 0},
    # When given, the lane's polygon as drawn in the source map (else the two boundaries).
    "polygon": _POLYGON,
    # The roadblock (for a connector: the roadblock connector) that contains it.
    "roadblock_id": _ID,
}


def _polygons(required: tuple[str, ...] = (), **extra: dict) -> dict:
    """A list of `{id, polygon, ...extra}` items."""
    return {
        "type": "array",
        "items": {
            "type": "object",
            "required": ["id", "polygon", *required],
            "properties": {"id": _ID, "polygon": _POLYGON, **extra},
        },
    }


MAP = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "brainwam.Map",
    "description": "Lane-level map in the `map` frame (metres).",
    "type": "object",
    "required": ["map_id", "lanes", "lane_connectors", "intersections", "drivable_areas"],
    "properties": {
        "map_id": _ID,
        "frame_id": {"type": "string"},
        "lanes": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["id", "centerline", "left_boundary", "right_boundary"],
                "properties": {
                    **_LANE_COMMON,
                    "predecessors": {"type": "array", "items": _ID},
                    "successors": {"type": "array", "items": _ID},
                },
            },
        },
        "lane_connectors": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["id", "centerline", "left_boundary", "right_boundary", "incoming_lane", "outgoing_lane"],
                "properties": {
                    **_LANE_COMMON,
                    "incoming_lane": _ID,
                    "outgoing_lane": _ID,
                    "intersection_id": _ID,
                    "has_traffic_light": {"type": "boolean"},
                    "turn": {"enum": ["left", "straight", "right"]},
                    "stop_line_ids": {"type": "array", "items": _ID},
                },
            },
        },
        "intersections": _polygons(),
        "drivable_areas": _polygons(type={"enum": list(DRIVABLE_AREA_TYPES)}),
        "crosswalks": _polygons(),
        "roadblock_connectors": _polygons(),
        "walkways": _polygons(),
        "stop_lines": _polygons(type={"enum": list(STOP_LINE_TYPES)}, required=("type",)),
    },
}

ROUTE = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "brainwam.Route",
    "description": "The ego's route from this log time on: lane and lane-connector ids in driving order, "
    "and optionally the roadblocks and roadblock connectors it passes.",
    "type": "object",
    "required": ["timestamp_ns", "lane_ids"],
    "properties": {
        "timestamp_ns": _STAMP,
        "lane_ids": {"type": "array", "items": _ID, "minItems": 1},
        "roadblock_ids": {"type": "array", "items": _ID, "minItems": 1},
    },
}

FRAME_TOKEN = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "brainwam.FrameToken",
    "description": "The source dataset's id of the frame at this log time (NAVSIM keys scenes by it).",
    "type": "object",
    "required": ["timestamp_ns", "token"],
    "properties": {
        "timestamp_ns": _STAMP,
        "token": _ID,
    },
}

SCHEMAS: dict[str, dict] = {
    s["title"]: s for s in (EGO_DYNAMICS, DRIVING_COMMAND, TRAFFIC_LIGHTS, MAP, ROUTE, FRAME_TOKEN)
}


def schema_bytes(name: str) -> bytes:
    return json.dumps(SCHEMAS[name], sort_keys=True, separators=(",", ":")).encode()


@cache
def validator(name: str):
    import jsonschema

    cls = jsonschema.validators.validator_for(SCHEMAS[name])
    return cls(SCHEMAS[name])
