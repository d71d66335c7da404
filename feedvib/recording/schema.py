"""The channels of a feedvib recording (docs/design.md §6): topics, JSON schemas, field layouts.

Every channel is JSON-encoded with a JSON schema so that Foxglove and any MCAP reader can
open and plot it. The writer emits the fields of the flat channels (``/axis/state``,
``/deflection``) always in the order of :attr:`ChannelSpec.fields` and declares that in the
channel's metadata under :data:`LAYOUT_KEY`; the reader then takes a vectorised fast path
for those channels and falls back to general JSON parsing for anything else.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

AXIS_TOPIC = "/axis/state"
DEFLECTION_TOPIC = "/deflection"
EVENTS_TOPIC = "/events"
POLICY_TOPIC = "/policy"
IMAGE_TOPIC = "/camera/image"

#: Channel metadata key naming the fixed order of the message's top-level fields.
LAYOUT_KEY = "feedvib.field_order"

#: Names of the metadata records every recording carries.
META_RIG = "rig"
META_CAMERA = "camera"
META_FEEDVIB = "feedvib"
META_SUMMARY = "recording"

#: Kinds of ``/events`` messages that the recorder emits (others are allowed).
EVENT_KINDS = ("recording_start", "move_start", "target", "settled", "fault", "program_end",
               "recording_end")


@dataclass(frozen=True)
class ChannelSpec:
    """One channel: topic, schema name, JSON schema and (for flat channels) field layout.

    :param topic: MCAP topic.
    :param schema_name: schema record name.
    :param properties: JSON-schema ``properties`` of the message object.
    :param fields: the field order the writer emits, or ``()`` when not fixed.
    :param dtypes: pandas dtype of each field of a flat channel.
    """

    topic: str
    schema_name: str
    description: str
    properties: dict[str, Any]
    fields: tuple[str, ...] = ()
    dtypes: tuple[str, ...] = ()

    def json_schema(self) -> bytes:
        """The JSON schema document of the channel (UTF-8)."""
        doc = {
            "title": self.schema_name,
            "description": self.description,
            "type": "object",
            "properties": self.properties,
        }
        if self.fields:
            doc["required"] = list(self.fields)
        return json.dumps(doc, indent=1).encode()

    def channel_metadata(self) -> dict[str, str]:
        """Channel metadata: the declared field order of flat channels."""
        return {LAYOUT_KEY: ",".join(self.fields)} if self.fields else {}


def _number(description: str, nullable: bool = False) -> dict[str, Any]:
    return {"type": ["number", "null"] if nullable else "number", "description": description}


AXIS = ChannelSpec(
    topic=AXIS_TOPIC,
    schema_name="feedvib.AxisState",
    description="Axis state once per PLC cycle (or per control step when read over ADS).",
    properties={
        "time_s": _number("time on the recording's time base, s (plc_cycle × cycle time)"),
        "plc_cycle": {"type": "integer",
                      "description": "PLC cycle counter (MAIN.nCycle), unwrapped past its "
                                     "UDINT wrap"},
        "position_mm": _number("actual position, mm"),
        "velocity_mm_s": _number("actual velocity, mm/s"),
        "command_mm_s": _number("velocity command in force, mm/s (after the safety envelope)"),
    },
    fields=("time_s", "plc_cycle", "position_mm", "velocity_mm_s", "command_mm_s"),
    dtypes=("float64", "int64", "float64", "float64", "float64"),
)

DEFLECTION = ChannelSpec(
    topic=DEFLECTION_TOPIC,
    schema_name="feedvib.Deflection",
    description="Deflection of the flexible attachment, one message per measurement.",
    properties={
        "time_s": _number("time the measurement refers to (exposure), same time base as axis, s"),
        "deflection_mm": _number("deflection, mm (null when the measurement failed)", True),
        "source": {"type": "string", "description": "camera, sim-camera or an ADS symbol"},
        "quality": _number("measurement quality 0…1 (0 = no measurement)"),
        "latency_s": _number("measured time from exposure until the value was available, s",
                             True),
    },
    fields=("time_s", "deflection_mm", "source", "quality", "latency_s"),
    dtypes=("float64", "float64", "string", "float64", "float64"),
)

EVENTS = ChannelSpec(
    topic=EVENTS_TOPIC,
    schema_name="feedvib.Event",
    description="Discrete events: move start, target reached, settled, faults, program phases.",
    properties={
        "time_s": _number("time of the event, s"),
        "kind": {"type": "string", "description": " | ".join(EVENT_KINDS) + " | …"},
        "data": {"type": "object", "description": "event details (target_mm, speed_mm_s, …)"},
    },
)

POLICY = ChannelSpec(
    topic=POLICY_TOPIC,
    schema_name="feedvib.PolicyStep",
    description="One decision of a policy: what it saw and what it did.",
    properties={
        "time_s": _number("time of the decision, s"),
        "observation": {"type": "array", "items": {"type": "number"},
                        "description": "observation vector (feedvib.task layout)"},
        "action": {"type": "array", "items": {"type": "number"},
                   "description": "action, scaled to [-1, 1]"},
        "value": _number("the critic's value estimate", True),
    },
)

IMAGE = ChannelSpec(
    topic=IMAGE_TOPIC,
    schema_name="foxglove.CompressedImage",
    description="A compressed image",
    properties={
        "timestamp": {
            "type": "object", "title": "time",
            "properties": {"sec": {"type": "integer", "minimum": 0},
                           "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
            "description": "Timestamp of image",
        },
        "frame_id": {"type": "string", "description": "Frame of reference for the image."},
        "data": {"type": "string", "contentEncoding": "base64",
                 "description": "Compressed image data"},
        "format": {"type": "string",
                   "description": "Image format\n\nSupported values: `webp`, `jpeg`, `png`, `avif`"},
    },
)

#: All channels, in the order the writer registers them (channel ids 1…5).
CHANNELS: tuple[ChannelSpec, ...] = (AXIS, DEFLECTION, EVENTS, POLICY, IMAGE)
BY_TOPIC: dict[str, ChannelSpec] = {c.topic: c for c in CHANNELS}

#: Channels the fitting stage needs; a recording without them is refused.
REQUIRED_TOPICS: tuple[str, ...] = (AXIS_TOPIC, DEFLECTION_TOPIC)
