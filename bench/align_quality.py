"""Quality of the language-model side on simulator data, against the simulator's hidden truth.

Runs the pipeline's LM stages (build_lm → train_sft → train_reward / train_dpo → eval_lm) with
the default sizes on the default simulated world (or reads an existing store, e.g. the demo's)
and prints, with ``TARGET MISSED`` where missed:

- the reward model's test accuracy next to the Bayes-optimal accuracy of the same pairs
  (target: within 3 points), its calibration, and whether it rewards length (target: reward
  not positively correlated with completion length; the simulator makes the longest
  completion the worst);
- DPO's win rate against the SFT reference under the hidden preference model (target ≥ 60%),
  with its KL from the reference, pass rates and true utilities.

    .venv/bin/python bench/align_quality.py                 # fresh run in a temp store
    .venv/bin/python bench/align_quality.py --root demo-out # read the demo's artifacts
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("RLPIPE_ANON_KEY", "rlpipe-bench-key")

LM_TARGETS = ["build_lm", "train_sft", "train_reward", "train_dpo", "eval_lm"]
READ = ["simulate", "ingest", *LM_TARGETS]


def run_stages(root: Path, threads: int, seed: int, config: Path | None) -> dict[str, Path]:
    from pipeline.cli.common import runner_for
    from pipeline.config import load_config

    overrides = {"run.root": str(root), "run.seed": seed, "align.eval.threads": threads}
    overrides.update({f"align.{k}.loop.threads": threads for k in ("sft", "reward", "dpo")})
    cfg = load_config(config, overrides)
    record = runner_for(cfg, None).run(LM_TARGETS)
    if not record.ok:
        failed = next(s for s in record.stages if s.status == "failed")
        raise SystemExit(f"stage {failed.name} failed: {failed.error}")
    for s in record.stages:
        print(f"  {s.name:<13} {s.status:<9} {s.duration_s:7.1f} s")
    return {s.name: Path(s.path) for s in record.stages}


def latest(root: Path) -> dict[str, Path]:
    """The newest artifact of each LM stage in an existing store."""
    out = {}
    for stage in READ:
        dirs = sorted((root / stage).glob("*/manifest.json"), key=lambda p: p.stat().st_mtime)
        if not dirs:
            raise SystemExit(f"{root}: no {stage} artifact")
        out[stage] = dirs[-1].parent
    return out


def records(path: Path) -> dict[str, dict]:
    return {r["name"]: r for r in json.loads((path / "metrics.json").read_text()) if not r["slice"]}


def accuracy_by_kind(paths: dict[str, Path]) -> dict[str, tuple[float, float, int]]:
    """The reward model's and the Bayes rule's test accuracy on pairs that style alone
    separates (the two completions differ in grade family or length class) versus pairs that
    need the answer itself checked (one correct and one near miss/wrong, both short)."""
    import numpy as np
    from datasets import load_from_disk

    from models.alignment.data import SkipReport, encode_pairs
    from models.alignment.factory import context_length, load_reward_model, load_tokenizer
    from models.alignment.trainers import score_examples
    from pipeline.simulate.generate import load_simulation_manifest, text_world_from_manifest
    from pipeline.simulate.text import grade
    from pipeline.stages.align import quiet_transformers

    quiet_transformers()
    truth = text_world_from_manifest(load_simulation_manifest(paths["simulate"] / "logs"))
    test = load_from_disk(str(paths["ingest"] / "preferences"))["test"].to_dict()
    tokenizer, model = (
        load_tokenizer(paths["train_reward"]),
        load_reward_model(paths["train_reward"]),
    )
    args = (test["prompt"], test["chosen"], test["rejected"], test["pair_id"])
    pairs, kept = encode_pairs(tokenizer, *args, context_length(model), SkipReport())
    scores = score_examples(model, [s for p in pairs for s in (p.chosen, p.rejected)], 0).numpy()
    rm_correct = scores[0::2] > scores[1::2]
    groups: dict[str, list[tuple[bool, bool]]] = {}
    for k, i in enumerate(kept):
        answer = truth.prompt_by_id(test["prompt_id"][i])["answer"]
        c, r = test["chosen"][i], test["rejected"][i]
        grades = {grade(answer, c), grade(answer, r)}
        short = max(len(c.split()), len(r.split())) <= 2
        kind = (
            "needs the answer checked"
            if short
            and "correct" in grades
            and grades
            & {
                "near_miss",
                "wrong",
            }
            else "separable by style"
        )
        q = truth.preference_probability(test["prompt_id"][i], c, r)
        groups.setdefault(kind, []).append((bool(rm_correct[k]), q > 0.5))
    return {
        kind: (float(np.mean([a for a, _ in v])), float(np.mean([b for _, b in v])), len(v))
        for kind, v in groups.items()
    }


def check(ok: bool) -> str:
    return "ok" if ok else "TARGET MISSED"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, help="read this artifact store instead of running")
    parser.add_argument("--threads", type=int, default=2, help="torch threads of the LM stages")
    parser.add_argument("--seed", type=int, default=0, help="run seed")
    parser.add_argument("--config", type=Path, help="pipeline TOML (e.g. [align.build.model])")
    args = parser.parse_args()
    start = time.perf_counter()
    if args.root is None:
        root = Path(tempfile.mkdtemp(prefix="rlpipe-align-quality-"))
        print(f"running the LM stages with default sizes in {root}")
        paths = run_stages(root, args.threads, args.seed, args.config)
    else:
        paths = latest(args.root)
    rm = records(paths["train_reward"])
    accuracy, bayes = rm["pairwise_accuracy"]["value"], rm["bayes_optimal_accuracy"]["value"]
    gap = bayes - accuracy
    rho = rm["reward_length_spearman"]["value"]
    print(f"\nreward model ({rm['pairwise_accuracy']['n']} test pairs)")
    print(f"  accuracy {accuracy:.3f}   Bayes-optimal {bayes:.3f}   gap {100 * gap:.1f} points")
    print(f"    target: within 3 points of Bayes-optimal .......... {check(gap <= 0.03)}")
    print(f"  BT loss {rm['bt_loss']['value']:.3f}   ECE {rm['calibration_ece']['value']:.3f}")
    for kind, (ours, bayes_rule, n) in accuracy_by_kind(paths).items():
        print(
            f"    {kind:<26} {n:4d} pairs: RM {ours:.3f}, Bayes rule on the labels {bayes_rule:.3f}"
        )
    print(f"  reward vs completion length: Spearman {rho:+.3f}")
    print(f"    target: not rewarding length (Spearman <= 0) ..... {check(rho <= 0)}")
    manifest = json.loads((paths["eval_lm"] / "manifest.json").read_text())
    policies = manifest["policies"]
    print(f"\npolicies on {manifest['prompts']} held-out prompts")
    for name, m in policies.items():
        print(
            f"  {name:<4} pass rate {m['pass_rate']:.3f}  true utility {m['true_utility']:+.3f}  "
            f"win vs sft {m['win_rate_vs_reference']:.3f}  KL {m['kl_to_reference']:.2f} nats "
            f"({m['kl_per_token']:.3f}/token)  {m['completion_tokens']:.1f} tokens"
        )
    win = policies["dpo"]["win_rate_vs_reference"]
    print(f"    target: DPO wins >= 60% against SFT .............. {check(win >= 0.6)}")
    print(f"\n{time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
