"""What the bench scripts that time a peer library need: its venv and a worker process.

A peer (d3rlpy, TRL) runs in a venv of its own, made by :func:`ensure_venv`, and each side of a
comparison in a long-lived :class:`Worker` process. Only the standard library: a peer's venv
runs the bench scripts, and so this module, with neither the project nor its dependencies.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, Any

REPO_ROOT = Path(__file__).resolve().parent.parent


class Worker:
    """A long-lived worker process, ``command`` run from the repository root with
    ``OMP_NUM_THREADS`` and ``MKL_NUM_THREADS`` set to ``threads`` (and ``env`` on top), its
    stderr in ``log``. The protocol is one line a message: the worker writes a line when it is
    ready, then answers every ``N`` it reads on stdin with a JSON line."""

    def __init__(
        self,
        command: Sequence[str],
        name: str,
        threads: int,
        log: IO,
        env: dict[str, str] | None = None,
    ):
        env = {
            **os.environ,
            "OMP_NUM_THREADS": str(threads),
            "MKL_NUM_THREADS": str(threads),
            **(env or {}),
        }
        self.name, self.log = name, log
        self.proc = subprocess.Popen(
            list(command),
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=log,
            text=True,
            cwd=REPO_ROOT,
            env=env,
        )

    def _readline(self) -> str:
        line = self.proc.stdout.readline()
        if not line:
            self.proc.wait()
            self.log.flush()
            self.log.seek(0)
            tail = "\n".join(self.log.read().strip().splitlines()[-15:])
            raise RuntimeError(f"{self.name} worker exited {self.proc.returncode}:\n{tail}")
        return line

    def wait_ready(self) -> str:
        """The worker's ready line, without its newline."""
        return self._readline().rstrip("\n")

    def run(self, steps: int) -> Any:
        """Ask for ``steps`` steps; the worker's answer, parsed from JSON."""
        self.proc.stdin.write(f"{steps}\n")
        self.proc.stdin.flush()
        return json.loads(self._readline())

    def close(self) -> None:
        if self.proc.stdin:
            self.proc.stdin.close()
        self.proc.wait()


def _stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def ensure_venv(
    venv: Path,
    requirements: Sequence[str],
    check_import: str,
    version: str,
    pinned_first: str | None = None,
    *,
    say: Callable[[str], None] = _stderr,
    expect: str = "a minute or two",
) -> tuple[Path, float | None]:
    """The python of ``venv`` and the seconds its install took (None when ``check_import``'s
    ``__version__`` is already ``version`` there, and nothing is installed).

    Otherwise the venv is created and ``requirements`` pip-installed; ``pinned_first`` (say
    ``"torch==2.13.0"``) goes in first, alone, and then pins the rest by a constraint file, so
    that pip never replaces it with another build (a CUDA torch of many GB). ``say`` gets the
    line that announces the install; ``expect`` is how long it is said to take."""
    python = venv / "bin" / "python"
    check = [str(python), "-c", f"import {check_import}; print({check_import}.__version__)"]
    if python.exists():
        found = subprocess.run(check, capture_output=True, text=True)
        if found.returncode == 0 and found.stdout.strip() == version:
            return python, None
    everything = [pinned_first, *requirements] if pinned_first else list(requirements)
    say(f"installing {' '.join(everything)} into {venv} ({expect})")
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = [str(python), "-m", "pip", "install", "--quiet"]
    if pinned_first:
        subprocess.run([*pip, pinned_first], check=True)
        name = re.split(r"[\s<>=!~;\[]", pinned_first, maxsplit=1)[0]
        constraint = venv / f"{name}-constraint.txt"
        constraint.write_text(pinned_first + "\n")
        pip += ["-c", str(constraint)]
    if requirements:
        subprocess.run([*pip, *requirements], check=True)
    subprocess.run(check, check=True, capture_output=True)
    return python, time.perf_counter() - start


def print_targets(missed: Sequence[str]) -> None:
    """One ``TARGET MISSED: ...`` line per missed target, or ``all targets met``."""
    for line in missed:
        print(f"TARGET MISSED: {line}")
    if not missed:
        print("all targets met")


def fmt(value: float | None, spec: str = ".1f") -> str:
    """A number for a table, "n/a" when missing."""
    return "n/a" if value is None else format(value, spec)


def table(rows: list[list[str]]) -> None:
    """Print rows as columns: the first left-aligned, the rest right-aligned."""
    widths = [max(len(row[c]) for row in rows) for c in range(len(rows[0]))]
    for row in rows:
        cells = [
            cell.ljust(w) if c == 0 else cell.rjust(w)
            for c, (cell, w) in enumerate(zip(row, widths, strict=True))
        ]
        print("  ".join(cells).rstrip())
