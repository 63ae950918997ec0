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

from pydantic import Field, model_validator

from models.strict import StrictConfig

ModelFamily = Literal["llama", "gpt2"]
ModelSize = Literal["tiny", "small"]
TokenizerKind = Literal["bpe", "char"]
Schedule = Literal["cosine", "linear", "constant"]
DPOLoss = Literal["sigmoid", "ipo", "hinge"]
KLEstimator = Literal["k1", "k3"]
RewardScaling = Literal["group", "batch", "none"]
LossAggregation = Literal["sequence_mean", "token_mean", "constant_length"]
ValueInit = Literal["reward_model", "policy"]
BUILTIN_REWARDS = ("reward_model", "verifier", "format", "overlong")
SFTSource = Literal["auto", "chosen", "reference", "both"]
# Packed-row length: attention on CPU is dense within a row, so short rows keep its quadratic
# cost small while packing still removes most padding (measured: 256 is ~3x faster per DPO
# step than 1,024 and ~2.5x faster than one padded row per sequence on the simulator's pairs).
PACK_TOKENS = 256
# Bound of steps and of every interval counted in steps: far above a CPU run, low enough that
# a typo fails validation instead of training for ever.
MAX_STEPS = 10_000_000


class TokenizerConfig(StrictConfig):
    """The tokenizer ``build_lm`` trains on the train split's prompts and completions."""

    kind: TokenizerKind = Field(
        "bpe",
        description="Byte-level BPE with vocab_size entries, or 'char': the 256 bytes, no merges.",
    )
    vocab_size: int = Field(
        1024, ge=300, le=65_536, description="BPE vocabulary size (specials included)."
    )
    split_digits: bool = Field(
        False,
        description="Every digit its own token (LLaMA, PaLM): arithmetic is then learnt on "
        "digits rather than per number token. Off by default: on the simulator's corpus the "
        "tiny preset's base reached 1% on arithmetic with it and 12% without in the same "
        "two-minute budget (digit-wise addition needs more training than a CPU run gives).",
    )


class ModelConfig(StrictConfig):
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


class BuildConfig(StrictConfig):
    """Stage ``build_lm``: tokenizer + initial model, or a local checkpoint taken as it is."""

    base_model: str | None = Field(
        None,
        description="A local HuggingFace checkpoint directory to start from instead of the "
        "factory (its tokenizer included); unset: build both here.",
    )
    tokenizer: TokenizerConfig = Field(default_factory=TokenizerConfig)
    model: ModelConfig = Field(default_factory=ModelConfig)


class LMLoopConfig(StrictConfig):
    """The training loop every LM trainer shares."""

    steps: int = Field(300, ge=1, le=MAX_STEPS, description="Optimiser steps.")
    batch_size: int = Field(16, ge=1, le=4096, description="Examples (pairs) per optimiser step.")
    grad_accum: int = Field(
        1, ge=1, le=1024, description="Micro-batches per step (batch_size must divide by it)."
    )
    learning_rate: float = Field(1e-3, gt=0.0, le=1.0, description="Peak AdamW learning rate.")
    weight_decay: float = Field(0.0, ge=0.0, description="AdamW weight decay.")
    warmup_steps: int = Field(20, ge=0, le=MAX_STEPS, description="Linear warm-up steps.")
    schedule: Schedule = Field("cosine", description="Decay after warm-up (to 0 at `steps`).")
    max_grad_norm: float = Field(1.0, gt=0.0, description="Gradient clipping norm.")
    pack_tokens: int = Field(
        PACK_TOKENS,
        ge=0,
        le=1 << 20,
        description="Pack sequences into rows of this many tokens (no compute on padding); "
        "0: one padded row per sequence. Models that cannot take packed rows fall back to 0.",
    )
    log_every: int = Field(10, ge=1, le=MAX_STEPS, description="Steps per metrics.jsonl line.")
    checkpoint_every: int = Field(
        100, ge=1, le=MAX_STEPS, description="Steps between resumable checkpoints."
    )
    loss_limit: float = Field(
        1e4, gt=0.0, description="Stop with a clear message when a loss passes this or is NaN."
    )
    seed: int = Field(0, ge=0, description="Seed of the data order and of any dropout.")
    threads: int = Field(1, ge=1, le=256, description="torch intra-op threads.")
    workers: int = Field(
        1,
        ge=1,
        le=1024,
        description="Data-parallel training processes on Ray Train (torch DDP over gloo; needs "
        "[run].engine = 'ray'): in SFT, the reward model and DPO each takes its share of every "
        "micro-batch (batch_size / grad_accum must divide by it) and the gradients are "
        "averaged; in PPO and GRPO each samples and trains on its share of every step's "
        "prompts (batch_size must divide by it) and the gradients are summed.",
    )

    @model_validator(mode="after")
    def _check(self) -> LMLoopConfig:
        if self.batch_size % self.grad_accum:
            raise ValueError(
                f"batch_size {self.batch_size} is not a multiple of grad_accum {self.grad_accum}"
            )
        return self


