"""The run file's format: its version, channels, JSON schemas and default message and chunk sizes.

What :class:`~piezo_hil.edges.recording.RunWriter` writes and :mod:`piezo_hil.edges.runfile`
reads back; the layout is described in :mod:`piezo_hil.edges.recording`.
"""

from __future__ import annotations

from typing import Any

from piezo_hil.edges.telemetry import block_size_bytes

__all__ = ["FORMAT_VERSION", "TOPICS", "JSON_SCHEMAS", "DEFAULT_CHUNK_BYTES", "MAX_MESSAGE_SAMPLES",
           "default_message_samples", "default_chunk_bytes"]

FORMAT_VERSION = 1
"""Version of the run-file layout (the ``format_version`` of ``/config``)."""

TOPICS = ("/samples", "/commands", "/faults", "/stats", "/events", "/config")
"""Every channel of a run file."""

DEFAULT_CHUNK_BYTES = 256 * 1024
"""Upper bound of the default uncompressed chunk size (about 0.8 s at 20 kHz)."""

_OBJECT = {"type": "object"}
JSON_SCHEMAS: dict[str, tuple[str, dict[str, Any]]] = {
    "/config": (
        "piezo_hil.RunConfig",
        {
            "title": "piezo-hil run description (first message of a run)",
            "type": "object",
            "properties": {
                "format": {"type": "string", "const": "piezo-hil-run"},
                "format_version": {"type": "integer"},
                "piezo_hil_version": {"type": "string"},
                "rig": {"type": "string"},
                "label": {"type": "string"},
                "sample_rate_hz": {"type": "number"},
                "message_samples": {"type": "integer"},
                "start_time_ns": {"type": "integer", "description": "wall clock, ns since the Unix epoch"},
                "config": _OBJECT,
                "models": _OBJECT,
            },
            "required": ["format", "format_version", "rig", "label", "sample_rate_hz", "config", "models"],
        },
    ),
    "/commands": (
        "piezo_hil.Command",
        {
            "title": "A command received by the daemon and its reply",
            "type": "object",
            "properties": {
                "sample": {"type": ["integer", "null"], "description": "loop sample when it was handled"},
                "command": _OBJECT,
                "reply": _OBJECT,
            },
            "required": ["sample", "command", "reply"],
        },
    ),
    "/faults": (
        "piezo_hil.Fault",
        {"title": "A loop fault", "type": "object", "properties": {"sample": {"type": ["integer", "null"]}}},
    ),
    "/stats": (
        "piezo_hil.Stats",
        {"title": "Loop statistics (a few per second)", "type": "object", "properties": {"sample": {"type": ["integer", "null"]}}},
    ),
    "/events": (
        "piezo_hil.Event",
        {"title": "A run event (arm, disarm, model or shaper change, ...)", "type": "object", "properties": {"sample": {"type": ["integer", "null"]}}},
    ),
}
"""Topic -> (schema name, JSON Schema) of the json channels."""

MAX_MESSAGE_SAMPLES = 1 << 20
"""Upper bound of ``message_samples``."""


def default_message_samples(sample_rate_hz: float) -> int:
    """Samples per ``/samples`` message: 50 ms of samples, between 1 and 1000."""
    return int(min(1000, max(1, round(sample_rate_hz / 20.0))))


def default_chunk_bytes(sample_rate_hz: float, message_samples: int) -> int:
    """Chunk size bound so a chunk holds at most about one second of samples.

    ``min(DEFAULT_CHUNK_BYTES, bytes of 1 s of messages)``, and at least one message.
    """
    per_message = block_size_bytes(message_samples) + 31  # + MCAP message record framing
    one_second = per_message * max(1.0, sample_rate_hz / message_samples)
    return int(max(per_message, min(DEFAULT_CHUNK_BYTES, one_second)))
