"""Stage ``simulate``: write simulated coding-assistant logs with their ground truth."""

from __future__ import annotations

from pathlib import Path

from pipeline.artifacts import file_sha256
from pipeline.config import ConfigError
from pipeline.runner import Stage, StageContext
from pipeline.simulate.corpus import write_corpus
from pipeline.simulate.generate import simulate_logs
from pipeline.simulate.text import generate_text_world

LOG_DIR = "logs"
CORPUS_FILE = "corpus/corpus.jsonl"


def run(ctx: StageContext) -> None:
    """Write ``logs/`` (log files + simulation.json) and summarise it in the manifest."""
    sim = simulate_logs(ctx.out / LOG_DIR, ctx.config["simulate"], ctx.config["reward"])
    ctx.manifest.update(
        {
            "log_dir": LOG_DIR,
            "counts": sim["counts"],
            "fault_counts": sim["fault_counts"],
            "reward_spec": sim["reward_spec"],
            "truth": sim["truth"],
        }
    )


def deployed_digests(section: dict) -> dict[str, str]:
    """Checksums of the deployed policy's files (rlpipe loop's round > 0): a new deployment is
    new logs, whatever its directory is called."""
    deployed = section["simulate"].deployed
    if deployed is None:
        return {}
    path = Path(deployed)
    if not (path / "config.json").is_file():
        raise ConfigError(f"[simulate].deployed: {path} is not a policy checkpoint directory")
    return {f"deployed/{f.name}": file_sha256(f) for f in sorted(path.iterdir()) if f.is_file()}


STAGE = Stage(
    name="simulate",
    section=("simulate", "reward"),
    inputs=(),
    fn=run,
    description="Simulated coding-assistant logs (MCAP/JSONL/Parquet) with hidden ground truth.",
    external_inputs=deployed_digests,
)


def run_corpus(ctx: StageContext) -> None:
    """Write ``corpus/corpus.jsonl``: the pretraining corpus of the simulated text world."""
    config = ctx.config
    world = generate_text_world(config.seed, config.prompts, config.pairs, config.annotators)
    corpus = write_corpus(ctx.out / CORPUS_FILE, config.seed, config.corpus_documents, world)
    ctx.manifest["corpus"] = {**corpus, "file": CORPUS_FILE}


CORPUS_STAGE = Stage(
    name="simulate_corpus",
    section="simulate",
    inputs=("simulate",),
    fn=run_corpus,
    description="Pretraining corpus of the simulated task families (none of the logged prompts).",
)
