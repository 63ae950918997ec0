"""What readers hand to ingest: raw records with their provenance, and damaged regions."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

from pipeline.io.reasons import TRUNCATED_FILE

DEFAULT_TOPICS: dict[str, str] = {
    "interaction.step": "interaction.step",
    "interaction.outcome": "interaction.outcome",
    "preference.pair": "preference.pair",
    "task.prompt": "task.prompt",
}


class RawRecord(NamedTuple):
    """One record as read, before parsing and validation.

    ``payload`` is the exact bytes for JSON sources (MCAP json, JSONL) and an already decoded
    mapping for typed sources (Parquet rows, protobuf messages). ``position`` locates the
    record in its source: ``"log_time=<ns> sequence=<n> channel=<id>"`` for MCAP,
    ``"line=<n>"`` (1-based) for JSONL, ``"row=<n>"`` (0-based) for Parquet.
    ``kind`` is the record kind the topic maps to, or None for an unmapped topic.
    A named tuple: ingest makes one per record, and a frozen dataclass costs 1 us to build.
    """

    kind: str | None
    topic: str
    payload: bytes | dict[str, Any]
    source: str
    position: str
    log_time_ns: int | None = None


@dataclass(frozen=True, slots=True)
class SourceIssue:
    """A damaged region of a source file that yields no records (or records not trusted).

    ``code`` is a stable reason code of :data:`~pipeline.io.reasons.FILE_REASONS`;
    ``messages_lost`` is the number of messages known to be in the region (None when
    unknown, e.g. after a cut).
    ``raw`` holds bytes of the region when they are small enough to keep (≤ 1 MiB).
    ``bytes_lost`` is the size of the region in the file: the bytes whose records are lost
    (for gzip, compressed bytes from the failing block on, plus a partial line).
    ``bytes_missing`` is what the file's own records say the region holds beyond the file's
    end (an MCAP record cut through whose header gives its length); 0 when nothing says.
    """

    code: str
    message: str
    source: str
    position: str
    messages_lost: int | None = None
    raw: bytes | None = None
    bytes_lost: int = 0
    bytes_missing: int = 0


@dataclass
class SourceReport:
    """What a reader saw in one source file; completed once the file is exhausted."""

    source: str
    format: str
    bytes: int
    sha256: str
    records: dict[str, int] = field(default_factory=dict)  # per topic, records yielded
    issues: list[SourceIssue] = field(default_factory=list)

    @property
    def truncated(self) -> bool:
        """The file ends before its format's end (cut, or empty): what followed is unknown."""
        return any(issue.code == TRUNCATED_FILE for issue in self.issues)

    @property
    def status(self) -> str:
        if not self.issues:
            return "ok"
        return "damaged" if sum(self.records.values()) else "unreadable"
