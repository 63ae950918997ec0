"""Text corpora for pretraining: plain text, JSONL, Parquet files or a dataset saved on disk.

A corpus is a list of documents (strings). Where they come from:

- ``*.txt`` / ``*.md``: one document per paragraph (blank-line separated), as the ``datasets``
  text loader's ``sample_by="paragraph"`` reads it; line breaks inside a paragraph are kept;
- ``*.jsonl`` / ``*.json`` (one object per line) and ``*.parquet``: the ``text_field`` of each
  row;
- a directory written by ``datasets``' ``save_to_disk`` (a ``Dataset`` or a ``DatasetDict``, all
  splits in order): the ``text_field`` column;
- a directory of such files: every file in it, in name order.

Documents that are empty or only whitespace are counted and dropped; a row without the text
field, or whose value is not a string, is an error that names the file and the line.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow.parquet as pq

from pipeline.artifacts import file_sha256

TEXT_SUFFIXES = (".txt", ".md")
JSON_SUFFIXES = (".jsonl", ".json")
PARQUET_SUFFIXES = (".parquet",)
CORPUS_SUFFIXES = TEXT_SUFFIXES + JSON_SUFFIXES + PARQUET_SUFFIXES
SAVED_DATASET_MARKERS = ("dataset_info.json", "dataset_dict.json", "state.json")
_PARAGRAPH_BREAK = re.compile(r"\n[ \t]*\n")


class CorpusError(ValueError):
    """A corpus source that cannot be read; the message names the file (and line)."""


@dataclass
class Corpus:
    """Documents in source order and where they came from."""

    documents: list[str] = field(default_factory=list)
    per_source: dict[str, int] = field(default_factory=dict)
    empty_dropped: int = 0

    def add(self, source: str, texts: Iterable[str]) -> None:
        kept = 0
        for text in texts:
            if text.strip():
                self.documents.append(text)
                kept += 1
            else:
                self.empty_dropped += 1
        self.per_source[source] = self.per_source.get(source, 0) + kept


def corpus_files(path: str | Path) -> list[Path]:
    """The files a corpus path stands for: itself, a saved dataset directory (as one entry), or
    the corpus files of a directory in name order."""
    path = Path(path)
    if path.is_file():
        if path.suffix.lower() not in CORPUS_SUFFIXES:
            raise CorpusError(
                f"{path}: not a corpus file (expected one of {', '.join(CORPUS_SUFFIXES)})"
            )
        return [path]
    if not path.is_dir():
        raise CorpusError(f"{path}: no such corpus file or directory")
    if is_saved_dataset(path):
        return [path]
    files = sorted(
        p for p in path.rglob("*") if p.is_file() and p.suffix.lower() in CORPUS_SUFFIXES
    )
    if not files:
        raise CorpusError(
            f"{path}: no corpus files in this directory ({', '.join(CORPUS_SUFFIXES)})"
        )
    return files


def is_saved_dataset(path: Path) -> bool:
    """Does ``path`` hold a ``datasets`` ``save_to_disk`` directory?"""
    return any((path / m).is_file() for m in SAVED_DATASET_MARKERS)


def read_corpus(paths: Iterable[str | Path], text_field: str = "text") -> Corpus:
    """Every document of every source in ``paths`` (``corpus_files`` order)."""
    corpus = Corpus()
    for path in paths:
        for file in corpus_files(path):
            corpus.add(str(file), _documents(file, text_field))
    return corpus


def corpus_digests(paths: Iterable[str | Path]) -> dict[str, str]:
    """sha256 of every file behind ``paths`` (for a stage fingerprint), keyed by its path."""
    digests = {}
    for path in paths:
        for file in corpus_files(path):
            members = sorted(p for p in file.rglob("*") if p.is_file()) if file.is_dir() else [file]
            for member in members:
                digests[f"corpus/{member}"] = file_sha256(member)
    return digests


def _documents(file: Path, text_field: str) -> Iterator[str]:
    if file.is_dir():
        yield from _saved_dataset(file, text_field)
    elif file.suffix.lower() in TEXT_SUFFIXES:
        yield from paragraphs(_read_text(file))
    elif file.suffix.lower() in JSON_SUFFIXES:
        yield from _json_lines(file, text_field)
    else:
        yield from _parquet(file, text_field)


def paragraphs(text: str) -> list[str]:
    """Blank-line separated paragraphs of ``text``, each stripped of surrounding newlines."""
    return [p.strip("\n") for p in _PARAGRAPH_BREAK.split(text.replace("\r\n", "\n"))]


def _read_text(file: Path) -> str:
    try:
        return file.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise CorpusError(f"{file}: not UTF-8 text (byte {exc.start})") from None


def _json_lines(file: Path, text_field: str) -> Iterator[str]:
    for number, line in enumerate(_read_text(file).splitlines(), start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as exc:
            raise CorpusError(f"{file}:{number}: not a JSON object: {exc.msg}") from None
        yield _text_of(row, text_field, f"{file}:{number}")


def _parquet(file: Path, text_field: str) -> Iterator[str]:
    try:
        table = pq.read_table(file)
    except Exception as exc:  # pyarrow raises several types for a damaged file
        raise CorpusError(f"{file}: cannot read Parquet: {exc}") from None
    yield from _column(table.column_names, table, text_field, str(file))


def _saved_dataset(path: Path, text_field: str) -> Iterator[str]:
    from datasets import Dataset, load_from_disk

    try:
        loaded = load_from_disk(str(path))
    except (OSError, ValueError, FileNotFoundError) as exc:
        raise CorpusError(f"{path}: cannot load the saved dataset: {exc}") from None
    parts = [loaded] if isinstance(loaded, Dataset) else [loaded[s] for s in loaded]
    for part in parts:
        table = part.data.table
        yield from _column(part.column_names, table, text_field, str(path))


def _column(names: list[str], table, text_field: str, where: str) -> Iterator[str]:
    if text_field not in names:
        raise CorpusError(f"{where}: no column {text_field!r} (columns: {', '.join(names)})")
    for number, value in enumerate(table.column(text_field).to_pylist(), start=1):
        if not isinstance(value, str):
            raise CorpusError(f"{where}: row {number}: {text_field!r} is not a string")
        yield value


def _text_of(row: object, text_field: str, where: str) -> str:
    if not isinstance(row, dict):
        raise CorpusError(f"{where}: not a JSON object")
    if text_field not in row:
        raise CorpusError(f"{where}: no field {text_field!r}")
    value = row[text_field]
    if not isinstance(value, str):
        raise CorpusError(f"{where}: field {text_field!r} is not a string")
    return value
