"""Tokenizers and small causal LMs built here, and any local HuggingFace checkpoint loaded alike.

``build_tokenizer`` trains a byte-level BPE (or a byte-level "char" tokenizer: the 256 bytes and
no merges) with ``<pad>``, ``<s>`` and ``</s>`` and wraps it as a ``PreTrainedTokenizerFast``;
``build_causal_lm`` makes a Llama or GPT-2 model from a preset. Both are saved with
``save_pretrained`` (safetensors) and every stage reads them back with ``from_pretrained``
(``local_files_only``), so a user's own checkpoint directory works the same way. Weights are
read from safetensors only: a directory with pickled weights (``pytorch_model.bin``) is refused
before anything is loaded, since unpickling runs code.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers
from transformers import (
    AutoModelForCausalLM,
    AutoModelForSequenceClassification,
    AutoTokenizer,
    GPT2Config,
    LlamaConfig,
    PreTrainedModel,
    PreTrainedTokenizerBase,
    PreTrainedTokenizerFast,
)

from models.alignment.config import ModelConfig, TokenizerConfig

PAD, BOS, EOS = "<pad>", "<s>", "</s>"
SPECIAL_TOKENS = (PAD, BOS, EOS)
BYTE_ALPHABET_SIZE = 256
TOKENIZER_FILES = ("tokenizer.json", "tokenizer_config.json", "vocab.json", "tokenizer.model")
SAFETENSORS_FILES = ("model.safetensors", "model.safetensors.index.json")
PICKLE_FILES = {"pytorch_model.bin": "a pickle", "pytorch_model.bin.index.json": "pickled shards"}

# width, layers, heads, MLP width: tiny ≈ 1M and small ≈ 10M parameters with a 1k vocabulary.
PRESETS: dict[str, dict[str, int]] = {
    "tiny": {"hidden_size": 128, "layers": 4, "heads": 4, "intermediate_size": 384},
    "small": {"hidden_size": 256, "layers": 10, "heads": 8, "intermediate_size": 768},
}


class ModelLoadError(ValueError):
    """A model or tokenizer directory that cannot be loaded; the message names it."""


def build_tokenizer(texts: Iterable[str], config: TokenizerConfig) -> PreTrainedTokenizerFast:
    """A byte-level tokenizer trained on ``texts``: BPE up to ``vocab_size`` entries, or with
    ``kind = "char"`` one token per byte; with ``split_digits`` every digit is a token of its
    own (as in LLaMA and PaLM), so numbers share their digits' embeddings. Every string
    round-trips exactly (bytes, no unknowns); ``<s>`` is prepended by ``encode`` only when
    asked (``add_special_tokens``)."""
    tokenizer = Tokenizer(models.BPE())
    byte_level = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)
    tokenizer.pre_tokenizer = (
        pre_tokenizers.Sequence([pre_tokenizers.Digits(individual_digits=True), byte_level])
        if config.split_digits
        else byte_level
    )
    tokenizer.decoder = decoders.ByteLevel()
    vocab = config.vocab_size if config.kind == "bpe" else BYTE_ALPHABET_SIZE + len(SPECIAL_TOKENS)
    trainer = trainers.BpeTrainer(
        vocab_size=vocab,
        special_tokens=list(SPECIAL_TOKENS),
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tokenizer.train_from_iterator(texts, trainer=trainer)
    bos = tokenizer.token_to_id(BOS)
    tokenizer.post_processor = processors.TemplateProcessing(
        single=f"{BOS} $A", pair=f"{BOS} $A $B", special_tokens=[(BOS, bos)]
    )
    return PreTrainedTokenizerFast(
        tokenizer_object=tokenizer,
        bos_token=BOS,
        eos_token=EOS,
        pad_token=PAD,
        padding_side="right",
        model_input_names=["input_ids", "attention_mask"],
    )


def model_dimensions(config: ModelConfig) -> dict[str, int]:
    """The preset's dimensions with the config's overrides applied."""
    dims = dict(PRESETS[config.size])
    for key in ("hidden_size", "layers", "heads"):
        if getattr(config, key) is not None:
            dims[key] = getattr(config, key)
    if dims["hidden_size"] % dims["heads"]:
        raise ValueError(
            f"hidden_size {dims['hidden_size']} is not divisible by heads {dims['heads']}"
        )
    return dims


def causal_lm_config(config: ModelConfig, tokenizer: PreTrainedTokenizerBase) -> Any:
    """A transformers config for the preset; no dropout, so training is a pure function of the
    data order and the seed."""
    dims = model_dimensions(config)
    special = {
        "vocab_size": len(tokenizer),
        "bos_token_id": tokenizer.bos_token_id,
        "eos_token_id": tokenizer.eos_token_id,
        "pad_token_id": tokenizer.pad_token_id,
    }
    if config.family == "llama":
        return LlamaConfig(
            hidden_size=dims["hidden_size"],
            intermediate_size=dims["intermediate_size"],
            num_hidden_layers=dims["layers"],
            num_attention_heads=dims["heads"],
            num_key_value_heads=dims["heads"],
            max_position_embeddings=config.context_length,
            tie_word_embeddings=True,
            attention_dropout=0.0,
            **special,
        )
    return GPT2Config(
        n_embd=dims["hidden_size"],
        n_inner=dims["intermediate_size"],
        n_layer=dims["layers"],
        n_head=dims["heads"],
        n_positions=config.context_length,
        resid_pdrop=0.0,
        embd_pdrop=0.0,
        attn_pdrop=0.0,
        tie_word_embeddings=True,
        **special,
    )


def build_causal_lm(config: ModelConfig, tokenizer: PreTrainedTokenizerBase) -> PreTrainedModel:
    """A freshly initialised causal LM (seeded by ``config.seed``) for ``tokenizer``."""
    torch.manual_seed(config.seed)
    model = AutoModelForCausalLM.from_config(causal_lm_config(config, tokenizer))
    return model.float().eval()


def n_parameters(model: torch.nn.Module) -> int:
    """Distinct trainable parameters (tied embeddings counted once)."""
    return sum(p.numel() for p in {id(p): p for p in model.parameters()}.values())


def context_length(model: PreTrainedModel) -> int:
    """The longest sequence the model's position embeddings allow."""
    config = model.config
    for key in ("max_position_embeddings", "n_positions", "n_ctx"):
        value = getattr(config, key, None)
        if isinstance(value, int) and value > 0:
            return value
    raise ModelLoadError(f"{type(config).__name__} has no maximum sequence length")