class SFTConfig(StrictConfig):
    """Stage ``train_sft``: next-token loss on completion tokens of demonstrations."""

    source: SFTSource = Field(
        "auto",
        description="Demonstrations: 'chosen' (the chosen side of train-split pairs), "
        "'reference' (each train prompt's verified answer, stated plainly), 'both', or 'auto': "
        "'reference' when train prompts carry answers, else 'chosen'. Measured: on held-out "
        "task families SFT on the reference answers was the best policy (+0.22 true utility "
        "over SFT on the chosen sides, whose chosen completions are often wrong); on the "
        "simulator SFT on chosen sides had pass rate 0.032 against the base's 0.064.",
    )
    rl_fraction: float = Field(
        0.5,
        ge=0.0,
        lt=1.0,
        description="Share of the train prompts (by a salted hash of each prompt) that SFT never "
        "sees: PPO and GRPO train on those, SFT on the rest (InstructGPT's separate SFT and PPO "
        "prompt sets). SFT memorises its prompts, so RL on them finds each group all solved or "
        "all failed and learns nothing (measured: GRPO's train reward flat at 0.70 on SFT's "
        "prompts; 0.19 → 0.35 and held-out pass rate +5 points on unseen ones). 0: both train "
        "on every prompt.",
    )
    loop: LMLoopConfig = Field(
        default_factory=lambda: LMLoopConfig(steps=400, learning_rate=1e-4),
        description="Fine-tuning a pretrained base takes a learning rate well under the "
        "pretraining one (2e-3): measured from the simulator's base on 400 prompts, lr 1e-3 "
        "lowered the held-out pass rate from the base's 0.31 to 0.20; 1e-4 raised it to 0.35 "
        "and 3e-5 to 0.35.",
    )


class RewardConfig(StrictConfig):
    """Stages ``train_reward`` and ``train_judge``: Bradley–Terry reward models on the preference
    pairs. The train pairs whose prompt hashes below ``judge_fraction`` train only the judge (a
    reward model held out from the policy's reward, which PPO/GRPO's monitor scores with and
    may select the published checkpoint by); the rest train only the policy's reward model."""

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
    pair_equality: Literal["exact", "whitespace"] = Field(
        "exact",
        description="How chosen and rejected are compared before a pair is dropped as "
        "chosen_equals_rejected; 'whitespace' also drops pairs that differ only in whitespace.",
    )
    judge_fraction: float = Field(
        0.3,
        ge=0.0,
        lt=1.0,
        description="Share of the train pairs (by a hash of their prompt) held out from the "
        "policy's reward model to train the judge; 0: no judge, every pair trains the reward "
        "model.",
    )
    loop: LMLoopConfig = Field(default_factory=lambda: LMLoopConfig(steps=400))


class DPOConfig(StrictConfig):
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
    pair_equality: Literal["exact", "whitespace"] = Field(
        "exact",
        description="How chosen and rejected are compared before a pair is dropped as "
        "chosen_equals_rejected; 'whitespace' also drops pairs that differ only in whitespace.",
    )
    loop: LMLoopConfig = Field(
        default_factory=lambda: LMLoopConfig(steps=300, learning_rate=3e-5),
        description="From a pretrained SFT model DPO takes a learning rate below SFT's, as in "
        "published recipes: measured from the simulator's SFT (held-out pass rate 0.35), lr "
        "1e-4 lowered it to 0.30 (KL 1.2 nats), 3e-5 to 0.33 (KL 0.2); the old 5e-4 of the "
        "randomly initialised model halved it.",
    )


