"""Constrained CQL on the simulator: the exact trade between the value and its guardrails.

Simulates and ingests logs like the demo's (``--sessions``, default 2,000; cached in
``--cache``), trains discrete CQL with the pipeline's defaults for ``--steps`` (default 2,000,
the demo's) on the train split, per seed, without constraints and with
``[offline.cql].constraints`` at the logs' own mean per session (``"logged"``) on tool errors,
and on tool errors and reverts; then values every policy exactly by the simulator's backward
induction: its discounted value and the expected discounted reward components per session,
beside the latest logged checkpoint (what the gate compares against). All policies are the last
step's (a constrained run publishes its last step). Mean ± std over seeds.

    .venv/bin/python bench/constrained.py [--seeds 3] [--steps 2000] [--sessions 2000]

Target (issue 31): with a constraint, the constrained components' exact values at or below
their limits (within 10%), and the value the constraint costs printed beside them. Always
exits 0; a missed target prints ``TARGET MISSED: ...``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SETTINGS: dict[str, dict[str, Any]] = {
    "unconstrained": {},
    "tool_error ≤ logged": {"tool_error": "logged"},
    "tool_error, reverted ≤ logged": {"tool_error": "logged", "reverted": "logged"},
}
SHOWN = ("tool_error", "reverted", "accepted")
TOLERANCE = 0.10


def cell(runs: list[dict[str, float]], key: str) -> str:
    values = np.array([r[key] for r in runs])
    return f"{values.mean():+.4f} ± {values.std():.4f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--sessions", type=int, default=2000)
    parser.add_argument("--cache", default="/tmp/rlpipe-bench-constrained")
    args = parser.parse_args()
    os.environ.setdefault("RLPIPE_ANON_KEY", "bench-constrained")
    import torch
    from offline_quality import simulator_dataset

    from models.offline.config import LoopConfig
    from models.offline.train import constraint_inputs, fit
    from pipeline.config import PipelineConfig
    from pipeline.reward import reward_from_components
    from pipeline.simulate.generate import world_from_manifest

    torch.set_num_threads(1)
    data, sim, _ = simulator_dataset(Path(args.cache), args.sessions)
    world = world_from_manifest(sim)
    current = world.checkpoints[-1]
    base = PipelineConfig().offline.cql
    rows: dict[str, list[dict[str, float]]] = {name: [] for name in SETTINGS}
    limits: dict[str, float] = {}
    for name, constraints in SETTINGS.items():
        config = base.model_copy(update={"constraints": constraints})
        found = constraint_inputs(data, config)
        if found is not None:
            limits.update(zip(found.names, (found.limits * found.scale).tolist(), strict=True))
        for seed in range(args.seeds):
            start = time.perf_counter()
            loop = LoopConfig(steps=args.steps, seed=seed, selection="last")
            policy = fit("cql", data, config, loop).policy
            parts = world.true_component_values([policy])[0]
            value = float(reward_from_components(world.reward_spec, parts))
            rows[name].append({"value": value, **parts, "seconds": time.perf_counter() - start})
            print(
                f"{name} seed {seed}: value {value:+.3f}, "
                + ", ".join(f"{k} {parts[k]:.4f}" for k in SHOWN)
                + f" ({rows[name][-1]['seconds']:.0f} s)",
                flush=True,
            )
    reference = world.true_component_values([current])[0]
    ref_value = float(reward_from_components(world.reward_spec, reference))
    print(
        f"\nexact truth per session (discount {world.config.gamma}), {args.steps} CQL steps, "
        f"{args.seeds} seeds, {args.sessions} logged sessions"
    )
    print(f"{'policy':<32}{'value':>18}" + "".join(f"{k:>20}" for k in SHOWN))
    print(
        f"{current.name + ' (current)':<32}{ref_value:>+18.3f}"
        + "".join(f"{reference[k]:>20.4f}" for k in SHOWN)
    )
    print(
        f"{'limit (logs mean)':<32}{'':>18}"
        + "".join(f"{limits[k]:>20.4f}" if k in limits else f"{'':>20}" for k in SHOWN)
    )
    missed = []
    for name, runs in rows.items():
        print(
            f"{name:<32}{cell(runs, 'value'):>18}" + "".join(f"{cell(runs, k):>20}" for k in SHOWN)
        )
        for k in SETTINGS[name]:
            mean = float(np.mean([r[k] for r in runs]))
            if mean > limits[k] * (1 + TOLERANCE):
                missed.append(f"{name}: {k} {mean:.4f} > limit {limits[k]:.4f} + 10%")
    from peers import print_targets

    print_targets(missed)


if __name__ == "__main__":
    main()
