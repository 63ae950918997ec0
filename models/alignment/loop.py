"""One training loop for every language-model trainer: SFT, reward model, DPO, PPO, GRPO.

``run_steps(step_fn, loop)`` calls ``step_fn(step)`` for steps 1..S: the step draws its batch,
computes its gradients and updates the weights (once, or several times in PPO and GRPO), and
returns its metrics, ``loss`` among them. The loop owns everything around it: the AdamW learning
rate of each step (linear warm-up, then cosine/linear/constant decay), the divergence check, the
mean of every metric over each ``log_every`` window in ``metrics.jsonl`` (``learning_rate`` and
the trainer's own names; ``epoch`` at the window's last step), the monitor, progress, and every
``checkpoint_every`` steps an atomic checkpoint in ``resume_dir`` of the weights, the AdamW
moments, the RNG state, the trainer's state and the weights kept at a monitor evaluation
(``KeptWeights``: the RL trainers publish them instead of the last). A step's data and
sampling seeds are pure functions of (seed, step), so a run killed at any point and started
again ends with the same weights, bit for bit, as one never interrupted. ``timing/*``
metrics are wall-clock seconds: summed into ``LoopResult.timings``, never logged, so a resumed
log has an unbroken one's bytes.

``supervised_step`` is the step of the trainers whose loss is a function of a batch of examples
(SFT, Bradley–Terry, DPO; ``train_loop``). Inside a torch.distributed process group of W
workers (Ray Train, ``run_data_parallel``) every worker draws the same indices, takes its W-th
of each micro-batch, and the gradients and metrics are averaged over the workers before
clipping, so every worker takes the update one process takes on the whole micro-batch; rank 0
alone runs the monitor, writes the log and the checkpoints. Exact (to float rounding) for losses
that are means over examples (Bradley–Terry, DPO); a token mean (SFT, RPO's NLL term) becomes
the mean of per-shard token means, as in DDP elsewhere.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from models.alignment.config import LMLoopConfig
from models.distributed import average, world
from models.errors import DivergenceError
from models.offline.runtime import keep_large_allocations, torch_threads
from models.state import (
    SNAPSHOTS_FILE,
    MetricLog,
    flatten_snapshots,
    load_state,
    optimizer_tensors,
    restore_optimizer,
    save_state,
    unflatten_snapshots,
)

RNG_FILE = "rng.safetensors"
METRICS_FILE = "metrics.jsonl"
TIMING_PREFIX = "timing/"
MONITOR_KEY = "monitor"  # the monitor's table in the trainer state
POSITIONS = ("epoch",)  # logged at the window's last step, not as a mean

StepFn = Callable[[int], dict[str, float]]
MonitorFn = Callable[[int], dict[str, float]]
LossFn = Callable[[Any], tuple[torch.Tensor, dict[str, torch.Tensor]]]
ChooseFn = Callable[[list[dict[str, float]]], int | None]  # monitor rows -> the step to keep


@dataclass
class KeptWeights:
    """A copy of ``module``'s weights at the monitor evaluation that ``choose`` names: taken
    when the newest row is the one chosen (the best so far, for a rule whose choice among old
    rows never changes as rows are added), held in memory and saved with every checkpoint so
    a resumed run keeps the same copy, bit for bit."""

    module: torch.nn.Module
    choose: ChooseFn
    step: int | None = None
    weights: dict[str, torch.Tensor] | None = None

    def observe(self, rows: list[dict[str, float]]) -> None:
        """Copy the weights now when ``choose(rows)`` is the newest row's step."""
        chosen = self.choose(rows)
        if chosen is not None and chosen == int(rows[-1]["step"]):
            self.step = chosen
            self.weights = {k: v.detach().clone() for k, v in self.module.state_dict().items()}

    def tensors(self) -> dict[str, torch.Tensor]:
        """The copy in the layout of ``SNAPSHOTS_FILE`` (empty when none is kept)."""
        return {} if self.weights is None else flatten_snapshots({self.step: self.weights})

    def restore(self, flat: dict[str, torch.Tensor]) -> None:
        """Inverse of ``tensors``."""
        for step, weights in unflatten_snapshots(flat).items():
            self.step, self.weights = step, weights