class SamplingConfig(StrictConfig):
    """How ``eval_lm`` samples completions."""

    temperature: float = Field(1.0, gt=0.0, le=10.0, description="Softmax temperature.")
    top_p: float = Field(1.0, gt=0.0, le=1.0, description="Nucleus sampling mass.")
    max_new_tokens: int = Field(96, ge=1, le=4096, description="Generation budget per prompt.")
    samples_per_prompt: int = Field(2, ge=1, le=64, description="Completions per prompt.")
    batch_size: int = Field(32, ge=1, le=4096, description="Prompts per generation batch.")
    seed: int = Field(0, ge=0, description="Sampling seed.")


class PretrainConfig(StrictConfig):
    """Stage ``pretrain``: next-token training of the base model on a text corpus.

    Every token of the corpus is a target (not only completions), in blocks of
    ``block_tokens`` packed into rows. SFT, the reward model and the PPO value model start from
    its checkpoint. The learning rate is the usual one for models of a few million parameters
    (nanoGPT's character-level baseline 1e-3; 2e-3 trained the tiny preset faster here with
    the same final loss). The default 6,000 steps of 64 blocks (about 1.6 passes over the
    simulator's corpus; half an hour on a 2-core CPU) are what the tiny preset needed to do a
    fair share of the tasks: 600 steps left its pass@1 at 6%, 1,500 at 14%. ``max_epochs``
    shortens the run on a small corpus (such as a train split's own text), which more passes
    would only memorise. The simulator's base is committed (``datasets/bases``), so a run
    whose inputs are the ones it was made from starts from it.
    """

    enabled: bool = Field(
        True,
        description="false: later stages start from build_lm's checkpoint as it is (a base that "
        "can already do the task, e.g. [align.build].base_model).",
    )
    use_committed_base: bool = Field(
        True,
        description="Start from a committed base (datasets/bases) when it was made from exactly "
        "this run's tokenizer, initial weights, corpus documents and settings, instead of "
        "training again; false: always train.",
    )
    max_epochs: float | None = Field(
        8.0,
        gt=0.0,
        description="At most this many passes over the training blocks: loop.steps shrinks to "
        "fit on a small corpus; null: loop.steps as given.",
    )
    corpus: list[str] = Field(
        default_factory=list,
        max_length=10_000,
        description="Text (.txt/.md: a document per paragraph), JSONL or Parquet files, "
        "directories of them, or datasets saved with save_to_disk; empty: the corpus the "
        "simulator writes (simulated data only).",
    )
    text_field: str = Field(
        "text", min_length=1, max_length=256, description="Column or key holding the text."
    )
    block_tokens: int = Field(
        PACK_TOKENS,
        ge=2,
        le=1 << 16,
        description="Documents are cut into blocks of at most this many tokens (capped at the "
        "model's context length).",
    )
    held_out_fraction: float = Field(
        0.02,
        ge=0.0,
        lt=0.5,
        description="Documents held out (by a hash of their text) for the held-out loss.",
    )
    eval_prompts: int = Field(
        200,
        ge=0,
        le=100_000,
        description="Validation prompts with an answer on which the base's pass@1 and pass@n "
        "are measured (n = sampling.samples_per_prompt); 0: none.",
    )
    sampling: SamplingConfig = Field(
        default_factory=lambda: SamplingConfig(samples_per_prompt=8, max_new_tokens=48),
        description="How the pass@k samples are drawn.",
    )
    loop: LMLoopConfig = Field(
        default_factory=lambda: LMLoopConfig(
            steps=6000,
            batch_size=64,
            learning_rate=2e-3,
            warmup_steps=30,
            log_every=25,
            checkpoint_every=100,
        )
    )


