"""Write the run report (``runs/<run_id>.html``) from a run record and the published artifacts."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from evals.records import MetricRecord, read_records
from evals.report.run_report import StageView, render_run_report
from pipeline.artifacts import ArtifactStore

DOCUMENTS = ("report.md", "decision.json", "selection.json", "monitor.json", "metrics.json")
RECORDS = "metrics.json"


def _headline_records(artifact: Path) -> list[MetricRecord]:
    """The artifact's metric records, component and per-action breakdowns left out."""
    path = artifact / RECORDS
    if not path.is_file():
        return []
    return [r for r in read_records(path) if "/" not in r.name]


def stage_view(result: dict[str, Any], page_dir: Path) -> StageView:
    """What the report shows of one stage of a run record."""
    artifact = Path(result["path"])
    published = (artifact / "manifest.json").is_file()
    href = os.path.relpath(artifact, page_dir)
    documents = [
        (name, f"{href}/{name}") for name in DOCUMENTS if published and (artifact / name).is_file()
    ]
    plots = [
        (png.relative_to(artifact).as_posix(), png.read_bytes())
        for png in sorted(artifact.rglob("*.png"))
        if published
    ]
    return StageView(
        name=result["name"],
        status=result["status"],
        fingerprint=result["fingerprint"],
        duration_s=float(result.get("duration_s", 0.0)),
        href=href,
        error=result.get("error"),
        documents=documents,
        records=_headline_records(artifact) if published else [],
        plots=plots,
        notes=result.get("runtime") or {},
    )


def write_run_report(store: ArtifactStore, run_id: str) -> Path:
    """Render ``runs/<run_id>.json`` and its stages' artifacts into ``runs/<run_id>.html``."""
    record_path = store.runs_dir / f"{run_id}.json"
    if not record_path.is_file():
        raise FileNotFoundError(f"no run record {record_path}")
    record = json.loads(record_path.read_text(encoding="utf-8"))
    stages = [stage_view(result, store.runs_dir) for result in record["stages"]]
    decisions, gate_href = {}, ""
    gate = next((s for s in record["stages"] if s["name"] == "gate"), None)
    if gate is not None and (Path(gate["path"]) / "decision.json").is_file():
        decisions = json.loads((Path(gate["path"]) / "decision.json").read_text())["candidates"]
        gate_href = os.path.relpath(gate["path"], store.runs_dir)
    page = store.runs_dir / f"{run_id}.html"
    tmp = page.with_name(f".{page.name}.{os.getpid()}.tmp")
    tmp.write_text(render_run_report(record, stages, decisions, gate_href), encoding="utf-8")
    os.replace(tmp, page)
    return page