@dataclass
class LoopResult:
    steps: int
    resumed_from: int
    last_metrics: dict[str, float]
    monitor: list[dict[str, float]] = field(default_factory=list)
    state: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)  # seconds summed by phase


def learning_rate_at(step: int, config: LMLoopConfig) -> float:
    """η(s) for step s = 1..S: η·s/W during warm-up, then cosine (½(1 + cos πp)), linear
    (1 − p) or constant decay with p = (s − W − 1)/(S − W): the first step after warm-up runs
    at η and every step, the last included, moves the weights."""
    if config.warmup_steps and step <= config.warmup_steps:
        return config.learning_rate * step / config.warmup_steps
    span = max(1, config.steps - config.warmup_steps)
    progress = min(1.0, (step - config.warmup_steps - 1) / span)
    if config.schedule == "cosine":
        return config.learning_rate * 0.5 * (1.0 + math.cos(math.pi * progress))
    if config.schedule == "linear":
        return config.learning_rate * (1.0 - progress)
    return config.learning_rate


def batch_indices(step: int, n: int, batch_size: int, seed: int) -> list[int]:
    """Example indices of step s: positions [(s−1)·B, s·B) of the concatenation of one seeded
    permutation of range(n) per epoch. Pure in (step, n, B, seed), so a resume needs no state."""
    out: list[int] = []
    position = (step - 1) * batch_size
    while len(out) < batch_size:
        epoch, offset = divmod(position, n)
        order = torch.randperm(n, generator=torch.Generator().manual_seed(seed * 100_003 + epoch))
        take = min(batch_size - len(out), n - offset)
        out += order[offset : offset + take].tolist()
        position += take
    return out


def make_optimizer(params: Sequence[torch.nn.Parameter], loop: LMLoopConfig) -> torch.optim.AdamW:
    """Every LM trainer's AdamW, at the loop's learning rate and weight decay."""
    return torch.optim.AdamW(
        params, lr=loop.learning_rate, weight_decay=loop.weight_decay, foreach=False
    )


def apply_gradients(
    params: Sequence[torch.nn.Parameter], optimizer: torch.optim.Optimizer, max_norm: float
) -> float:
    """Clip the gradient norm, take one AdamW step, clear the gradients; the pre-clip norm."""
    norm = torch.nn.utils.clip_grad_norm_(params, max_norm)
    optimizer.step()
    optimizer.zero_grad(set_to_none=True)
    return float(norm)


