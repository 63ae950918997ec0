"""One typed config per language-model stage (d3rlpy-style), recorded with every checkpoint.

Defaults are the published ones where there is one: DPO β 0.1 (Rafailov et al. 2023, TRL),
AdamW with linear warm-up and cosine decay, gradient clipping at 1.0 (TRL's ``max_grad_norm``).
One default is measured here instead: DPO carries the RPO term with α = 1 (Pang et al. 2024's
value; TRL's default is plain DPO). On the simulator plain DPO from the tiny SFT model lowered
both sides' likelihood and drifted into long, garbled text (win rate 0.40 against SFT at
temperature 1, 0.38 at 0.7); with the chosen side's NLL kept in the loss it stayed closer (KL
15 vs 37 nats) and lost less (0.44 and 0.49), with a higher pass rate.
Sizes are chosen for a 2-core CPU: ``tiny`` ≈ 1M and ``small`` ≈ 10M parameters.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

ModelFamily = Literal["llama", "gpt2"]
ModelSize = Literal["tiny", "small"]
TokenizerKind = Literal["bpe", "char"]
Schedule = Literal["cosine", "linear", "constant"]
DPOLoss = Literal["sigmoid", "ipo", "hinge"]
SFTSource = Literal["chosen", "reference", "both"]
# Packed-row length: attention on CPU is dense within a row, so short rows keep its quadratic
# cost small while packing still removes most padding (measured: 256 is ~3x faster per DPO
# step than 1,024 and ~2.5x faster than one padded row per sequence on the simulator's pairs).
PACK_TOKENS = 256


class _Config(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True, strict=True)


class TokenizerConfig(_Config):
    """The tokenizer ``build_lm`` trains on the train split's prompts and completions."""

    kind: TokenizerKind = Field(
        "bpe",
        description="Byte-level BPE with vocab_size entries, or 'char': the 256 bytes, no merges.",
    )
    vocab_size: int = Field(
        1024, ge=300, le=65_536, description="BPE vocabulary size (specials included)."
    )


class ModelConfig(_Config):
    """The initial causal LM ``build_lm`` makes (a preset, optionally resized)."""

    family: ModelFamily = Field("llama", description="Architecture family.")
    size: ModelSize = Field("tiny", description="Preset: tiny ≈ 1M, small ≈ 10M parameters.")
    hidden_size: int | None = Field(None, ge=16, le=4096, description="Override the preset width.")
    layers: int | None = Field(None, ge=1, le=64, description="Override the preset depth.")
    heads: int | None = Field(None, ge=1, le=64, description="Override the attention heads.")
    context_length: int = Field(
        256, ge=16, le=8192, description="Maximum tokens of prompt + completion."
    )
    seed: int = Field(0, ge=0, description="Seed of the initial weights.")


class BuildConfig(_Config):
    """Stage ``build_lm``: tokenizer + initial model, or a local checkpoint taken as it is."""

    base_model: str | None = Field(
        None,
        description="A local HuggingFace checkpoint directory to start from instead of the "
        "factory (its tokenizer included); unset: build both here.",
    )
    tokenizer: TokenizerConfig = Field(default_factory=TokenizerConfig)
    model: ModelConfig = Field(default_factory=ModelConfig)


class LMLoopConfig(_Config):
    """The training loop every LM trainer shares."""

    steps: int = Field(300, ge=1, le=10_000_000, description="Optimiser steps.")
    batch_size: int = Field(16, ge=1, le=4096, description="Examples (pairs) per optimiser step.")
    grad_accum: int = Field(
        1, ge=1, le=1024, description="Micro-batches per step (batch_size must divide by it)."
    )
    learning_rate: float = Field(1e-3, gt=0.0, le=1.0, description="Peak AdamW learning rate.")
    weight_decay: float = Field(0.0, ge=0.0, description="AdamW weight decay.")
    warmup_steps: int = Field(20, ge=0, description="Linear warm-up steps.")
    schedule: Schedule = Field("cosine", description="Decay after warm-up (to 0 at `steps`).")
    max_grad_norm: float = Field(1.0, gt=0.0, description="Gradient clipping norm.")
    pack_tokens: int = Field(
        PACK_TOKENS,
        ge=0,
        le=1 << 20,
        description="Pack sequences into rows of this many tokens (no compute on padding); "
        "0: one padded row per sequence. Models that cannot take packed rows fall back to 0.",
    )
    log_every: int = Field(10, ge=1, description="Steps per metrics.jsonl line.")
    checkpoint_every: int = Field(100, ge=1, description="Steps between resumable checkpoints.")
    loss_limit: float = Field(
        1e4, gt=0.0, description="Stop with a clear message when a loss passes this or is NaN."
    )
    seed: int = Field(0, ge=0, description="Seed of the data order and of any dropout.")
    threads: int = Field(1, ge=1, le=256, description="torch intra-op threads.")

    @model_validator(mode="after")
    def _check(self) -> LMLoopConfig:
        if self.batch_size % self.grad_accum:
            raise ValueError(
                f"batch_size {self.batch_size} is not a multiple of grad_accum {self.grad_accum}"
            )
        return self


