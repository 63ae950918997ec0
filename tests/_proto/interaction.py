"""Protobuf mirrors of interaction.step and interaction.outcome, built as a FileDescriptorProto.

Field names equal the JSON record field names; JSON Schema fields that are not required are
proto3 ``optional`` (or repeated), so that an absent field stays absent after a round trip.
"""

from __future__ import annotations

from functools import cache
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory
from google.protobuf.message import Message

PACKAGE = "rlpipe.test.v1"
FILE_NAME = "rlpipe/test/v1/interaction.proto"
STEP_TYPE = f"{PACKAGE}.InteractionStep"
OUTCOME_TYPE = f"{PACKAGE}.InteractionOutcome"

F = descriptor_pb2.FieldDescriptorProto
SCALARS = {
    "string": F.TYPE_STRING,
    "double": F.TYPE_DOUBLE,
    "int64": F.TYPE_INT64,
    "bool": F.TYPE_BOOL,
}


def _add_fields(message: descriptor_pb2.DescriptorProto, spec: str) -> None:
    """Add fields from lines ``[optional|repeated] <type> <name>``; numbered in order.

    ``<type>`` is a scalar name or a message type name relative to the package.
    """
    for number, line in enumerate(spec.strip().splitlines(), start=1):
        *label, type_name, name = line.split()
        field = message.field.add(name=name, number=number, json_name=name)
        field.label = F.LABEL_REPEATED if label == ["repeated"] else F.LABEL_OPTIONAL
        if type_name in SCALARS:
            field.type = SCALARS[type_name]
        else:
            field.type = F.TYPE_MESSAGE
            field.type_name = f".{PACKAGE}.{type_name}"
        if label == ["optional"]:
            field.proto3_optional = True
            field.oneof_index = len(message.oneof_decl)
            message.oneof_decl.add(name=f"_{name}")


def _map_entry(parent: descriptor_pb2.DescriptorProto, name: str) -> None:
    entry = parent.nested_type.add(name=name)
    entry.options.map_entry = True
    _add_fields(entry, "string key\nstring value")


def file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    """interaction.proto: InteractionStep (nested messages, a map) and InteractionOutcome."""
    fd = descriptor_pb2.FileDescriptorProto(name=FILE_NAME, package=PACKAGE, syntax="proto3")
    step = fd.message_type.add(name="InteractionStep")
    _add_fields(
        step.nested_type.add(name="Observation"), "repeated double features\noptional string text"
    )
    _add_fields(
        step.nested_type.add(name="Action"),
        "int64 id\nrepeated double vector\noptional string text",
    )
    _add_fields(
        step.nested_type.add(name="Latency"),
        "double queue\ndouble prefill\ndouble decode\ndouble network\ndouble render",
    )
    _map_entry(step, "SlicesEntry")
    _add_fields(
        step,
        """
        string event_id
        string episode_id
        int64 step
        string user_id
        string checkpoint
        int64 timestamp_ns
        InteractionStep.Observation observation
        InteractionStep.Action action
        optional double propensity
        repeated double action_probs
        InteractionStep.Latency latency_ms
        repeated InteractionStep.SlicesEntry slices
        bool terminal
        """,
    )
    outcome = fd.message_type.add(name="InteractionOutcome")
    _add_fields(outcome, "string event_id\nstring kind\ndouble value\nint64 timestamp_ns")
    return fd


@cache
def message_classes() -> dict[str, type[Message]]:
    """Message classes by full type name, from a private descriptor pool."""
    pool = descriptor_pool.DescriptorPool()
    pool.Add(file_descriptor())
    return message_factory.GetMessageClassesForFiles([FILE_NAME], pool)


def to_proto(type_name: str, record: dict[str, Any]) -> Message:
    """The protobuf message of a JSON record (proto field names are the record's keys)."""
    return json_format.ParseDict(record, message_classes()[type_name]())