def _check_dir(path: str | Path, what: str) -> Path:
    path = Path(path)
    if not path.is_dir():
        raise ModelLoadError(f"{path}: no such {what} directory (expected config.json)")
    if not (path / "config.json").is_file():
        raise ModelLoadError(f"{path}: not a {what} directory (no config.json)")
    require_safetensors(path, what)
    return path


def require_safetensors(path: Path, what: str = "model checkpoint") -> None:
    """Refuse a checkpoint directory whose weights are not safetensors, before any loading:
    pickled weights (``pytorch_model.bin``) could run code when read, and no weights at all
    would otherwise surface as a transformers traceback."""
    if any((path / name).is_file() for name in SAFETENSORS_FILES):
        return
    for name, kind in PICKLE_FILES.items():
        if (path / name).is_file():
            raise ModelLoadError(
                f"{path}: the {what} has only {name} ({kind}); rlpipe loads safetensors only: "
                "convert it with save_pretrained(..., safe_serialization=True)"
            )
    raise ModelLoadError(f"{path}: the {what} has no weights (expected {SAFETENSORS_FILES[0]})")


def load_tokenizer(path: str | Path) -> PreTrainedTokenizerBase:
    """The tokenizer saved in ``path``; one without a pad token pads with its EOS token."""
    path = Path(path)
    if not path.is_dir():
        raise ModelLoadError(
            f"{path}: no such model directory (expected config.json and tokenizer)"
        )
    if not any((path / f).is_file() for f in TOKENIZER_FILES):
        raise ModelLoadError(f"{path}: no tokenizer files ({', '.join(TOKENIZER_FILES)})")
    try:
        tokenizer = AutoTokenizer.from_pretrained(path, local_files_only=True)
    except (OSError, ValueError) as exc:
        raise ModelLoadError(f"{path}: cannot load a tokenizer: {exc}") from None
    if tokenizer.eos_token is None:
        raise ModelLoadError(f"{path}: the tokenizer has no EOS token to end completions with")
    if tokenizer.pad_token is None:
        tokenizer.pad_token = tokenizer.eos_token
    return tokenizer


def load_causal_lm(path: str | Path) -> PreTrainedModel:
    """A causal LM from a local checkpoint directory, in fp32, in eval mode."""
    path = _check_dir(path, "causal LM checkpoint")
    try:
        model = AutoModelForCausalLM.from_pretrained(
            path, local_files_only=True, use_safetensors=True, dtype=torch.float32
        )
    except (OSError, ValueError, SafetensorError) as exc:
        raise ModelLoadError(f"{path}: cannot load a causal LM: {exc}") from None
    return model.eval()


def load_reward_model(path: str | Path, num_labels: int = 1) -> PreTrainedModel:
    """A sequence classifier with ``num_labels`` outputs from a local directory: a trained
    reward model, or a causal LM checkpoint whose backbone starts one (new score head)."""
    path = _check_dir(path, "model checkpoint")
    try:
        model = AutoModelForSequenceClassification.from_pretrained(
            path,
            local_files_only=True,
            use_safetensors=True,
            num_labels=num_labels,
            dtype=torch.float32,
        )
    except (OSError, ValueError, SafetensorError) as exc:
        raise ModelLoadError(f"{path}: cannot load a sequence classifier: {exc}") from None
    return model.eval()
