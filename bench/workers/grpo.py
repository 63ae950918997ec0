"""What both GRPO workers of ``bench/grpo_speed.py`` share: the step's sizes and settings, the
verifier rule (``models/alignment/verifier.py`` loaded by path: the TRL venv cannot import the
project) and the bookkeeping of timed events and ``model.generate`` calls. Standard library only
at module level."""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from peers import load_by_path  # noqa: E402

GROUP = 8  # completions per prompt (our group_size, TRL's num_generations)
PROMPTS_PER_STEP = 8
COMPLETIONS = GROUP * PROMPTS_PER_STEP  # per optimiser step
MAX_NEW_TOKENS = 8
BETA = 0.04
EPSILON = 0.2
LEARNING_RATE = 1e-4
DISCARDED = 2  # steps run untimed at the start of every request, on both sides
PHASES = ("generation", "update", "reference", "reward", "other")
# Spans timed in the workers: phase -> (start event, end event).
SPANS = {
    "generation": ("g0", "g1"),
    "update": ("u0", "o1"),
    "reference": ("r0", "r1"),
    "reward": ("w0", "w1"),
    "generate()": ("m0", "m1"),
}
OURS_TIMING = {
    "generation": "timing/generation_s",
    "update": "timing/update_s",
    "reference": "timing/reference_s",
    "reward": "timing/reward_s",
}


verify = load_by_path("models/alignment/verifier.py").verify


def instrument_generate(model, events: list, calls: list, eos_id: int) -> None:
    """Wrap ``model.generate`` (an instance attribute shadows the method): its time (events
    m0/m1) and, after it, the unpadded prompt rows it was given, the completions' lengths (up to
    and with the first EOS) and the torch thread count (``calls``). The bookkeeping is outside
    the m0/m1 span and takes well under a millisecond a call."""
    import torch

    original = model.generate

    def generate(*args, **kwargs):
        input_ids = kwargs.get("input_ids", args[0] if args else None)
        mask = kwargs.get("attention_mask")
        events.append(("m0", time.perf_counter()))
        out = original(*args, **kwargs)
        events.append(("m1", time.perf_counter()))
        sequences = out if isinstance(out, torch.Tensor) else out.sequences
        if mask is None:
            rows = input_ids.tolist()
        else:
            rows = [ids[m.bool()].tolist() for ids, m in zip(input_ids, mask, strict=True)]
        new = [
            row[: row.index(eos_id) + 1] if eos_id in row else row
            for row in sequences[:, input_ids.shape[1] :].tolist()
        ]
        calls.append(
            {"t": events[-1][1], "rows": rows, "new": new, "threads": torch.get_num_threads()}
        )
        return out

    model.generate = generate


def step_window(events: list, end: str, steps: int) -> tuple[float, float, float]:
    """(seconds of steps DISCARDED+1..DISCARDED+steps, window start, window end); a step ends
    at each ``end`` event."""
    ends = [t for name, t in events if name == end]
    if len(ends) < DISCARDED + steps:
        raise RuntimeError(f"{len(ends)} step ends recorded, {DISCARDED + steps} expected")
    start, stop = ends[DISCARDED - 1], ends[DISCARDED - 1 + steps]
    return stop - start, start, stop


def span_seconds(events: list, start: float, stop: float) -> dict[str, float]:
    """Seconds inside each of SPANS between ``start`` and ``stop``."""
    totals = dict.fromkeys(SPANS, 0.0)
    opened: dict[str, float] = {}
    for name, t in events:
        if t <= start or t > stop:
            continue
        for phase, (a, b) in SPANS.items():
            if name == a and phase not in opened:
                opened[phase] = t
            elif name == b and phase in opened:
                totals[phase] += t - opened.pop(phase)
    return totals


def event_counts(events: list) -> dict[str, int]:
    """How many of each event the request recorded (a diagnostic in the timing line)."""
    counts: dict[str, int] = {}
    for name, _ in events:
        counts[name] = counts.get(name, 0) + 1
    return counts


def generation_check(calls: list, events: list, end: str, data: dict, steps: int, decode) -> dict:
    """What ``model.generate`` received and made in each step of the request (steps 1..steps +
    2), after the request: steps whose prompt ids differ from data.json's for that step,
    completions per step, and over the timed steps the completions' mean length, the mean
    verifier reward of their decoded text (``decode``) and the fraction of prompt groups whose
    rewards are all equal (zero advantages)."""
    ends = [t for name, t in events if name == end]
    per_step: dict[int, list] = {}
    for call in calls:
        step = 1 + sum(t < call["t"] for t in ends)
        per_step.setdefault(step, []).append(call)
    prompts, order = data["prompts"], data["order"]
    answers = {tuple(p["prompt_ids"]): p["answer"] for p in prompts}
    different, completions, lengths, rewards, flat_groups, groups = 0, [], [], [], 0, 0
    for step in range(1, steps + DISCARDED + 1):
        made = per_step.get(step, [])
        seen = [row for call in made for row in call["rows"]]
        collapsed = [row for k, row in enumerate(seen) if k == 0 or row != seen[k - 1]]
        expect = [
            prompts[i]["prompt_ids"]
            for i in order[(step - 1) * PROMPTS_PER_STEP : step * PROMPTS_PER_STEP]
        ]
        different += collapsed != expect
        # each completion with its prompt row (num_return_sequences k: row j // k)
        pairs = [
            (call["rows"][j // max(1, len(call["new"]) // len(call["rows"]))], new)
            for call in made
            for j, new in enumerate(call["new"])
        ]
        completions.append(len(pairs))
        if step <= DISCARDED:
            continue
        by_group: list[list[float]] = []
        for k, (row, new) in enumerate(pairs):
            reward = float(verify(answers.get(tuple(row), ""), decode(new)))
            if k == 0 or row != pairs[k - 1][0]:
                by_group.append([])
            by_group[-1].append(reward)
            rewards.append(reward)
            lengths.append(len(new))
        groups += len(by_group)
        flat_groups += sum(len(set(g)) == 1 for g in by_group)
    return {
        "calls": len(calls),
        "steps_different": different,
        "steps_checked": steps + DISCARDED,
        "completions": sorted(set(completions)),
        "mean_length": statistics.fmean(lengths) if lengths else None,
        "mean_reward": statistics.fmean(rewards) if rewards else None,
        "flat_groups": flat_groups,
        "groups": groups,
        "threads": sorted({c["threads"] for c in calls}),
    }