def run_steps(
    step_fn: StepFn,
    loop: LMLoopConfig,
    *,
    name: str,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    identity: dict[str, Any],
    state: dict[str, Any] | None = None,
    monitor: MonitorFn | None = None,
    eval_every: int = 10,
    metrics_path: Path | None = None,
    resume_dir: Path | None = None,
    progress: bool = False,
    keep: KeptWeights | None = None,
) -> LoopResult:
    """Run ``step_fn`` for steps 1..``loop.steps``; see the module docstring.

    The checkpoint holds ``model``, ``optimizer``, ``state`` (the RL trainers' mutable JSON
    values, updated in place on resume, with the monitor's table under ``MONITOR_KEY``) and
    ``keep``'s copy; ``identity`` is the configuration a checkpoint must have been written
    under to be resumed. ``monitor`` runs before step 1, every ``eval_every`` steps and after
    the last (rank 0), and ``keep`` observes its rows after each."""
    keep_large_allocations()
    rank, _ = world()
    if rank:
        monitor, metrics_path, keep = None, None, None
    with torch_threads(loop.threads):
        start, window, saved = (
            load_checkpoint(resume_dir, {"model": model}, {"optimizer": optimizer}, identity, keep)
            if resume_dir
            else (0, {}, {})
        )
        if state is not None:
            state.update(saved)
        rows: list[dict[str, float]] = [] if state is None else state.setdefault(MONITOR_KEY, [])

        def evaluate(step: int) -> None:
            rows.append(monitor(step))
            if keep is not None:
                keep.observe(rows)

        if monitor is not None and start == 0:
            evaluate(0)
        log = MetricLog(metrics_path, start, resume_dir)
        last: dict[str, float] = {}
        timings: dict[str, float] = {}
        bar = tqdm(total=loop.steps, initial=start, desc=name, disable=not progress)
        for step in range(start + 1, loop.steps + 1):
            for group in optimizer.param_groups:
                group["lr"] = learning_rate_at(step, loop)
            metrics = step_fn(step)
            for key in [k for k in metrics if k.startswith(TIMING_PREFIX)]:
                timings[key] = timings.get(key, 0.0) + metrics.pop(key)
            check_divergence(name, step, metrics["loss"], loop.loss_limit)
            metrics["learning_rate"] = optimizer.param_groups[0]["lr"]
            for key, value in metrics.items():
                window.setdefault(key, []).append(value)
            if monitor is not None and (step % eval_every == 0 or step == loop.steps):
                evaluate(step)
            if step % loop.log_every == 0 or step == loop.steps:
                last = {k: sum(v) / len(v) for k, v in window.items()}
                last.update({k: metrics[k] for k in POSITIONS if k in metrics})
                window.clear()
                log.write(step, last)
                bar.set_postfix(loss=f"{last['loss']:.4g}")
            if rank == 0 and resume_dir and step % loop.checkpoint_every == 0 and step < loop.steps:
                save_checkpoint(
                    resume_dir,
                    modules={"model": model},
                    optimizers={"optimizer": optimizer},
                    step=step,
                    window=window,
                    identity=identity,
                    extra=state,
                    kept=keep,
                )
            bar.update(1)
        bar.close()
        log.finish()
    return LoopResult(
        steps=loop.steps,
        resumed_from=start,
        last_metrics=last,
        monitor=rows,
        state={} if state is None else state,
        timings=timings,
    )


# ---- the supervised step (SFT, reward model, DPO) ----------------------------------------------
@dataclass
class SupervisedRun:
    """What a supervised trainer's step works on: ``make_batch`` turns example indices into a
    micro-batch and ``loss_fn`` a micro-batch into ``(loss, metrics)``."""

    params: list[torch.nn.Parameter]
    optimizer: torch.optim.Optimizer
    n_examples: int
    make_batch: Callable[[list[int]], Any]
    loss_fn: LossFn
    loop: LMLoopConfig


