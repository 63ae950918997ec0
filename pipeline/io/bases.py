"""Committed pretrained bases: a base the ``pretrain`` stage made, kept in the repository.

Pretraining a competent base takes longer than the demo's budget, so DESIGN lets the stage's
own output be committed: a run whose pretraining inputs equal the ones a committed base was
made from starts from it instead of training again, and says so. "Equal" is checked on
content, never on names or paths:

- the tokenizer (sha256 of ``tokenizer.json``) and the initial weights of the model being
  pretrained, i.e. ``build_lm``'s output. The weights are compared to float rounding, by a
  signature per tensor (shape, norm, four fixed random projections): torch draws the same
  initial weights to the last bit only on one CPU instruction set;
- the corpus: sha256 over the documents in reading order (so any change of the simulator's
  world, its seed or a user's files trains afresh);
- every ``[align.pretrain]`` setting that changes the weights (block length, held-out
  fraction, epochs cap, the loop but its thread count), not the ones that only choose what is
  measured.

A base directory holds the checkpoint (``config.json``, ``generation_config.json``,
``model.safetensors``), the training log (``metrics.jsonl``) and ``base.json``: those inputs,
the weights' sha256, the training summary (steps, epochs, tokens/s and MFU on the machine
that made it), and the command that remakes it. The records (held-out NLL, pass@k) are
measured afresh by every run that uses it.

``python -m pipeline.io.bases ARTIFACT DEST`` commits a pretrain artifact; ``make base``
regenerates the simulator's base from nothing and commits it.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
from safetensors.numpy import load_file

from models.alignment.config import PretrainConfig
from pipeline.artifacts import file_sha256
from pipeline.config import ConfigError

BASES_DIR = Path(__file__).resolve().parents[2] / "datasets" / "bases"
BASE_FILE = "base.json"
WEIGHTS = "model.safetensors"
CHECKPOINT_FILES = ("config.json", "generation_config.json", WEIGHTS)
TRAINING_LOG = "metrics.jsonl"
REMAKE_COMMAND = "make base"
SIGNATURE_PROBES = 4
# torch's vectorised init draws differ in the last bit between CPU instruction sets (measured:
# relative 5e-7 between ATEN_CPU_CAPABILITY=default and avx2); other weights differ by ~1.
SIGNATURE_RTOL = 1e-4
# Settings that choose what is measured, or where the corpus comes from (the documents'
# digest covers the corpus itself); none of them changes the weights.
NOT_WEIGHT_SETTINGS = frozenset(
    {"enabled", "use_committed_base", "corpus", "text_field", "eval_prompts", "sampling"}
)


def documents_digest(documents: Iterable[str]) -> str:
    """sha256 over the documents in order, each length-prefixed (so no two lists collide)."""
    digest = hashlib.sha256()
    for text in documents:
        data = text.encode("utf-8")
        digest.update(len(data).to_bytes(8, "little"))
        digest.update(data)
    return digest.hexdigest()


def weight_settings(config: PretrainConfig) -> dict[str, Any]:
    """The ``[align.pretrain]`` settings that change the trained weights, as JSON values.
    ``loop.threads`` is left out: more threads compute the same steps, in another order of
    float additions (the demo trains on two, ``make base`` on one)."""
    exclude: dict[str, Any] = {name: True for name in NOT_WEIGHT_SETTINGS}
    return config.model_dump(mode="json", exclude={**exclude, "loop": {"threads"}})


def weights_signature(path: Path) -> dict[str, dict[str, Any]]:
    """Per tensor of a safetensors file: its shape, L2 norm and projections on
    ``SIGNATURE_PROBES`` fixed random ±1 vectors, in float64. Weights equal to float rounding
    have signatures equal to ``SIGNATURE_RTOL`` of the norm; any other weights (another seed,
    size or init) differ by about the norm itself."""
    tensors = load_file(str(path))
    signature = {}
    for name in sorted(tensors):
        x = tensors[name].astype(np.float64).ravel()
        signs = np.random.default_rng(x.size).integers(0, 2, (SIGNATURE_PROBES, x.size)) * 2 - 1
        signature[name] = {
            "shape": list(tensors[name].shape),
            "norm": float(np.linalg.norm(x)),
            "projections": [float(v) for v in signs @ x],
        }
    return signature


def same_weights(a: dict[str, dict[str, Any]], b: dict[str, dict[str, Any]]) -> bool:
    """Do two ``weights_signature``s describe the same weights to float rounding?"""
    if a.keys() != b.keys():
        return False
    for name, sa in a.items():
        sb = b[name]
        if sa["shape"] != sb["shape"]:
            return False
        tol = SIGNATURE_RTOL * max(sa["norm"], sb["norm"]) + 1e-12
        pairs = [(sa["norm"], sb["norm"]), *zip(sa["projections"], sb["projections"], strict=True)]
        if any(abs(u - v) > tol for u, v in pairs):
            return False
    return True


def base_inputs(model_dir: Path, documents: list[str], config: PretrainConfig) -> dict[str, Any]:
    """What a pretrained base is a function of (see the module docstring)."""
    weights = model_dir / WEIGHTS
    return {
        "tokenizer_sha256": _sha256_or_none(model_dir / "tokenizer.json"),
        "initial_weights": weights_signature(weights) if weights.is_file() else None,
        "corpus_sha256": documents_digest(documents),
        "corpus_documents": len(documents),
        "settings": weight_settings(config),
    }


def same_inputs(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Equal inputs: every entry exactly, the initial weights to float rounding
    (``same_weights``)."""
    if a.keys() != b.keys() or any(a[k] != b[k] for k in a if k != "initial_weights"):
        return False
    return same_weights(a["initial_weights"], b["initial_weights"])