class SFTConfig(_Config):
    """Stage ``train_sft``: next-token loss on completion tokens of demonstrations."""

    source: SFTSource = Field(
        "chosen",
        description="Demonstrations: 'chosen' (the chosen side of train-split pairs), "
        "'reference' (each train prompt's verified answer, stated plainly), or 'both'.",
    )
    loop: LMLoopConfig = Field(default_factory=lambda: LMLoopConfig(steps=400))


class RewardConfig(_Config):
    """Stage ``train_reward``: a Bradley–Terry reward model on the preference pairs."""

    margin: bool = Field(
        False, description="Subtract the pair's stated margin inside σ (Llama-2 style)."
    )
    center_coef: float = Field(
        0.01,
        ge=0.0,
        description="Weight of the (r_chosen + r_rejected)² centring term (TRL "
        "center_rewards_coefficient; 0 turns it off).",
    )
    ece_bins: int = Field(10, ge=2, le=100, description="Bins of the calibration table.")
    loop: LMLoopConfig = Field(default_factory=lambda: LMLoopConfig(steps=400))


class DPOConfig(_Config):
    """Stage ``train_dpo``: direct preference optimisation from the SFT reference."""

    beta: float = Field(0.1, gt=0.0, le=100.0, description="β: strength of the KL anchor.")
    loss: DPOLoss = Field("sigmoid", description="sigmoid (DPO), ipo, or hinge (SLiC).")
    label_smoothing: float = Field(
        0.0, ge=0.0, lt=0.5, description="Conservative DPO: assumed label flip rate."
    )
    rpo_alpha: float = Field(
        1.0,
        ge=0.0,
        description="Weight of the chosen completions' token-mean NLL added to the loss (RPO, "
        "Pang et al. 2024; TRL rpo_alpha); 0 is plain DPO.",
    )
    loop: LMLoopConfig = Field(default_factory=lambda: LMLoopConfig(steps=300, learning_rate=5e-4))


class SamplingConfig(_Config):
    """How ``eval_lm`` samples completions."""

    temperature: float = Field(1.0, gt=0.0, le=10.0, description="Softmax temperature.")
    top_p: float = Field(1.0, gt=0.0, le=1.0, description="Nucleus sampling mass.")
    max_new_tokens: int = Field(96, ge=1, le=4096, description="Generation budget per prompt.")
    samples_per_prompt: int = Field(2, ge=1, le=64, description="Completions per prompt.")
    batch_size: int = Field(32, ge=1, le=4096, description="Prompts per generation batch.")
    seed: int = Field(0, ge=0, description="Sampling seed.")


class EvalLMConfig(_Config):
    """Stage ``eval_lm``: held-out sampling and the records the gate compares."""

    split: Literal["validation", "test"] = Field("test", description="Held-out split of prompts.")
    sampling: SamplingConfig = Field(default_factory=SamplingConfig)
    threads: int = Field(1, ge=1, le=256, description="torch intra-op threads.")


class AlignConfig(_Config):
    """The language-model side: build_lm → train_sft → train_reward / train_dpo → eval_lm."""

    enabled: bool = Field(True, description="Run the language-model stages in a full run.")
    build: BuildConfig = Field(default_factory=BuildConfig)
    sft: SFTConfig = Field(default_factory=SFTConfig)
    reward: RewardConfig = Field(default_factory=RewardConfig)
    dpo: DPOConfig = Field(default_factory=DPOConfig)
    eval: EvalLMConfig = Field(default_factory=EvalLMConfig)
