"""The production loop on the simulator (the seed's §18.3): serve → collect → train → gate →
redeploy, round after round.

Round k is ordinary stage artifacts: ``simulate`` with ``[simulate].round = k`` logs sessions
served by the deployed checkpoint (the policy directory the last SHIP published, its files in
the fingerprint) with the configured exploration share, then ``ingest``, the ``train_*``
stages, ``ope`` and ``gate`` as in ``rlpipe run``. The gate's SHIP with the surest gain
(:func:`evals.gates.deploy.choose_deployment`) serves round k + 1. Every round is a pure
function of the config and the rounds before it, so a loop that is run again, or resumed after
a kill, finds its earlier rounds' artifacts and recomputes nothing. Beside each decision the
loop records the simulator's exact truth (served values and reward components), so a false
ship is visible.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from evals.gates.deploy import choose_deployment
from pipeline.artifacts import canonical_json, exclusive_lock
from pipeline.config import ConfigError, PipelineConfig
from pipeline.runner import StageFailed

LOOP_DIR = "loop"
ROUNDS_FILE = "rounds.json"
REPORT_FILE = "report.html"


@dataclass(frozen=True)
class Deployment:
    """The checkpoint serving a round: its logged name, its policy directory (None: the
    simulator's built-in logging checkpoints of round 0) and the round it first served."""

    name: str
    path: str | None
    since_round: int


def loop_id(config: PipelineConfig) -> str:
    """A short hash of everything that decides the loop's rounds (every section but [run] and
    the number of rounds, which only says how far to go), so loops of different configs on one
    root keep apart and a loop run for more rounds goes on in the same directory."""
    import hashlib

    body = config.model_dump(mode="json", exclude={"run": True, "loop": {"rounds"}})
    return hashlib.sha256(canonical_json(body)).hexdigest()[:16]


def round_config(config: PipelineConfig, k: int, deployed: Deployment) -> PipelineConfig:
    """The pipeline config of round ``k``: the simulator's round and deployment set, the
    language-model stages off (the loop ships the offline policy)."""
    simulate = config.simulate.model_copy(
        update={"round": k, "deployed": deployed.path, "deployed_name": deployed.name}
    )
    align = config.align.model_copy(update={"enabled": False})
    return config.model_copy(update={"simulate": simulate, "align": align})


def round_stages(config: PipelineConfig) -> list[str]:
    from pipeline.stages.offline import stage_name

    return ["simulate", "ingest", *(stage_name(a) for a in config.offline.algos), "ope", "gate"]


def round_truth(
    sim: Mapping[str, Any], deployed: str, candidates: Mapping[str, Path]
) -> dict[str, dict[str, Any]]:
    """Exact truth of the round's deployed checkpoint (as it served) and of each candidate, as
    the policy the gate judged and as it would be served (with the round's exploration):
    discounted value and expected discounted reward components per session."""
    from models.offline.policy import OfflinePolicy
    from pipeline.reward import reward_from_components
    from pipeline.simulate.deployment import ExploringPolicy
    from pipeline.simulate.generate import world_from_manifest

    world = world_from_manifest(sim)
    epsilon = world.config.exploration
    served = next(c for c in world.checkpoints if c.name == deployed)
    raw = {n: _LastCall(OfflinePolicy.from_pretrained(p)) for n, p in candidates.items()}
    policies = [served, *raw.values(), *(ExploringPolicy(n, p, epsilon) for n, p in raw.items())]
    parts = world.true_component_values(policies)
    value = [float(reward_from_components(world.reward_spec, p)) for p in parts]
    n = len(raw)
    truth = {deployed: {"value_served": value[0], "components": parts[0]}}
    for i, name in enumerate(raw):
        truth[name] = {
            "value": value[1 + i],
            "components": parts[1 + i],
            "value_served": value[1 + n + i],
            "components_served": parts[1 + n + i],
        }
    return truth


def steps_by_checkpoint(counts: Sequence[Mapping[str, Any]]) -> dict[str, int]:
    """Logged steps per checkpoint over the simulation counts of several rounds."""
    steps: dict[str, int] = {}
    for c in counts:
        for name, v in c["by_checkpoint"].items():
            steps[name] = steps.get(name, 0) + v["steps"]
    return dict(sorted(steps.items()))


class _LastCall:
    """A policy that answers a repeated call on the same observation array from memory: the
    backward induction asks each candidate twice per step (as judged and as served)."""

    def __init__(self, policy: Any) -> None:
        self.policy, self._obs, self._probs = policy, None, None

    def action_probs(self, obs: Any) -> Any:
        if obs is not self._obs:
            self._obs, self._probs = obs, self.policy.action_probs(obs)
        return self._probs


def staleness(steps: Mapping[str, int], deployed: str) -> float:
    """Share of the logged steps a round learns from that a checkpoint other than the deployed
    one took (earlier deployments, round 0's history)."""
    total = sum(steps.values())
    return 1.0 - steps.get(deployed, 0) / total if total else 0.0


def agreement(verdict: str, true_gain: float, tolerance: float) -> str:
    """How a decision reads against the truth: a SHIP that lowers the served value by more than
    ``tolerance`` is a ``false ship``, a BLOCK of a candidate better by more than it a ``missed
    gain``; an INCONCLUSIVE is ``undecided``; anything else ``agrees``."""
    if verdict == "ship" and true_gain < -tolerance:
        return "false ship"
    if verdict == "block" and true_gain > tolerance:
        return "missed gain"
    return "undecided" if verdict == "inconclusive" else "agrees"


def run_round(
    config: PipelineConfig,
    k: int,
    deployed: Deployment,
    root: str,
    earlier_logs: Sequence[str] = (),
    debug: bool = False,
    known: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Run round ``k`` (skipping what is published) and return its record. Its logs are
    ingested together with ``earlier_logs`` (the log directories of the rounds before it in
    the window), so a deployment that stays gathers evidence round after round. ``known`` is
    this round's record from an earlier run: when every stage's fingerprint is the same, its
    truth and decisions are taken from it rather than computed again."""
    from pipeline.cli.common import runner_for
    from pipeline.stages.offline import stage_name

    cfg = round_config(config, k, deployed)
    started = time.perf_counter()
    runner = runner_for(cfg, root, debug)
    served = runner.run(["simulate"])
    if not served.ok:
        raise StageFailed(served)
    log_dir = runner.store.materialise("simulate", served.stages[0].fingerprint) / "logs"
    logs = [*earlier_logs, str(log_dir)]
    stages = round_stages(cfg)
    if earlier_logs:
        cfg = cfg.model_copy(update={"ingest": cfg.ingest.model_copy(update={"sources": logs})})
        runner, stages = runner_for(cfg, root, debug), stages[1:]
    record = runner.run(stages)
    if not record.ok:
        raise StageFailed(record)
    ran = [*served.stages, *(s for s in record.stages if s.name != "simulate")]
    stages_now = {s.name: {"fingerprint": s.fingerprint, "status": s.status} for s in ran}
    if known is not None and _fingerprints(known.get("stages", {})) == _fingerprints(stages_now):
        return {**known, "stages": stages_now, "runtime_s": time.perf_counter() - started}
    paths = {s.name: runner.store.materialise(s.name, s.fingerprint) for s in ran}
    sim = json.loads((log_dir / "simulation.json").read_text())
    window = [json.loads((Path(d) / "simulation.json").read_text())["counts"] for d in logs]
    gate_dir = paths["gate"]
    summary = json.loads((gate_dir / "decision.json").read_text())
    baseline = summary["baseline"]
    current = baseline.split(":", 1)[1] if baseline.startswith("current:") else deployed.name
    decisions = {
        name: json.loads((gate_dir / entry["decision"]).read_text())
        for name, entry in summary["candidates"].items()
    }
    policies = {a: paths[stage_name(a)] for a in cfg.offline.algos if a in decisions}
    truth = round_truth(sim, current, policies)
    base_value = truth[current]["value_served"]
    candidates, tol = {}, config.loop.tolerance
    for name, entry in summary["candidates"].items():
        t = truth.get(name, {})
        judged = t["value"] - base_value if t else None
        gain = t["value_served"] - base_value if t else None
        candidates[name] = {
            "verdict": entry["verdict"],
            "reasons": entry["reasons"],
            "true_value": t.get("value"),
            "true_gain": judged,
            "true_value_served": t.get("value_served"),
            "true_gain_served": gain,
            "true_components": t.get("components"),
            "true_components_served": t.get("components_served"),
            "truth": None if gain is None else agreement(entry["verdict"], gain, tol),
            "decision": str(gate_dir / entry["decision"]),
            "scorecard": str(gate_dir / entry["scorecard"]) if entry.get("scorecard") else None,
        }
    shipped = choose_deployment({n: decisions[n] for n in policies})
    steps = steps_by_checkpoint(window)
    return {
        "round": k,
        "deployed": {
            "name": current,
            "path": deployed.path,
            "since_round": deployed.since_round,
            "true_value_served": base_value,
            "true_components": truth[current]["components"],
        },
        "logs": {
            "rounds": list(range(k + 1 - len(logs), k + 1)),
            "sessions": sum(c["episodes"]["sessions"] for c in window),
            "steps": sum(steps.values()),
            "steps_by_checkpoint": steps,
            "staleness": staleness(steps, current),
            "exploration": cfg.simulate.exploration if deployed.path else None,
            "log_dir": str(log_dir),
        },
        "optimal": sim["truth"]["optimal"],
        "candidates": candidates,
        "shipped": shipped,
        "shipped_path": str(policies[shipped]) if shipped else None,
        "stages": stages_now,
        "runtime_s": time.perf_counter() - started,
    }


def _fingerprints(stages: Mapping[str, Any]) -> dict[str, str]:
    return {name: entry["fingerprint"] for name, entry in stages.items()}


def next_deployment(record: Mapping[str, Any], deployed: Deployment) -> Deployment:
    """The checkpoint serving the round after ``record``: its SHIP, else the same one."""
    if record["shipped"] is None:
        return deployed
    k = record["round"]
    return Deployment(f"{record['shipped']}-round{k}", record["shipped_path"], k + 1)


def run_loop(
    config: PipelineConfig,
    root: str,
    rounds: int,
    *,
    debug: bool = False,
    on_round: Callable[[dict[str, Any]], None] | None = None,
) -> tuple[list[dict[str, Any]], Path]:
    """Run ``rounds`` rounds on the artifact store at ``root`` and return their records and the
    loop's directory (``<root>/loop/<id>/`` with ``rounds.json`` and ``report.html``, rewritten
    after every round). One loop of a config runs at a time on a root: a second waits."""
    from pipeline.simulate.world import CodingAssistantWorld

    if config.ingest.sources:
        raise ConfigError(
            "rlpipe loop serves sessions in the simulator; [ingest].sources must be empty "
            f"(it names {len(config.ingest.sources)} source(s))"
        )
    directory = Path(root) / LOOP_DIR / loop_id(config)
    directory.mkdir(parents=True, exist_ok=True)
    records: list[dict[str, Any]] = []
    sim = config.simulate
    if sim.deployed is None:
        latest = CodingAssistantWorld(sim, config.reward).checkpoint_names[-1]
        deployed = Deployment(latest, None, 0)
    else:
        deployed = Deployment(sim.deployed_name, sim.deployed, 0)
    lock = directory / ".lock"
    with exclusive_lock(lock, f"loop {directory} is running", "wait for it to finish"):
        known = _recorded_rounds(directory)
        history: list[str] = []
        for k in range(rounds):
            earlier = history[1 - config.loop.window :] if config.loop.window > 1 else []
            record = run_round(config, k, deployed, root, earlier, debug, known.get(k))
            history.append(record["logs"]["log_dir"])
            records.append(record)
            _publish(directory, config, records)
            if on_round is not None:
                on_round(record)
            deployed = next_deployment(record, deployed)
    return records, directory


def _recorded_rounds(directory: Path) -> dict[int, dict[str, Any]]:
    """The round records an earlier run of this loop wrote (none when unreadable)."""
    try:
        body = json.loads((directory / ROUNDS_FILE).read_text(encoding="utf-8"))
        return {int(r["round"]): r for r in body["rounds"]}
    except (OSError, ValueError, KeyError, TypeError):
        return {}


def _publish(directory: Path, config: PipelineConfig, records: list[dict[str, Any]]) -> None:
    """Write ``rounds.json`` and the HTML report atomically (a reader never sees half)."""
    from evals.report.loop import render_loop_report

    body = {"config": config.model_dump(mode="json"), "rounds": records}
    for name, text in (
        (ROUNDS_FILE, json.dumps(body, indent=2, ensure_ascii=True) + "\n"),
        (REPORT_FILE, render_loop_report(records, config.loop.tolerance)),
    ):
        tmp = directory / f".{name}.{os.getpid()}.tmp"
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, directory / name)
