"""Causal-LM pretraining on a text corpus: documents → blocks → the shared LM loop.

A document is ``[<s>] + tokens(text) + [</s>]``, cut into blocks of at most ``block_tokens``
tokens; every token of a block but its first is a target, so the loss is the plain next-token
NLL over the corpus (the same loss and metrics as SFT: ``loss``, ``mean_token_accuracy``).
Blocks are packed into rows (``pack_examples``) with positions restarting per block, so no
compute is spent on padding and no block attends to another. Documents are assigned to the
held-out part by a hash of their text (duplicates land together, so nothing held out was
trained on).

Throughput is reported as tokens per second and as model FLOPs utilisation: the training FLOPs
per token of the Transformer (6·N + 12·L·d·T, Kaplan et al. 2020 / PaLM appendix B; N
non-embedding parameters, L layers, width d, T the mean block length) times tokens per second,
over the FLOP/s this machine reaches on a dense fp32 matrix product with the same threads
(CPUs have no published peak to divide by, so the ceiling is measured).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from transformers import PreTrainedModel, PreTrainedTokenizerBase

from models.alignment.config import LMLoopConfig
from models.alignment.data import Example
from models.alignment.loop import batch_indices
from models.hashing import unit_hash
from models.offline.runtime import torch_threads

PEAK_MATRIX_SIZE = 512
PEAK_SECONDS = 0.3
ENCODE_BATCH = 4096


@dataclass(frozen=True)
class CorpusSplit:
    """Blocks of the training and held-out documents."""

    train: list[Example]
    held_out: list[Example]
    train_documents: int
    held_out_documents: int

    @property
    def train_tokens(self) -> int:
        return sum(len(b) for b in self.train)


def document_blocks(ids: Sequence[int], block_tokens: int) -> list[Example]:
    """``ids`` cut into consecutive blocks of at most ``block_tokens`` tokens; a block's first
    token conditions the rest (it has no predictor inside the block). A last piece of a single
    token carries no target and is dropped."""
    if block_tokens < 2:
        raise ValueError(f"block_tokens must be at least 2, got {block_tokens}")
    blocks = []
    for start in range(0, len(ids), block_tokens):
        piece = list(ids[start : start + block_tokens])
        if len(piece) >= 2:
            blocks.append(Example(piece[:1], piece[1:]))
    return blocks


def encode_document(tokenizer: PreTrainedTokenizerBase, text: str) -> list[int]:
    """``[<s>] + tokens(text) + [</s>]`` (no ``<s>`` when the tokenizer has none)."""
    return encode_documents(tokenizer, [text])[0]


def encode_documents(
    tokenizer: PreTrainedTokenizerBase, texts: Sequence[str], batch: int = ENCODE_BATCH
) -> list[list[int]]:
    """``encode_document`` of every text, encoded in batches (a fast tokenizer encodes a batch
    on all its threads)."""
    bos = [] if tokenizer.bos_token_id is None else [tokenizer.bos_token_id]
    encoded = []
    for start in range(0, len(texts), batch):
        ids = tokenizer(list(texts[start : start + batch]), add_special_tokens=False)["input_ids"]
        encoded += [bos + piece + [tokenizer.eos_token_id] for piece in ids]
    return encoded


def is_held_out(text: str, fraction: float) -> bool:
    """Is a document held out? u = sha256(text) as a number in [0, 1) below ``fraction``."""
    return unit_hash(text) < fraction


def split_corpus(
    tokenizer: PreTrainedTokenizerBase,
    documents: Sequence[str],
    block_tokens: int,
    held_out_fraction: float,
) -> CorpusSplit:
    """Every document encoded and cut into blocks, assigned to train or held out by its text."""
    train: list[Example] = []
    held_out: list[Example] = []
    counts = [0, 0]
    for text, ids in zip(documents, encode_documents(tokenizer, documents), strict=True):
        side = is_held_out(text, held_out_fraction)
        counts[side] += 1
        (held_out if side else train).extend(document_blocks(ids, block_tokens))
    return CorpusSplit(train, held_out, counts[0], counts[1])


def training_flops_per_token(model: PreTrainedModel, sequence_tokens: float) -> float:
    """6·N + 12·L·d·T: FLOPs of one forward and backward pass per token (N non-embedding
    parameters, L layers, width d, T the sequence length the attention spans)."""
    config = model.config
    layers = getattr(config, "num_hidden_layers", None) or config.n_layer
    width = getattr(config, "hidden_size", None) or config.n_embd
    embeddings = {id(p) for m in (model.get_input_embeddings(),) for p in m.parameters()}
    positions = getattr(getattr(model, "transformer", None), "wpe", None)
    if positions is not None:
        embeddings |= {id(p) for p in positions.parameters()}
    non_embedding = sum(
        p.numel()
        for p in {id(p): p for p in model.parameters()}.values()
        if id(p) not in embeddings
    )
    return 6.0 * non_embedding + 12.0 * layers * width * sequence_tokens


def measured_peak_flops(threads: int, size: int = PEAK_MATRIX_SIZE) -> float:
    """FLOP/s of repeated fp32 ``size``×``size`` matrix products on ``threads`` threads: the
    ceiling an MFU on this CPU is measured against."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    with torch_threads(threads):
        a @ b
        products, start = 0, time.perf_counter()
        while (elapsed := time.perf_counter() - start) < PEAK_SECONDS:
            a @ b
            products += 1
    return 2.0 * size**3 * products / elapsed


def model_flops_utilisation(flops_per_token: float, tokens_per_second: float, peak: float) -> float:
    """MFU = flops_per_token · tokens_per_second / peak."""
    return flops_per_token * tokens_per_second / peak


def trained_tokens(blocks: Sequence[Example], loop: LMLoopConfig, first_step: int = 1) -> int:
    """Tokens the loop feeds through the model in steps ``first_step``..``loop.steps``
    (``batch_indices`` is a pure function of the step, so this is exact)."""
    return sum(
        len(blocks[i])
        for step in range(first_step, loop.steps + 1)
        for i in batch_indices(step, len(blocks), loop.batch_size, loop.seed)
    )


def throughput(
    model: PreTrainedModel, blocks: Sequence[Example], tokens: int, seconds: float, threads: int
) -> dict[str, float]:
    """Tokens per second and MFU of a training run over ``blocks`` (see the module docstring)."""
    mean_block = sum(len(b) for b in blocks) / max(len(blocks), 1)
    per_token = training_flops_per_token(model, mean_block)
    tokens_per_second = tokens / seconds if seconds > 0 else 0.0
    peak = measured_peak_flops(threads)
    return {
        "tokens": float(tokens),
        "seconds": seconds,
        "tokens_per_second": tokens_per_second,
        "flops_per_token": per_token,
        "peak_flops": peak,
        "mfu": model_flops_utilisation(per_token, tokens_per_second, peak),
    }
