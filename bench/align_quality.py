"""Quality of the language-model side on simulator data, against the simulator's hidden truth.

Runs the pipeline's LM stages (build_lm → pretrain → train_sft → train_reward / train_dpo →
eval_lm) with the default sizes on the default simulated world (or reads an existing store, e.g.
the demo's) and prints, with ``TARGET MISSED`` where missed:

- the pretrained base on held-out validation prompts: pass@1 at temperature 1 (target 20–60%:
  able to do part of the task, with room left) and pass@8 (target ≥ 1.5 × pass@1: room for RL
  to turn pass@k into pass@1), its held-out corpus NLL and its training throughput;
- the reward model's test accuracy next to the Bayes-optimal accuracy of the same pairs
  (target: within 3 points), its calibration, and whether it rewards length (target: reward
  not positively correlated with completion length; the simulator makes the longest
  completion the worst);
- DPO's win rate against the SFT reference under the hidden preference model (target ≥ 60%),
  with its KL from the reference, pass rates and true utilities;
- GRPO with the verifier reward: the held-out pass rate against SFT's (target: ≥ 15 points
  more, within 15 minutes of CPU time);
- PPO with the reward model: the hidden true utility against SFT's with the KL from the
  reference within the LM gate's KL budget, and the monitor's table (RM score and true utility
  against KL at every evaluation step) with the step where the reward model stops tracking the
  truth; the curves are the ``overoptimisation.png`` files of the two artifacts.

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

LM_TARGETS = [
    "build_lm", "pretrain", "train_sft", "train_reward", "train_dpo", "train_ppo", "train_grpo",
    "eval_lm",
]  # fmt: skip
BASE_PASS_RANGE = (0.20, 0.60)
BASE_PASS_AT_K_RATIO = 1.5
KL_BUDGET = 20.0  # nats per completion: the guardrail of pipeline/gates/lm.toml
MIN_PASS_GAIN = 0.15
CPU_BUDGET_S = 15 * 60
READ = ["simulate", "ingest", *LM_TARGETS]


def run_stages(root: Path, threads: int, seed: int, config: Path | None) -> dict[str, Path]:
    from pipeline.cli.common import runner_for
    from pipeline.config import load_config

    overrides = {"run.root": str(root), "run.seed": seed, "align.eval.threads": threads}
    kinds = ("pretrain", "sft", "reward", "dpo", "ppo", "grpo")
    overrides.update({f"align.{k}.loop.threads": threads for k in kinds})
    cfg = load_config(config, overrides)
    record = runner_for(cfg, None).run(LM_TARGETS)
    if not record.ok:
        failed = next(s for s in record.stages if s.status == "failed")
        raise SystemExit(f"stage {failed.name} failed: {failed.error}")
    for s in record.stages:
        print(f"  {s.name:<13} {s.status:<9} {s.duration_s:7.1f} s")
        DURATIONS[s.name] = s.duration_s
        if s.name == "pretrain":
            RUNTIME.update(s.runtime or {})
    return {s.name: Path(s.path) for s in record.stages}


DURATIONS: dict[str, float] = {}
RUNTIME: dict[str, float] = {}  # the pretrain stage's run-record runtime (tokens/s, MFU)


def latest(root: Path) -> dict[str, Path]:
    """The newest artifact of each LM stage in an existing store."""
    out = {}
    for stage in READ:
        dirs = sorted((root / stage).glob("*/manifest.json"), key=lambda p: p.stat().st_mtime)
        if not dirs:
            raise SystemExit(f"{root}: no {stage} artifact")
        out[stage] = dirs[-1].parent
    for record in sorted((root / "runs").glob("*.json")):
        for s in json.loads(record.read_text()).get("stages", []):
            if s["name"] == "pretrain" and s["fingerprint"] == out["pretrain"].name:
                RUNTIME.update(s.get("runtime") or {})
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


def rl_report(paths: dict[str, Path], policies: dict[str, dict], threads: int) -> None:
    """GRPO's pass-rate gain and PPO's true-utility gain over SFT, and each monitor table."""
    sft = policies["sft"]
    if "grpo" in policies:
        gain = policies["grpo"]["pass_rate"] - sft["pass_rate"]
        print(f"\nGRPO: held-out pass rate {sft['pass_rate']:.3f} (SFT) -> "
              f"{policies['grpo']['pass_rate']:.3f}, {100 * gain:+.1f} points")  # fmt: skip
        print(f"    target: >= +{100 * MIN_PASS_GAIN:.0f} points ......................... "
              f"{check(gain >= MIN_PASS_GAIN)}")  # fmt: skip
        if "train_grpo" in DURATIONS:
            cpu = DURATIONS["train_grpo"] * threads
            wall = DURATIONS["train_grpo"]
            verdict = check(cpu <= CPU_BUDGET_S)
            print(f"    train_grpo {wall:.0f} s wall x {threads} threads = {cpu:.0f} CPU-s "
                  f"(budget {CPU_BUDGET_S}) .... {verdict}")  # fmt: skip
        monitor_table(paths["train_grpo"])
    if "ppo" in policies:
        ppo = policies["ppo"]
        gain = ppo["true_utility"] - sft["true_utility"]
        kl = ppo["kl_to_reference"]
        print(f"\nPPO: held-out true utility {sft['true_utility']:+.3f} (SFT) -> "
              f"{ppo['true_utility']:+.3f} ({gain:+.3f}), KL {kl:.2f} nats")  # fmt: skip
        ok = gain > 0 and ppo["kl_to_reference"] <= KL_BUDGET
        print(f"    target: true utility up, KL <= {KL_BUDGET:.0f} nats .......... {check(ok)}")
        monitor_table(paths["train_ppo"])


def monitor_table(artifact: Path) -> None:
    """The monitor's rows, and the first evaluation after which the RM score rose while the
    true utility fell (the reward model no longer tracking the truth), if any."""
    rows = json.loads((artifact / "monitor.json").read_text())
    keys = [k for k in ("kl", "reward_model_score", "true_utility", "pass_rate") if k in rows[0]]
    print("    " + "  ".join(f"{k:>18}" for k in ["step", *keys]))
    for r in rows:
        print("    " + "  ".join(f"{r[k]:18.3f}" for k in ["step", *keys]))
    split = next(
        (
            b["step"]
            for a, b in zip(rows, rows[1:], strict=False)
            if b.get("reward_model_score", 0) > a.get("reward_model_score", 0)
            and b.get("true_utility", 0) < a.get("true_utility", 0)
        ),
        None,
    )
    where = f"from step {split:.0f}" if split is not None else "not within this run"
    print(f"    reward model stops tracking the truth: {where}")
    print(f"    curve: {artifact / 'overoptimisation.png'}")


def base_report(artifact: Path) -> None:
    """The pretrained base's pass@1 and pass@8 on validation prompts and its throughput."""
    base = records(artifact)
    manifest = json.loads((artifact / "manifest.json").read_text())
    corpus = manifest["corpus"]
    p1, p8 = base["pass_at_1"]["value"], base["pass_at_8"]["value"]
    low, high = BASE_PASS_RANGE
    print(f"\npretrained base ({corpus['documents']} corpus documents, "
          f"{corpus['train_tokens']} train tokens, {manifest['epochs']:.2f} epochs)")  # fmt: skip
    if manifest.get("committed_base"):
        print(f"  started from the committed base {manifest['committed_base']}: the training "
              "figures are the run that made it")  # fmt: skip
    print(f"  held-out corpus NLL {base['heldout_nll']['value']:.3f} nats/token   "
          f"{RUNTIME.get('tokens_per_second', float('nan')):.0f} tokens/s   "
          f"MFU {RUNTIME.get('mfu', float('nan')):.3f}")  # fmt: skip
    print(f"  pass@1 {p1:.3f}   pass@8 {p8:.3f}   on {base['pass_at_1']['n']} validation prompts")
    print(f"    target: pass@1 in [{low:.2f}, {high:.2f}] ..................... "
          f"{check(low <= p1 <= high)}")  # fmt: skip
    print(f"    target: pass@8 >= {BASE_PASS_AT_K_RATIO} x pass@1 ................. "
          f"{check(p8 >= BASE_PASS_AT_K_RATIO * p1 and p1 > 0)}")  # fmt: skip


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
    base_report(paths["pretrain"])
    rm = records(paths["train_reward"])
    accuracy, bayes = rm["pairwise_accuracy"]["value"], rm["bayes_optimal_accuracy"]["value"]
    gap = bayes - accuracy
    rho = rm["reward_length_spearman"]["value"]
    print(f"\nreward model ({rm['pairwise_accuracy']['n']} test pairs)")
    print(f"  accuracy {accuracy:.3f}   Bayes-optimal {bayes:.3f}   gap {100 * gap:.1f} points")
    print(f"    target: within 3 points of Bayes-optimal .......... {check(gap <= 0.03)}")
    print(
        f"  BT loss {rm['bt_loss']['value']:.3f} (gauged {rm['bt_loss_gauged']['value']:.3f})   "
        f"ECE {rm['calibration_ece']['value']:.3f} "
        f"(gauged {rm['calibration_ece_gauged']['value']:.3f})"
    )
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
    rl_report(paths, policies, args.threads)
    print(f"\n{time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