class RewardsConfig(StrictConfig):
    """The reward functions the RL trainers (PPO, GRPO) can combine, and their parameters.

    Built in: ``reward_model`` (the Bradley–Terry model's gauged score), ``verifier`` (1 when
    the completion commits to the ``task.prompt`` answer, 0 otherwise, None without one),
    ``format`` (1 when the verifier can read a final answer, 0 otherwise) and ``overlong``
    (DAPO's soft overlong penalty: 0 up to ``overlong_tokens − overlong_window`` completion
    tokens, falling linearly to −1 at ``overlong_tokens``, −1 beyond). ``custom`` adds
    functions ``(prompts, completions, **columns) -> list[float | None]`` by name. Each
    trainer's ``rewards`` table weights them.
    """

    overlong_tokens: int = Field(
        64,
        ge=1,
        le=8192,
        description="Completion tokens at which the overlong penalty reaches −1.",
    )
    overlong_window: int = Field(
        16,
        ge=1,
        le=8192,
        description="Tokens before overlong_tokens over which the penalty ramps in.",
    )
    custom: dict[str, str] = Field(
        default_factory=dict,
        description="Extra reward functions: name -> 'module:function' (importable).",
    )

    @model_validator(mode="after")
    def _check(self) -> RewardsConfig:
        for name, target in self.custom.items():
            if name in BUILTIN_REWARDS:
                raise ValueError(f"custom reward {name!r} shadows a built-in reward")
            module, _, function = target.partition(":")
            if not module or not function:
                raise ValueError(f"custom reward {name!r}: {target!r} is not 'module:function'")
        return self


class MonitorConfig(StrictConfig):
    """The over-optimisation monitor: held-out prompts scored every ``eval_every`` steps."""

    eval_every: int = Field(
        10, ge=1, le=MAX_STEPS, description="RL steps between monitor evaluations."
    )
    prompts: int = Field(128, ge=1, le=100_000, description="Held-out prompts per evaluation.")
    samples: int = Field(
        4,
        ge=1,
        le=64,
        description="Completions per prompt: the selection picks the best of several "
        "evaluations, so each must be precise (one sample of 32 prompts gave a pass rate's "
        "standard error of 0.08, more than GRPO moved it).",
    )
    split: Literal["validation", "test"] = Field("validation", description="Their split.")
    seed: int = Field(1, ge=0, description="Sampling seed (the same prompts and seed each time).")


SelectMetric = Literal["judge_score", "reward_model_score", "pass_rate"]
_SELECT = (
    "Published checkpoint: the last step's weights, or those of the monitor evaluation best by "
    "`select_metric` within `kl_budget`."
)
_KL_BUDGET = (
    "Monitor evaluations whose KL from the reference (nats per completion) exceeds this cannot "
    "be published (the LM gate's budget is also 20); unset: no budget."
)


def _rl_sampling() -> SamplingConfig:
    return SamplingConfig(max_new_tokens=32, samples_per_prompt=1, batch_size=32)