def supervised_step(run: SupervisedRun, step: int) -> dict[str, float]:
    """One AdamW step on the ``batch_size`` examples of ``step`` (``batch_indices``), in
    ``grad_accum`` micro-batches of which this worker takes its share; the metrics are the
    micro-batch means averaged over the micro-batches and the workers."""
    loop = run.loop
    rank, size = world()
    micro = loop.batch_size // loop.grad_accum
    indices = batch_indices(step, run.n_examples, loop.batch_size, loop.seed)
    totals: dict[str, float] = {}
    for k in range(loop.grad_accum):
        shard = indices[k * micro : (k + 1) * micro][rank * micro // size :][: micro // size]
        loss, metrics = run.loss_fn(run.make_batch(shard))
        (loss / loop.grad_accum).backward()
        for key, value in {"loss": loss, **metrics}.items():
            totals[key] = totals.get(key, 0.0) + float(value.detach()) / loop.grad_accum
    if size > 1:
        average([p.grad for p in run.params if p.grad is not None])
        means = torch.tensor(list(totals.values()), dtype=torch.float64)
        average([means])
        totals = dict(zip(totals, means.tolist(), strict=True))
    totals["grad_norm"] = apply_gradients(run.params, run.optimizer, loop.max_grad_norm)
    totals["epoch"] = step * loop.batch_size / run.n_examples
    return totals


def train_loop(
    model: torch.nn.Module,
    n_examples: int,
    make_batch: Callable[[list[int]], Any],
    loss_fn: LossFn,
    config: LMLoopConfig,
    name: str,
    metrics_path: Path | None = None,
    resume_dir: Path | None = None,
    progress: bool = False,
) -> LoopResult:
    """Train ``model`` in place on ``n_examples`` examples with ``supervised_step``."""
    if n_examples == 0:
        raise ValueError(f"{name}: no training examples")
    micro, size = config.batch_size // config.grad_accum, world()[1]
    if micro % size:
        raise ValueError(
            f"{name}: a micro-batch of {micro} examples (batch_size / grad_accum) is not "
            f"divisible by the {size} data-parallel workers"
        )
    torch.manual_seed(config.seed)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = make_optimizer(params, config)
    run = SupervisedRun(
        params=params,
        optimizer=optimizer,
        n_examples=n_examples,
        make_batch=make_batch,
        loss_fn=loss_fn,
        loop=config,
    )
    model.train()
    result = run_steps(
        functools.partial(supervised_step, run),
        config,
        name=name,
        model=model,
        optimizer=optimizer,
        identity=config.model_dump(mode="json"),
        metrics_path=metrics_path,
        resume_dir=resume_dir,
        progress=progress,
    )
    model.eval()
    return result


def check_divergence(name: str, step: int, loss: float, limit: float) -> None:
    """Stop with a ``DivergenceError`` when a step's loss is NaN/inf or past ``limit``."""
    if not math.isfinite(loss) or abs(loss) > limit:
        raise DivergenceError(
            f"{name} diverged at step {step}: loss={loss:.4g} (limit {limit:g}); training "
            "stopped. Try a lower learning_rate or a longer warm-up."
        )


def save_checkpoint(
    directory: Path,
    *,
    modules: dict[str, torch.nn.Module],
    optimizers: dict[str, torch.optim.Optimizer],
    step: int,
    window: dict,
    identity: dict,
    extra: dict | None = None,
    kept: KeptWeights | None = None,
) -> None:
    """Weights (``<name>.safetensors``), AdamW moments, the torch RNG state and the ``kept``
    weights (``SNAPSHOTS_FILE``), and in the metadata the step, the open logging window (the
    metrics of the steps since the last metrics.jsonl line, so a resumed run logs the same
    window means as an unbroken one; JSON round-trips floats exactly), the loop identity and
    any trainer ``extra`` state."""
    files: dict[str, dict[str, torch.Tensor]] = {}
    metas = {}
    for name, module in modules.items():
        weights = {k: v.detach().clone() for k, v in module.state_dict().items()}
        files[f"{name}.safetensors"] = _untied(weights)
    for name, optimizer in optimizers.items():
        moments, metas[name] = optimizer_tensors(optimizer)
        files[f"{name}.safetensors"] = moments
    files[RNG_FILE] = {"rng": torch.get_rng_state()}
    if kept is not None:
        files[SNAPSHOTS_FILE] = kept.tensors()
    meta = {"step": step, "optimizers": metas, "window": window, "config": identity}
    save_state(directory, files, {**meta, "extra": extra or {}})


def load_checkpoint(
    directory: Path,
    modules: dict[str, torch.nn.Module],
    optimizers: dict[str, torch.optim.Optimizer],
    identity: dict,
    kept: KeptWeights | None = None,
) -> tuple[int, dict, dict]:
    """(step, logging window, extra state) to continue from, the modules, optimizers and
    ``kept`` weights restored; (0, {}, {}) — a fresh start — when there is no checkpoint or it
    was written under another configuration."""
    names = (*(f"{n}.safetensors" for n in (*modules, *optimizers)), RNG_FILE)
    names += (SNAPSHOTS_FILE,) if kept is not None else ()
    state = load_state(directory, names)
    if state is None or state[1].get("config") != identity:
        return 0, {}, {}
    files, meta = state
    for name, module in modules.items():
        module.load_state_dict(files[f"{name}.safetensors"])
    torch.set_rng_state(files[RNG_FILE]["rng"])
    for name, optimizer in optimizers.items():
        restore_optimizer(optimizer, files[f"{name}.safetensors"], meta["optimizers"][name])
    if kept is not None:
        kept.restore(files[SNAPSHOTS_FILE])
    return int(meta["step"]), meta.get("window", {}), meta.get("extra", {})


def _untied(weights: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Tied tensors (shared storage) cloned apart: safetensors refuses shared storage."""
    seen: set[int] = set()
    out = {}
    for key, value in weights.items():
        ptr = value.data_ptr()
        out[key] = value.clone() if ptr in seen else value
        seen.add(ptr)
    return out
