"""Strings from data (checkpoint names, slice values, ids) as file names and as text.

Such a string is hostile input: it may hold ``/``, ``..``, ``$``, markup, newlines or control
characters, or be hundreds of characters long. It becomes a file name only through
:func:`file_slug`, a line of terminal or Markdown text only through :func:`one_line` and
:func:`markdown_text`, a piece of HTML only through :func:`html_text`; plots and XML have
their own escaping (``evals.report.plots``, the gate's JUnit writer). Here, below
``pipeline``, so both ``pipeline`` and ``evals`` can use it.
"""

from __future__ import annotations

import hashlib
import html
import re
import unicodedata

SLUG_CHARS = 40
HASH_CHARS = 12
PLAIN_NAME = re.compile(r"[a-z0-9]+(?:[-_][a-z0-9]+)*")
WINDOWS_DEVICES = frozenset(
    {"con", "prn", "aux", "nul", *(f"{d}{i}" for d in ("com", "lpt") for i in range(1, 10))}
)
_NOT_SLUG = re.compile(r"[^A-Za-z0-9.-]+")
_SEPARATOR_RUN = re.compile(r"[._-]{2,}")
_MARKDOWN = re.compile(r"([\\`*_{}\[\]<>()#+!|~&$])")


def file_slug(name: str) -> str:
    """A file name (without suffix) for ``name``, at most 54 ASCII characters.

    A plain name (lower-case ASCII letters and digits joined by single ``-`` or ``_``, at most
    40 characters, not a Windows device name) is its own slug, so ``iql`` stays
    ``decisions/iql.json``. Any other name becomes a readable ASCII slug of it, ``--`` and the
    first 12 hex digits of the SHA-256 of its exact UTF-8 bytes: ``team/assist-v3`` →
    ``team_assist-v3--<hash>``, ``team:assist-v3`` → the same slug with another hash. Two
    names never share a slug, on case-insensitive file systems too: only changed names
    contain ``--``, and those differ by their hash.
    """
    if len(name) <= SLUG_CHARS and PLAIN_NAME.fullmatch(name) and name not in WINDOWS_DEVICES:
        return name
    ascii_text = unicodedata.normalize("NFKD", name).encode("ascii", "ignore").decode("ascii")
    readable = _SEPARATOR_RUN.sub("_", _NOT_SLUG.sub("_", ascii_text))
    readable = readable[:SLUG_CHARS].strip("._-") or "name"
    digest = hashlib.sha256(name.encode("utf-8", "surrogatepass")).hexdigest()
    return f"{readable}--{digest[:HASH_CHARS]}"


def one_line(text: str) -> str:
    """``text`` with the backslash and every character that is not printable (newline, tab,
    escape and other control or format characters, lone surrogates) written as its Python
    escape (``\\\\``, ``\\n``, ``\\x1b``), so a name prints on one line, cannot steer a
    terminal, and two names never print alike."""
    return "".join(ch if ch.isprintable() and ch != "\\" else ascii(ch)[1:-1] for ch in text)


def html_text(value: object) -> str:
    """``str(value)`` as HTML text, quotes escaped too, so it is safe in an attribute."""
    return html.escape(str(value), quote=True)


def markdown_text(text: str) -> str:
    """``text`` as literal Markdown inline text: :func:`one_line`, with every character that
    Markdown could read as markup (emphasis, links, tables, HTML, entities, ``$`` math)
    backslash-escaped."""
    return _MARKDOWN.sub(r"\\\1", one_line(text))