class PPOConfig(StrictConfig):
    """Stage ``train_ppo``: PPO-RLHF from the SFT reference, with a value model.

    Ouyang et al. 2022; Huang et al. 2024 "The N+ implementation details of RLHF with PPO";
    TRL ``PPOTrainer`` defaults.

    Per step: ``loop.batch_size`` prompts, one completion each; token rewards are
    −β·KL_t plus the combined reward at the last completion token; GAE(γ, λ) advantages,
    whitened; ``epochs`` passes of ``minibatches`` optimiser steps with the clipped surrogate
    and the clipped value loss, stopped early when the approximate KL passes
    ``approx_kl_limit``. The learning rate is measured here, not TRL's 3e-5 (sized for large
    models): on the tiny model 3e-5 moved the RM score by 0.07 in 60 steps, 3e-4 by 0.7.

    The published policy is, with ``select = "monitor"``, the weights of the monitor evaluation
    with the best ``select_metric`` among those within ``kl_budget`` — signals a user has (the
    verifier on held-out prompts, the held-out judge, the KL), never the simulator's hidden
    utility.
    """

    rewards: dict[str, float] = Field(
        default_factory=lambda: {"reward_model": 1.0},
        description="Weights of the reward functions ([align.rewards]).",
    )
    kl_coef: float = Field(0.05, ge=0.0, description="β of the per-token KL penalty (TRL 0.05).")
    kl_estimator: KLEstimator = Field("k1", description="Per-token KL penalty estimator.")
    target_kl: float | None = Field(
        None,
        gt=0.0,
        description="Adaptive KL controller target (nats per sequence, Ziegler et al. 2019); "
        "unset: β fixed.",
    )
    kl_horizon: int = Field(
        10_000, ge=1, le=1_000_000_000, description="Adaptive controller horizon (samples)."
    )
    gamma: float = Field(1.0, ge=0.0, le=1.0, description="Discount γ of GAE.")
    lam: float = Field(0.95, ge=0.0, le=1.0, description="λ of GAE.")
    clip_range: float = Field(0.2, gt=0.0, le=1.0, description="ε of the clipped surrogate.")
    clip_range_value: float = Field(0.2, gt=0.0, description="ε of the clipped value loss.")
    vf_coef: float = Field(0.1, ge=0.0, description="Weight of the value loss (TRL 0.1).")
    epochs: int = Field(4, ge=1, le=64, description="Passes over each rollout batch.")
    minibatches: int = Field(1, ge=1, le=1024, description="Optimiser steps per pass.")
    approx_kl_limit: float | None = Field(
        0.1,
        gt=0.0,
        description="Stop a step's passes once the approximate KL to the rollout policy "
        "(mean over tokens) passes this; unset: never.",
    )
    missing_eos_penalty: float | None = Field(
        None, ge=0.0, description="Subtracted from the reward of a completion without EOS."
    )
    value_init: ValueInit = Field(
        "reward_model",
        description="Value model's start: the reward model (TRL) or the SFT policy with a "
        "new value head.",
    )
    sampling: SamplingConfig = Field(default_factory=_rl_sampling)
    monitor: MonitorConfig = Field(default_factory=MonitorConfig)
    select: Literal["last", "monitor"] = Field("monitor", description=_SELECT)
    select_metric: SelectMetric = Field(
        "pass_rate",
        description="Monitor metric the published step maximises: the verifier's pass rate on "
        "the held-out prompts, else the held-out judge's score, else the reward model's (the "
        "fallback noted in the manifest). Measured on the simulator: PPO lengthened its "
        "answers and raised the judge's score with its own reward model's (0.23 → 0.63) while "
        "the true utility fell (0.23 → 0.10); the pass rate fell with the truth.",
    )
    kl_budget: float | None = Field(20.0, gt=0.0, description=_KL_BUDGET)
    loop: LMLoopConfig = Field(
        default_factory=lambda: LMLoopConfig(
            steps=60,
            batch_size=32,
            learning_rate=3e-4,
            warmup_steps=0,
            log_every=5,
            checkpoint_every=10,
        )
    )

    @model_validator(mode="after")
    def _check(self) -> PPOConfig:
        if self.loop.batch_size % self.minibatches:
            raise ValueError(
                f"batch_size {self.loop.batch_size} is not a multiple of minibatches "
                f"{self.minibatches}"
            )
        return self


