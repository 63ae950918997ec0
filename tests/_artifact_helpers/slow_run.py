"""Run a two-stage pipeline whose second stage writes slowly, for the kill test.

Usage: ``python slow_run.py STORE_ROOT``. Prints ``WRITING`` after the first chunk, ``HALFWAY``
at the middle chunk, ``MANIFEST`` when the data files are done (before the store writes the
manifest), ``RENAME`` just before the publishing rename, and the run record as JSON at the end.

Environment: ``SLOW_RUN_DELAY_S`` (seconds between chunks, default 0), ``SLOW_RUN_PAUSE_AT``
(a marker after which the run pauses, so a kill lands exactly there), ``SLOW_RUN_CODE_VERSION``
(a fixed code version, so every process agrees while the source tree is being edited).
"""

from __future__ import annotations

import json
import os
import random
import sys
import time
from pathlib import Path

import pipeline.artifacts
from pipeline.artifacts import ArtifactStore
from pipeline.runner import Runner, Stage, StageContext

FILES = 4
CHUNKS_PER_FILE = 10
CHUNK_BYTES = 4096
DELAY_S = float(os.environ.get("SLOW_RUN_DELAY_S", "0"))
PAUSE_AT = os.environ.get("SLOW_RUN_PAUSE_AT")
PAUSE_S = 30.0
CONFIG = {"seed": 11, "prepare": {"rows": 5}, "slow": {"files": FILES}}


def say(marker: str) -> None:
    print(marker, flush=True)
    if marker == PAUSE_AT:
        time.sleep(PAUSE_S)


def prepare(ctx: StageContext) -> None:
    (ctx.out / "rows.txt").write_text(
        "".join(f"{ctx.seed * row}\n" for row in range(ctx.config["rows"]))
    )


def slow(ctx: StageContext) -> None:
    last_row = int((ctx.inputs["prepare"] / "rows.txt").read_text().split()[-1])
    rng = random.Random(1000 * ctx.seed + last_row)
    written = 0
    for index in range(ctx.config["files"]):
        with open(ctx.out / f"part-{index}.bin", "wb") as handle:
            for _ in range(CHUNKS_PER_FILE):
                handle.write(rng.randbytes(CHUNK_BYTES))
                handle.flush()
                written += 1
                if written == 1:
                    say("WRITING")
                if written == FILES * CHUNKS_PER_FILE // 2:
                    say("HALFWAY")
                time.sleep(DELAY_S)
    ctx.manifest["chunks"] = written
    say("MANIFEST")


def slow_rename(real_rename):
    def rename(source, destination):
        if Path(source).parent.name == ".staging" and Path(source).name.startswith("slow-"):
            say("RENAME")
        real_rename(source, destination)

    return rename


def main() -> None:
    pipeline.artifacts.os.rename = slow_rename(os.rename)
    stages = [
        Stage("prepare", "prepare", (), prepare),
        Stage("slow", "slow", ("prepare",), slow),
    ]
    runner = Runner(
        ArtifactStore(sys.argv[1]),
        stages,
        CONFIG,
        code_version=os.environ.get("SLOW_RUN_CODE_VERSION"),
        log=lambda line: print(line, file=sys.stderr, flush=True),
    )
    print(json.dumps(runner.run().to_dict()), flush=True)


if __name__ == "__main__":
    main()