def _sha256_or_none(path: Path) -> str | None:
    return file_sha256(path) if path.is_file() else None


def read_base(directory: Path) -> dict[str, Any]:
    """``base.json`` of a committed base; ConfigError naming the file when it is unreadable."""
    path = directory / BASE_FILE
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: not a committed base description: {exc}") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("inputs"), dict):
        raise ConfigError(f"{path}: not a committed base description (no 'inputs' object)")
    return meta


def committed_bases(root: Path | None = None) -> list[Path]:
    """The base directories under ``root`` (default ``BASES_DIR``; each holds a
    ``base.json``), by name."""
    root = BASES_DIR if root is None else root
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if (p / BASE_FILE).is_file())


def find_base(inputs: dict[str, Any], root: Path | None = None) -> Path | None:
    """The committed base made from exactly ``inputs``, or None. A match whose weights do not
    have the sha256 its ``base.json`` records is refused (ConfigError), never used."""
    if inputs["tokenizer_sha256"] is None or inputs["initial_weights"] is None:
        return None
    for directory in committed_bases(root):
        meta = read_base(directory)
        if not same_inputs(meta["inputs"], inputs):
            continue
        weights = directory / WEIGHTS
        if not weights.is_file() or file_sha256(weights) != meta.get("weights_sha256"):
            raise ConfigError(
                f"{weights}: does not match the sha256 in {directory / BASE_FILE}; "
                f"remake it with `{REMAKE_COMMAND}` or set [align.pretrain] "
                "use_committed_base = false"
            )
        return directory
    return None


def bases_digests(root: Path | None = None) -> dict[str, str]:
    """sha256 of every committed base's ``base.json`` (it names its weights' sha256), for the
    pretrain stage's fingerprint: a remade base re-runs the stage."""
    return {f"committed_base/{d.name}": file_sha256(d / BASE_FILE) for d in committed_bases(root)}


def use_base(directory: Path, out: Path) -> dict[str, Any]:
    """Copy the committed base's training log into ``out``; its ``training`` summary (steps,
    epochs, runtime and final metrics when it was made)."""
    meta = read_base(directory)
    if (directory / TRAINING_LOG).is_file():
        shutil.copyfile(directory / TRAINING_LOG, out / TRAINING_LOG)
    return meta["training"]


def commit_base(artifact: Path, dest: Path, command: str = REMAKE_COMMAND) -> dict[str, Any]:
    """Write the pretrain artifact ``artifact`` as the committed base ``dest`` (replaced as a
    whole, keeping its ``pipeline.toml``); its ``base.json``. The artifact must have trained
    (not reused a committed base)."""
    manifest = json.loads((artifact / "manifest.json").read_text(encoding="utf-8"))
    if manifest.get("committed_base"):
        raise ConfigError(
            f"{artifact}: reused the committed base {manifest['committed_base']}; commit an "
            "artifact that trained (use_committed_base = false)"
        )
    staging = dest.with_name(f".{dest.name}.staging-{os.getpid()}")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    for name in (*CHECKPOINT_FILES, TRAINING_LOG):
        if (artifact / name).is_file():
            shutil.copyfile(artifact / name, staging / name)
    if (dest / "pipeline.toml").is_file():
        shutil.copyfile(dest / "pipeline.toml", staging / "pipeline.toml")
    records = json.loads((artifact / "metrics.json").read_text(encoding="utf-8"))
    meta = {
        "inputs": manifest["base_inputs"],
        "weights_sha256": file_sha256(staging / WEIGHTS),
        "training": {
            "steps": manifest["steps"],
            "epochs": manifest["epochs"],
            "runtime": recorded_runtime(artifact, manifest.get("fingerprint")),
            "final_metrics": manifest["final_metrics"],
        },
        "records_when_made": records,
        "fingerprint": manifest.get("fingerprint"),
        "code_version": manifest.get("code_version"),
        "remake": command,
    }
    (staging / BASE_FILE).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    _swap_in(staging, dest)
    return meta


def _swap_in(staging: Path, dest: Path) -> None:
    """Replace ``dest`` by ``staging`` with renames, so a reader sees the old base or the new
    one, never weights of one with the ``base.json`` of the other."""
    old = dest.with_name(f".{dest.name}.old-{os.getpid()}")
    if dest.exists():
        dest.rename(old)
    staging.rename(dest)
    shutil.rmtree(old, ignore_errors=True)


def recorded_runtime(artifact: Path, fingerprint: str | None) -> dict[str, Any]:
    """The runtime (tokens/s, MFU, seconds) the run that built ``artifact`` recorded in its
    store's run records (``<root>/runs/*.json``); empty when none is found."""
    for record in sorted((artifact.parent.parent / "runs").glob("*.json"), reverse=True):
        try:
            stages = json.loads(record.read_text(encoding="utf-8")).get("stages", [])
        except (OSError, ValueError):
            continue
        for stage in stages:
            if stage.get("fingerprint") == fingerprint and stage.get("status") == "completed":
                return stage.get("runtime") or {}
    return {}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m pipeline.io.bases",
        description="Commit a pretrain artifact (one that trained) as a base that runs with "
        "the same inputs start from.",
    )
    parser.add_argument("artifact", type=Path, help="a published pretrain artifact directory")
    parser.add_argument("dest", type=Path, help="the base directory, e.g. datasets/bases/NAME")
    args = parser.parse_args(argv)
    try:
        meta = commit_base(args.artifact, args.dest)
    except (ConfigError, OSError, KeyError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    steps, sha = meta["training"]["steps"], meta["weights_sha256"][:12]
    print(f"committed {args.dest} ({steps} steps, weights {sha})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