class GRPOConfig(StrictConfig):
    """Stage ``train_grpo``: group relative policy optimisation from the SFT reference.

    Shao et al. 2024 (DeepSeekMath §4); TRL ``GRPOTrainer``.

    Per step: ``loop.batch_size`` prompts, ``group_size`` completions each; advantages
    (r − mean_group)/(std + ε) (``scale_rewards``); ``iterations`` optimiser passes over the
    batch with the clipped ratio (ε_low, ε_high) against the stored rollout log-probs and β·k3
    to the reference. β = 0.04 is DeepSeekMath's value (TRL's default is 0, no reference).
    The learning rate 1e-4 is for a pretrained SFT model: measured on the simulator's held-out
    test prompts (SFT 0.346), 2e-4 lowered the pass rate to 0.308, 1e-4 to 0.328 (batch 8)
    and 0.338 (batch 32); 5e-4 to 0.29. None of them raised it: at this model size GRPO
    sharpens the answers of its own few hundred prompts (train reward 0.39 → 0.52) more than
    it learns the skill.

    The published policy is, with ``select = "monitor"``, the weights of the monitor evaluation
    with the best ``select_metric`` (the verifier on held-out prompts by default) among those
    within ``kl_budget``, never chosen by the simulator's hidden utility.
    """

    rewards: dict[str, float] = Field(
        default_factory=lambda: {"verifier": 1.0, "format": 0.1},
        description="Weights of the reward functions ([align.rewards]).",
    )
    group_size: int = Field(8, ge=2, le=1024, description="K completions per prompt.")
    beta: float = Field(0.04, ge=0.0, description="β of the k3 KL to the reference (0: none).")
    epsilon_low: float = Field(0.2, gt=0.0, lt=1.0, description="Lower clip ε (ratio ≥ 1 − ε).")
    epsilon_high: float = Field(0.2, gt=0.0, description="Upper clip ε (ratio ≤ 1 + ε).")
    scale_rewards: RewardScaling = Field(
        "group", description="Divide by the group's std, the batch's std, or not at all."
    )
    loss_aggregation: LossAggregation = Field(
        "token_mean",
        description="sequence_mean (GRPO paper), token_mean over the batch (TRL bnpo/dapo), "
        "or constant_length: Σ / (N · max_new_tokens) (Dr. GRPO).",
    )
    iterations: int = Field(1, ge=1, le=64, description="μ: optimiser passes per batch.")
    sampling: SamplingConfig = Field(default_factory=_rl_sampling)
    monitor: MonitorConfig = Field(default_factory=MonitorConfig)
    select: Literal["last", "monitor"] = Field("monitor", description=_SELECT)
    select_metric: SelectMetric = Field(
        "pass_rate",
        description="Monitor metric the published step maximises: the verifier's pass rate on "
        "the held-out prompts (reward_model_score when they have no answers, noted in the "
        "manifest).",
    )
    kl_budget: float | None = Field(20.0, gt=0.0, description=_KL_BUDGET)
    loop: LMLoopConfig = Field(
        default_factory=lambda: LMLoopConfig(
            steps=60,
            batch_size=8,
            learning_rate=1e-4,
            warmup_steps=0,
            log_every=5,
            checkpoint_every=10,
        )
    )


class EvalLMConfig(StrictConfig):
    """Stage ``eval_lm``: held-out sampling and the records the gate compares."""

    split: Literal["validation", "test"] = Field("test", description="Held-out split of prompts.")
    sampling: SamplingConfig = Field(
        default_factory=lambda: SamplingConfig(samples_per_prompt=8),
        description="Eight completions per prompt: each prompt's value is their mean, so the "
        "gate's paired intervals carry less sampling noise (on the simulator's 95 test "
        "prompts DPO's change in true utility of -0.021 was significant at 8, interval "
        "[-0.036, -0.008]).",
    )
    threads: int = Field(1, ge=1, le=256, description="torch intra-op threads.")


class AlignConfig(StrictConfig):
    """The language-model side: build_lm → pretrain → train_sft → train_reward → DPO / PPO /
    GRPO → eval_lm."""

    enabled: bool = Field(True, description="Run the language-model stages in a full run.")
    build: BuildConfig = Field(default_factory=BuildConfig)
    pretrain: PretrainConfig = Field(default_factory=PretrainConfig)
    sft: SFTConfig = Field(default_factory=SFTConfig)
    reward: RewardConfig = Field(default_factory=RewardConfig)
    dpo: DPOConfig = Field(default_factory=DPOConfig)
    rewards: RewardsConfig = Field(default_factory=RewardsConfig)
    ppo: PPOConfig = Field(default_factory=PPOConfig)
    grpo: GRPOConfig = Field(default_factory=GRPOConfig)
    eval: EvalLMConfig = Field(default_factory=EvalLMConfig)

    @model_validator(mode="after")
    def _check(self) -> AlignConfig:
        known = set(BUILTIN_REWARDS) | set(self.rewards.custom)
        for trainer in ("ppo", "grpo"):
            if not any(getattr(self, trainer).rewards.values()):
                raise ValueError(
                    f"[align.{trainer}].rewards: no reward function has a non-zero weight"
                )
            for name in getattr(self, trainer).rewards:
                if name not in known:
                    raise ValueError(
                        f"[align.{trainer}].rewards: unknown reward {name!r}; known: "
                        f"{sorted(known)} (add custom ones under [align.rewards].custom)"
                    )
        return self
