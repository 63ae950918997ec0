"""Kill-safe training state on disk: named tensor files plus a JSON meta, swapped in atomically.

``save_state`` writes into a fresh sibling directory and renames it over the old one (keeping
the old one as ``.old`` for the instant between two renames), so a kill at any point leaves a
complete state to resume from. Only safetensors and JSON are written; nothing is pickled.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

META_FILE = "training_state.json"
SNAPSHOTS_FILE = "snapshots.safetensors"
Tensors = dict[str, torch.Tensor]


def save_state(directory: Path, files: Mapping[str, Tensors], meta: dict[str, Any]) -> None:
    """Write ``files`` (file name → tensors) and ``meta`` to ``directory`` atomically."""
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = directory.with_name(directory.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    for name, tensors in files.items():
        save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp / name))
    (tmp / META_FILE).write_text(json.dumps(meta, sort_keys=True))
    old = directory.with_name(directory.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if directory.exists():
        os.rename(directory, old)
    os.rename(tmp, directory)
    shutil.rmtree(old, ignore_errors=True)


def load_state(directory: Path, names: tuple[str, ...]) -> tuple[dict[str, Tensors], dict] | None:
    """The state in ``directory`` (or its ``.old`` twin after a kill mid-swap), or None."""
    for candidate in (directory, directory.with_name(directory.name + ".old")):
        if all((candidate / name).is_file() for name in (META_FILE, *names)):
            files = {name: load_file(str(candidate / name)) for name in names}
            return files, json.loads((candidate / META_FILE).read_text())
    return None


def flatten_snapshots(snapshots: Mapping[int, Tensors]) -> Tensors:
    """Weight snapshots (step → tensors) as one flat dict keyed ``"{step}/{name}"``, the layout
    of ``SNAPSHOTS_FILE``."""
    return {
        f"{step}/{name}": value.contiguous()
        for step, weights in snapshots.items()
        for name, value in weights.items()
    }


def unflatten_snapshots(flat: Mapping[str, torch.Tensor]) -> dict[int, Tensors]:
    """Inverse of ``flatten_snapshots``, in step order."""
    snapshots: dict[int, Tensors] = {}
    for key, value in flat.items():
        step, name = key.split("/", 1)
        snapshots.setdefault(int(step), {})[name] = value
    return dict(sorted(snapshots.items()))


def optimizer_tensors(optimizer: torch.optim.Optimizer, prefix: str = "") -> tuple[Tensors, dict]:
    """An optimiser's per-parameter slots as flat tensors and its param groups as JSON."""
    state = optimizer.state_dict()
    tensors = {
        f"{prefix}{index}/{key}": torch.as_tensor(value).clone()
        for index, slots in state["state"].items()
        for key, value in slots.items()
    }
    return tensors, {"param_groups": state["param_groups"]}


def restore_optimizer(
    optimizer: torch.optim.Optimizer, tensors: Tensors, meta: dict, prefix: str = ""
) -> None:
    """Inverse of ``optimizer_tensors``."""
    slots: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        if key.startswith(prefix):
            index, slot = key[len(prefix) :].split("/", 1)
            slots.setdefault(int(index), {})[slot] = value
    optimizer.load_state_dict({"state": slots, **meta})


class MetricLog:
    """metrics.jsonl, cut back to ``start`` on resume so a resumed log equals an unbroken one.

    With a ``resume_dir`` the lines go to a file beside it while training (the output directory
    may be a staging directory a kill throws away; the checkpoint survives it, and so must the
    lines up to it) and ``finish`` moves them to ``path``.
    """

    def __init__(self, path: Path | None, start: int, resume_dir: Path | None = None) -> None:
        self.path = path
        if path is None:
            self.working = None
            return
        self.working = (
            path if resume_dir is None else resume_dir.with_name(resume_dir.name + ".metrics.jsonl")
        )
        kept = []
        if start and self.working.is_file():
            kept = [
                line
                for line in self.working.read_text().splitlines()
                if json.loads(line)["step"] <= start
            ]
        self.working.parent.mkdir(parents=True, exist_ok=True)
        self.working.write_text("".join(line + "\n" for line in kept))

    def write(self, step: int, metrics: dict[str, float]) -> None:
        if self.working is None:
            return
        with self.working.open("a") as f:
            f.write(json.dumps({"step": step, **metrics}, sort_keys=True) + "\n")

    def finish(self) -> None:
        """Copy the lines to ``path`` (training is over; the working copy stays with the
        checkpoint until ``discard_resume``, as work after training may still be killed)."""
        if self.working is not None and self.working != self.path:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(self.working, self.path)


def discard_resume(resume_dir: Path) -> None:
    """Remove a finished run's checkpoint directory and the metric lines kept beside it."""
    shutil.rmtree(resume_dir, ignore_errors=True)
    resume_dir.with_name(resume_dir.name + ".metrics.jsonl").unlink(missing_ok=True)
