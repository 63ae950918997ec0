"""What the bench scripts that time a peer library need: its venv, a worker process, the report.

A peer (d3rlpy, TRL) runs in a venv of its own, made by :func:`ensure_venv`, and each side of a
comparison in a long-lived :class:`Worker` process (:func:`worker_parser`,
:func:`protocol_stream` on the worker's side). Only the standard library: a peer's venv runs the
bench workers, and so this module, with neither the project nor its dependencies.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import re
import statistics
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from types import ModuleType
from typing import IO, Any

REPO_ROOT = Path(__file__).resolve().parent.parent
WORKERS = Path(__file__).resolve().parent / "workers"
# Workers of the Hugging Face peers never reach the network and keep the tokenizers to one thread.
WORKER_ENV = {"HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false"}

TRL_VERSION = "1.20.0"
TRL_REQUIREMENTS = ("torch==2.13.0", f"trl=={TRL_VERSION}")  # torch first, then pinned
DEFAULT_TRL_VENV = Path.home() / ".cache" / "rlpipe-bench" / "trl-venv"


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


def start_worker(
    python: Path, script: str, name: str, log: Path, args: Any, extra: Sequence[str] = ()
) -> Worker:
    """A :class:`Worker` of ``workers/<script>`` run by ``python`` with ``extra`` arguments and the
    parent's ``--threads`` and ``--seed``, in :data:`WORKER_ENV`, its stderr in ``log``."""
    command = [str(python), str(WORKERS / script), *extra]
    command += ["--threads", str(args.threads), "--seed", str(args.seed)]
    return Worker(command, name, args.threads, open(log, "w+"), WORKER_ENV)  # noqa: SIM115


def _stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def sayer(script: str) -> Callable[[str], None]:
    """A progress printer to stderr, each line prefixed ``[bench/<script>]``."""

    def say(message: str) -> None:
        print(f"[bench/{script}] {message}", file=sys.stderr, flush=True)

    return say


def worker_parser(description: str) -> argparse.ArgumentParser:
    """The arguments every worker takes from its parent: ``--data``, ``--threads``, ``--seed``."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--data", type=Path, required=True, help="the parent's data.json")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--seed", type=int, default=0, help="the parent's seed")
    return parser


def protocol_stream() -> IO:
    """The worker's protocol stream: a duplicate of the original stdout, fd 1 then pointed at
    stderr so that library output cannot interleave with it."""
    proto = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)
    return proto


def run_worker(
    serve: Callable[[argparse.Namespace, Any, IO], None], parser: argparse.ArgumentParser
) -> None:
    """A worker's main: ``serve(args, data, proto)`` with the parsed arguments, the parent's
    data.json and the :func:`protocol_stream`. ``serve`` writes its ready line, then answers every
    ``N`` read on stdin with one JSON line."""
    args = parser.parse_args()
    proto = protocol_stream()
    serve(args, json.loads(args.data.read_text()), proto)


def load_by_path(relative: str) -> ModuleType:
    """The stdlib-only module at ``relative`` (to the repository root), loaded from its file, for
    a peer's venv that cannot import the project (``"models/alignment/verifier.py"``)."""
    path = REPO_ROOT / relative
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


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


def ensure_trl_venv(venv: Path, say: Callable[[str], None] = _stderr) -> tuple[Path, float | None]:
    """The python of a venv with TRL (:data:`TRL_VERSION`), created when ``venv`` lacks it, and
    the install's seconds. torch goes first and is pinned, so pip never replaces the local CPU
    wheel with another build."""
    torch, *rest = TRL_REQUIREMENTS
    return ensure_venv(venv, rest, "trl", TRL_VERSION, torch, say=say, expect="a minute or two")


def gemm_peak(threads: int, size: int = 1024, repeats: int = 10) -> float:
    """Best FLOP/s of a ``size``² fp32 ``torch.mm`` with ``threads`` threads."""
    import torch

    torch.set_num_threads(threads)
    a, b = torch.randn(size, size), torch.randn(size, size)
    out = torch.empty(size, size)
    torch.mm(a, b, out=out)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(4):
            torch.mm(a, b, out=out)
        best = min(best, (time.perf_counter() - start) / 4)
    return 2 * size**3 / best


def print_targets(missed: Sequence[str]) -> None:
    """One ``TARGET MISSED: ...`` line per missed target, or ``all targets met``."""
    for line in missed:
        print(f"TARGET MISSED: {line}")
    if not missed:
        print("all targets met")


def median(values: Sequence[float | None]) -> float | None:
    """The median of the values that are not None; None when there are none."""
    present = [v for v in values if v is not None]
    return statistics.median(present) if present else None


def verdict(ratio: float | None, min_ratio: float, error: bool = False) -> str:
    """A target cell: ``>= R met`` / ``>= R MISSED``, or ``error`` / ``n/a`` without a ratio."""
    if ratio is None:
        return "error" if error else "n/a"
    return f">= {min_ratio} {'MISSED' if ratio < min_ratio else 'met'}"


def note(text: str, indent: str = "") -> None:
    """Print ``text`` wrapped at 100 columns, continuation lines indented one more space."""
    print(textwrap.fill(text, 100, initial_indent=indent, subsequent_indent=indent + " "))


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
