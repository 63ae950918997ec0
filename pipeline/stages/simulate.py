"""Stage ``simulate``: write simulated coding-assistant logs with their ground truth."""

from __future__ import annotations

from pipeline.runner import Stage, StageContext
from pipeline.simulate.generate import simulate_logs

LOG_DIR = "logs"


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


STAGE = Stage(
    name="simulate",
    section=("simulate", "reward"),
    inputs=(),
    fn=run,
    description="Simulated coding-assistant logs (MCAP/JSONL/Parquet) with hidden ground truth.",
)
