"""Protobuf schemas built in Python for reader tests (no protoc, no generated code)."""
