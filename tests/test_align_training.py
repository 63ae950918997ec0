"""The alignment models and training loop against independent computations.

Every model here is tiny (width 32, 2 layers, 64 tokens of context, a 300-entry BPE trained on
a handful of strings), so each forward pass is milliseconds. The answers come from a second,
deliberately naive computation: one unpadded sequence at a time through ``model(...)``, the
loss written out by hand, a run never interrupted, or plain transformers in a fresh process.
"""

from __future__ import annotations

import copy
import json
import math
import os
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.optim.optimizer import register_optimizer_step_pre_hook
from transformers import AutoModelForSequenceClassification

from evals.lm import pairwise_metrics, reward_records
from models.alignment.config import (
    DPOConfig,
    LMLoopConfig,
    ModelConfig,
    RewardConfig,
    TokenizerConfig,
)
from models.alignment.data import (
    Example,
    SequenceBatch,
    SkipReport,
    encode_completion,
    encode_examples,
    encode_pairs,
    encode_prompt,
    pack_examples,
    pad_examples,
    pair_rows,
    pair_sequences,
)
from models.alignment.factory import (
    ModelLoadError,
    build_causal_lm,
    build_tokenizer,
    load_causal_lm,
    load_reward_model,
    load_tokenizer,
)
from models.alignment.loop import (
    batch_indices,
    learning_rate_at,
    train_loop,
)
from models.alignment.sequences import completion_logps, sequence_scores
from models.alignment.trainers import (
    GAUGE_KEY,
    DPOBatch,
    PairBatch,
    dpo_batch_loss,
    fit_gauge,
    gauged,
    reference_logps,
    reward_batch_loss,
    score_examples,
    set_gauge,
    sft_batch_loss,
    train_dpo,
    train_reward_model,
    train_sft,
)
from models.errors import DivergenceError
from models.state import load_state, save_state

PROMPTS = [
    "What is 2 + 2?",
    "Name a colour.",
    "Say hello politely.",
    "Is the sky blue?",
    "Count to three.",
    "Spell cat.",
    "What comes after Monday?",
    "Give a fruit.",
]
CHOSEN = [
    "4",
    "Blue.",
    "Hello, nice to meet you.",
    "Yes, usually.",
    "1, 2, 3",
    "c-a-t",
    "Tuesday",
    "An apple.",
]
REJECTED = ["5", "Loud.", "hey", "No.", "1, 3", "k-a-t", "Friday", "A rock."]
UNICODE = ["café naïve", "a → b", "🙂 ok 🚀", "  two  spaces\tand a tab\n", "日本語", "a , b ."]
TINY = {"hidden_size": 32, "layers": 2, "heads": 2, "context_length": 64}


def model_config(family: str = "llama", seed: int = 0) -> ModelConfig:
    return ModelConfig(family=family, seed=seed, **TINY)


@pytest.fixture(scope="module")
def tokenizer():
    return build_tokenizer(PROMPTS + CHOSEN + REJECTED, TokenizerConfig(kind="bpe", vocab_size=300))


@pytest.fixture(scope="module")
def examples(tokenizer) -> list[Example]:
    ids = [f"ex{i}" for i in range(len(PROMPTS))]
    encoded, kept = encode_examples(tokenizer, PROMPTS, CHOSEN, ids, 64, SkipReport())
    assert kept == list(range(len(PROMPTS)))
    return encoded


@pytest.fixture(scope="module")
def pairs(tokenizer):
    ids = [f"p{i}" for i in range(len(PROMPTS))]
    encoded, kept = encode_pairs(tokenizer, PROMPTS, CHOSEN, REJECTED, ids, 64, SkipReport())
    assert len(encoded) == len(PROMPTS)
    return encoded


@pytest.fixture(scope="module")
def checkpoints(tokenizer, tmp_path_factory) -> Path:
    """llama/ and gpt2/: factory causal LMs saved with their tokenizer."""
    root = tmp_path_factory.mktemp("lm")
    for family in ("llama", "gpt2"):
        model = build_causal_lm(model_config(family), tokenizer)
        model.save_pretrained(root / family)
        tokenizer.save_pretrained(root / family)
    return root


@pytest.fixture(scope="module")
def reward_model(checkpoints):
    """A llama sequence classifier started from the causal checkpoint (a fresh score head)."""
    torch.manual_seed(0)
    return load_reward_model(checkpoints / "llama")


def one_sequence(example: Example) -> torch.Tensor:
    return torch.tensor([example.prompt_ids + example.completion_ids])


@torch.no_grad()
def completion_token_logps(model, example: Example) -> torch.Tensor:
    """log p(y_t | x, y_<t) for each completion token (EOS included), from the model's logits on
    this one unpadded sequence with default positions: the naive reference."""
    ids = one_sequence(example)[0]
    logp = torch.log_softmax(model(input_ids=ids[None]).logits[0].float(), dim=-1)
    start = len(example.prompt_ids)
    return torch.stack([logp[t - 1, ids[t]] for t in range(start, len(ids))])


def with_padding(batch: SequenceBatch, pad_id: int, rows: int, columns: int) -> SequenceBatch:
    """``batch`` with ``rows`` all-padding rows and ``columns`` padding columns appended."""

    def grow(x: torch.Tensor, fill) -> torch.Tensor:
        x = torch.cat([x, torch.full((x.shape[0], columns), fill, dtype=x.dtype)], dim=1)
        return torch.cat([x, torch.full((rows, x.shape[1]), fill, dtype=x.dtype)], dim=0)

    return replace(
        batch,
        input_ids=grow(batch.input_ids, pad_id),
        attention_mask=None if batch.attention_mask is None else grow(batch.attention_mask, 0),
        completion_mask=grow(batch.completion_mask, False),
        position_ids=grow(batch.position_ids, 0),
        segment_ids=grow(batch.segment_ids, -1),
        predictors=grow(batch.predictors, -1),
    )


def layouts(examples, pad_id: int) -> dict[str, SequenceBatch]:
    packed = pack_examples(examples, pad_id, 64)
    assert packed.input_ids.shape[0] < len(examples)  # several sequences do share a row
    return {
        "right": pad_examples(examples, pad_id, "right"),
        "left": pad_examples(examples, pad_id, "left"),
        "packed": packed,
    }


# ---- 7. tokenizer ----------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["bpe", "char"])
def test_every_string_round_trips_exactly(kind, tmp_path):
    """Byte-level: any string, seen in training or not (accents, arrows, emoji, CJK, runs of
    whitespace, " ," that a "clean-up" would eat), decodes back to itself, before and after
    save_pretrained/load_tokenizer."""
    tok = build_tokenizer(PROMPTS + CHOSEN, TokenizerConfig(kind=kind, vocab_size=300))
    tok.save_pretrained(tmp_path)
    loaded = load_tokenizer(tmp_path)
    for t in (tok, loaded):
        for s in UNICODE + PROMPTS + ["é", "→", "🙂"]:
            ids = t(s, add_special_tokens=False)["input_ids"]
            assert t.decode(ids) == s
            with_bos = t(s)["input_ids"]
            assert with_bos == [t.bos_token_id, *ids]
            assert t.decode(with_bos, skip_special_tokens=True) == s


def test_char_tokenizer_is_one_token_per_byte():
    """kind="char": the 256 bytes plus <pad>, <s>, </s> = 259 entries and no merges, so a
    string costs exactly its UTF-8 length ("é" 2 tokens, "→" 3, "🙂" 4)."""
    tok = build_tokenizer(PROMPTS * 20, TokenizerConfig(kind="char"))
    assert len(tok) == 259
    for s, n in [("é", 2), ("→", 3), ("🙂", 4), ("What is 2 + 2?", 14)]:
        assert len(tok(s, add_special_tokens=False)["input_ids"]) == n == len(s.encode())
    specials = {tok.pad_token_id, tok.bos_token_id, tok.eos_token_id}
    assert len(specials) == 3
    assert (tok.pad_token, tok.bos_token, tok.eos_token) == ("<pad>", "<s>", "</s>")


def test_bpe_tokenizer_merges_and_keeps_specials_distinct(tokenizer):
    """The BPE stays within vocab_size, learns merges (fewer tokens than bytes on its training
    text) and has three distinct special ids."""
    assert 259 < len(tokenizer) <= 300
    text = "Hello, nice to meet you."
    assert len(tokenizer(text, add_special_tokens=False)["input_ids"]) < len(text.encode())
    assert len({tokenizer.pad_token_id, tokenizer.bos_token_id, tokenizer.eos_token_id}) == 3


# ---- 9. bad input ----------------------------------------------------------------------------
def test_encode_examples_skips_with_counted_reasons_and_never_truncates(tokenizer):
    """Empty (or whitespace-only) prompts and completions and over-long examples are skipped
    and counted; every kept example is the full prompt + completion, not a cut-down one."""
    long = "word " * 40
    prompts = ["Hi", "   ", "Hi", "Hi", long, "Name a colour."]
    completions = ["ok", "ok", "", " \n\t", "ok", "Blue."]
    ids = ["good", "blank_prompt", "no_completion", "ws_completion", "too_long", "good2"]
    report = SkipReport()
    kept_examples, kept = encode_examples(tokenizer, prompts, completions, ids, 64, report)
    assert kept == [0, 5]
    assert report.counts == {"empty_prompt": 1, "empty_completion": 2, "too_long": 1}
    assert report.to_dict()["total"] == 4
    assert report.examples["empty_completion"] == ["no_completion", "ws_completion"]
    for e, i in zip(kept_examples, kept, strict=True):
        assert e.prompt_ids == encode_prompt(tokenizer, prompts[i])
        assert e.completion_ids == encode_completion(tokenizer, completions[i])
        assert e.prompt_ids[0] == tokenizer.bos_token_id
        assert e.completion_ids[-1] == tokenizer.eos_token_id
        text = tokenizer.decode(e.prompt_ids + e.completion_ids, skip_special_tokens=True)
        assert text == prompts[i] + "\n" + completions[i]


def test_too_long_is_strictly_beyond_the_context(tokenizer):
    """An example of exactly max_length tokens is kept; one token less of room skips it."""
    example = Example(encode_prompt(tokenizer, "Hi"), encode_completion(tokenizer, "ok"))
    n = len(example)
    for limit, kept_count in [(n, 1), (n - 1, 0)]:
        report = SkipReport()
        kept, _ = encode_examples(tokenizer, ["Hi"], ["ok"], ["x"], limit, report)
        assert len(kept) == kept_count
        assert report.counts.get("too_long", 0) == 1 - kept_count


def test_encode_pairs_skips_pairs_without_a_preference(tokenizer):
    """chosen == rejected carries no preference; either side empty or too long skips the pair
    under that side's reason. Sides that differ only in case or whitespace are kept."""
    long = "word " * 40
    prompts = ["Q"] * 7
    chosen = ["yes", "a b", "yes", "", "yes", "yes", "Yes"]
    rejected = ["yes", " a\n b  ", "no", "no", "  ", long, "yes"]
    ids = [f"p{i}" for i in range(7)]
    report = SkipReport()
    kept_pairs, kept = encode_pairs(tokenizer, prompts, chosen, rejected, ids, 64, report)
    assert kept == [1, 2, 6]  # "Yes" vs "yes" is a real difference
    assert report.counts == {"chosen_equals_rejected": 1, "empty_completion": 2, "too_long": 1}
    assert report.examples["chosen_equals_rejected"] == ["p0"]
    assert kept_pairs[1].chosen.completion_ids == encode_completion(tokenizer, "yes")
    assert kept_pairs[1].rejected.completion_ids == encode_completion(tokenizer, "no")


@pytest.mark.parametrize(
    ("pair_equality", "kept_indices", "dropped"),
    [("exact", [0], ["ws"]), ("whitespace", [], ["trail", "ws"])],
)
def test_pairs_differing_only_in_whitespace_are_kept_unless_asked(
    tokenizer, pair_equality, kept_indices, dropped
):
    """Under ``exact`` (the default) "a" vs "a " is a preference, and its sides are two
    different token sequences (the byte-level tokenizer keeps the space), so the BT/DPO loss
    sees a difference; under ``whitespace`` it is dropped as chosen_equals_rejected.
    Identical strings are dropped under both."""
    report = SkipReport()
    pairs, kept = encode_pairs(
        tokenizer,
        ["Q", "Q"],
        ["a", "a b"],
        ["a ", "a b"],
        ["trail", "ws"],
        64,
        report,
        pair_equality=pair_equality,
    )
    assert kept == kept_indices
    assert report.counts == {"chosen_equals_rejected": len(dropped)}
    assert report.examples["chosen_equals_rejected"] == dropped
    if pairs:
        chosen, rejected = pairs[0].chosen.completion_ids, pairs[0].rejected.completion_ids
        assert chosen == encode_completion(tokenizer, "a")
        assert rejected == encode_completion(tokenizer, "a ")
        assert chosen != rejected
        assert tokenizer.decode(rejected[:-1]) == "a "


def test_pairs_whose_sides_encode_to_the_same_tokens_are_dropped(tokenizer):
    """A tokenizer that normalises whitespace (some base models' do) maps "a" and "a " to the
    same tokens: no loss can see a preference there, so the pair is chosen_equals_rejected
    even under ``exact``."""

    class CollapsingTokenizer:
        bos_token_id, eos_token_id = tokenizer.bos_token_id, tokenizer.eos_token_id

        def __call__(self, text: str, add_special_tokens: bool = False) -> dict:
            return tokenizer(" ".join(text.split()), add_special_tokens=add_special_tokens)

    report = SkipReport()
    pairs, kept = encode_pairs(
        CollapsingTokenizer(), ["Q", "Q"], ["a", "a"], ["a ", "b"], ["same", "differ"], 64, report
    )
    assert kept == [1]
    assert report.examples == {"chosen_equals_rejected": ["same"]}


def test_training_on_no_examples_is_a_clear_error(tokenizer):
    """Zero examples (e.g. every one skipped) stops before any optimiser is built."""
    model = build_causal_lm(model_config(), tokenizer)
    loop = LMLoopConfig(steps=2, batch_size=2)
    with pytest.raises(ValueError, match="sft: no training examples"):
        train_loop(model, 0, lambda idx: None, lambda b: (None, {}), loop, "sft")
    with pytest.raises(ValueError, match="no training examples"):
        train_sft(model, [], tokenizer.pad_token_id, loop)


# ---- 4. SFT masking and layouts --------------------------------------------------------------
@pytest.mark.parametrize("family", ["llama", "gpt2"])
def test_completion_logps_agree_across_layouts_and_with_one_sequence_at_a_time(
    family, tokenizer, examples
):
    """log π(y|x) is the sum over the completion tokens of the naive per-sequence log-probs,
    whether the batch is right-padded, left-padded or packed (atol 1e-4)."""
    model = build_causal_lm(model_config(family), tokenizer)
    expected = torch.stack([completion_token_logps(model, e).sum() for e in examples])
    with torch.no_grad():
        for name, batch in layouts(examples, tokenizer.pad_token_id).items():
            got = completion_logps(model, batch)
            assert torch.allclose(got, expected, atol=1e-4), name


@pytest.mark.parametrize("family", ["llama", "gpt2"])
def test_sft_loss_is_the_completion_token_mean_of_the_naive_nll(family, tokenizer, examples):
    """sft_batch_loss = Σ over all completion tokens of −log p / their count (a token mean over
    the batch), prompt tokens excluded; extra padding rows and columns change nothing."""
    model = build_causal_lm(model_config(family), tokenizer)
    per_token = [completion_token_logps(model, e) for e in examples]
    expected = -torch.cat(per_token).mean()
    n_tokens = sum(len(e.completion_ids) for e in examples)
    assert len(torch.cat(per_token)) == n_tokens
    # prompt tokens are not targets: the token mean over prompt + completion differs
    with torch.no_grad():
        all_tokens = []
        for e in examples:
            ids = one_sequence(e)[0]
            logp = torch.log_softmax(model(input_ids=ids[None]).logits[0], -1)
            all_tokens += [logp[t - 1, ids[t]] for t in range(1, len(ids))]
    assert abs(-torch.stack(all_tokens).mean() - expected) > 1e-3
    pad = tokenizer.pad_token_id
    with torch.no_grad():
        for name, batch in layouts(examples, pad).items():
            for extra_rows, extra_columns in [(0, 0), (2, 0), (0, 5), (1, 3)]:
                loss, metrics = sft_batch_loss(
                    model, with_padding(batch, pad, extra_rows, extra_columns)
                )
                assert torch.isfinite(loss), (name, extra_rows, extra_columns)
                assert loss.item() == pytest.approx(expected.item(), abs=1e-4), name
                assert 0.0 <= metrics["mean_token_accuracy"].item() <= 1.0


def test_sft_token_accuracy_counts_argmax_hits_on_completion_tokens(tokenizer, examples):
    """mean_token_accuracy = (# completion targets where argmax = next token) / (# targets)."""
    model = build_causal_lm(model_config(), tokenizer)
    hits = total = 0
    with torch.no_grad():
        for e in examples:
            ids = one_sequence(e)[0]
            predicted = model(input_ids=ids[None]).logits[0].argmax(-1)
            for t in range(len(e.prompt_ids), len(ids)):
                hits += int(predicted[t - 1] == ids[t])
                total += 1
        _, metrics = sft_batch_loss(model, pack_examples(examples, tokenizer.pad_token_id, 64))
    assert metrics["mean_token_accuracy"].item() == pytest.approx(hits / total, abs=1e-6)


def test_sft_loss_conditions_on_the_prompt(tokenizer):
    """Masking the prompt out of the targets is not ignoring it: the same completion after a
    different prompt has a different loss."""
    model = build_causal_lm(model_config(), tokenizer)
    a, _ = encode_examples(tokenizer, ["Spell cat."], ["c-a-t"], ["a"], 64, SkipReport())
    b, _ = encode_examples(tokenizer, ["Count to three."], ["c-a-t"], ["b"], 64, SkipReport())
    assert a[0].completion_ids == b[0].completion_ids
    with torch.no_grad():
        la, _ = sft_batch_loss(model, pad_examples(a, tokenizer.pad_token_id))
        lb, _ = sft_batch_loss(model, pad_examples(b, tokenizer.pad_token_id))
    assert abs(la.item() - lb.item()) > 1e-4


# ---- 5. reward model reads the last real token -----------------------------------------------
@torch.no_grad()
def naive_score(model, example: Example) -> float:
    """The score head on the hidden state of this one unpadded sequence's last token (EOS)."""
    hidden = model.base_model(input_ids=one_sequence(example)).last_hidden_state
    return float(model.score(hidden[0, -1])[0])


@pytest.mark.parametrize("family", ["llama", "gpt2"])
def test_sequence_scores_read_the_last_real_token_in_every_layout(
    family, checkpoints, tokenizer, examples
):
    """Left padding, right padding and packing all score each sequence at its own EOS."""
    reward_model = load_reward_model(checkpoints / family)
    expected = torch.tensor([naive_score(reward_model, e) for e in examples])
    with torch.no_grad():
        for name, batch in layouts(examples, tokenizer.pad_token_id).items():
            got = sequence_scores(reward_model, batch)
            assert torch.allclose(got, expected, atol=1e-4), name
            extra = sequence_scores(reward_model, with_padding(batch, tokenizer.pad_token_id, 1, 4))
            assert torch.allclose(extra, expected, atol=1e-4), name


def test_padding_with_eos_still_reads_the_eos_token(reward_model, tokenizer, examples):
    """A tokenizer with pad = EOS (what load_tokenizer does for one without a pad token): the
    layout, not a search for the pad id, says where each sequence ends. transformers' own
    forward, which takes the last non-pad token, would read the token before EOS instead."""
    eos = tokenizer.eos_token_id
    model = copy.deepcopy(reward_model)
    model.config.pad_token_id = eos
    expected = torch.tensor([naive_score(model, e) for e in examples])
    before_eos = torch.tensor(
        [naive_score(model, Example(e.prompt_ids, e.completion_ids[:-1])) for e in examples]
    )
    with torch.no_grad():
        for side in ("left", "right"):
            batch = pad_examples(examples, eos, side)
            assert torch.allclose(sequence_scores(model, batch), expected, atol=1e-4), side
        assert torch.allclose(
            sequence_scores(model, pack_examples(examples, eos, 64)), expected, atol=1e-4
        )
        batch = pad_examples(examples, eos, "right")
        native = model(input_ids=batch.input_ids, attention_mask=batch.attention_mask).logits[:, 0]
    assert torch.allclose(native, before_eos, atol=1e-4)
    assert not torch.allclose(native, expected, atol=1e-3)


def test_reward_batch_loss_is_bradley_terry_on_naive_scores(reward_model, pairs, tokenizer):
    """Chosen rows first, rejected after: the loss is −mean log σ(r_c − r_r) + c·mean(r_c + r_r)²
    of the per-sequence scores, and accuracy the share of pairs with r_c > r_r."""
    config = RewardConfig(center_coef=0.05)
    rc = torch.tensor([naive_score(reward_model, p.chosen) for p in pairs], dtype=torch.float64)
    rr = torch.tensor([naive_score(reward_model, p.rejected) for p in pairs], dtype=torch.float64)
    expected = -torch.log(torch.sigmoid(rc - rr)).mean() + 0.05 * ((rc + rr) ** 2).mean()
    batch = pack_examples(pair_sequences(pairs), tokenizer.pad_token_id, 64)
    with torch.no_grad():
        loss, metrics = reward_batch_loss(reward_model, PairBatch(batch, None), config)
    assert loss.item() == pytest.approx(expected.item(), abs=1e-5)
    assert metrics["accuracy"].item() == pytest.approx((rc > rr).double().mean().item())
    assert metrics["rewards/margins"].item() == pytest.approx((rc - rr).mean().item(), abs=1e-5)


# ---- 6. save → load --------------------------------------------------------------------------
TEXT = "Say hello politely.\nHello, nice to meet you. 🙂"


def test_saved_model_loads_back_with_identical_logits(checkpoints, tokenizer):
    """save_pretrained → load_causal_lm is exact: the same logits bit for bit."""
    ids = torch.tensor([tokenizer(TEXT)["input_ids"]])
    for family in ("llama", "gpt2"):
        original = build_causal_lm(model_config(family), tokenizer)
        loaded = load_causal_lm(checkpoints / family)
        assert not loaded.training
        with torch.no_grad():
            assert torch.equal(original(input_ids=ids).logits, loaded(input_ids=ids).logits)


def test_sharded_safetensors_load_and_pickled_weights_are_refused_unread(
    checkpoints, tokenizer, tmp_path, monkeypatch
):
    """A checkpoint saved in shards (model.safetensors.index.json) loads with the same logits;
    the same weights as a pickle (pytorch_model.bin) are refused by both loaders, naming the
    directory, before torch.load could unpickle anything."""
    ids = torch.tensor([tokenizer(TEXT)["input_ids"]])
    original = load_causal_lm(checkpoints / "llama")
    original.save_pretrained(tmp_path / "sharded", max_shard_size="20KB")
    assert (tmp_path / "sharded" / "model.safetensors.index.json").is_file()
    with torch.no_grad():
        expected = original(input_ids=ids).logits
        assert torch.equal(load_causal_lm(tmp_path / "sharded")(input_ids=ids).logits, expected)

    pickled = tmp_path / "pickled"
    original.config.save_pretrained(pickled)
    torch.save(original.state_dict(), pickled / "pytorch_model.bin")

    def refuse(*args, **kwargs):
        raise AssertionError("a pickle was read")

    monkeypatch.setattr(torch, "load", refuse)
    for load, what in ((load_causal_lm, "causal LM"), (load_reward_model, "model")):
        with pytest.raises(ModelLoadError) as exc:
            load(pickled)
        assert str(exc.value) == (
            f"{pickled}: the {what} checkpoint has only pytorch_model.bin (a pickle); rlpipe "
            "loads safetensors only: convert it with save_pretrained(..., "
            "safe_serialization=True)"
        )


def test_checkpoints_load_in_plain_transformers_without_rlpipe(checkpoints, tokenizer, tmp_path):
    """A fresh interpreter that imports only transformers (cwd outside the repository, no
    PYTHONPATH) loads the tokenizer and both causal LMs and gets the same token ids and
    logits; the reward model's config carries its gauge. Proof that a user needs no rlpipe."""
    pad = tokenizer.pad_token_id
    expected_ids = tokenizer(TEXT)["input_ids"]
    ids = torch.tensor([expected_ids])
    for family in ("llama", "gpt2"):
        model = load_causal_lm(checkpoints / family)
        with torch.no_grad():
            np.save(tmp_path / f"{family}_expected.npy", model(input_ids=ids).logits.numpy())
    # a reward model with a recorded gauge
    rm = load_reward_model(checkpoints / "llama")
    enc, _ = encode_examples(tokenizer, PROMPTS, CHOSEN, PROMPTS, 64, SkipReport())
    set_gauge(rm, fit_gauge(score_examples(rm, enc, pad)), reference="train/chosen")
    rm.save_pretrained(tmp_path / "reward")
    gauge = getattr(rm.config, GAUGE_KEY)
    script = textwrap.dedent(
        f"""
        import json, sys
        import numpy as np, torch
        from transformers import (
            AutoModelForCausalLM, AutoModelForSequenceClassification, AutoTokenizer)
        root = {str(checkpoints)!r}
        out = {{}}
        for family in ("llama", "gpt2"):
            tok = AutoTokenizer.from_pretrained(f"{{root}}/{{family}}")
            model = AutoModelForCausalLM.from_pretrained(f"{{root}}/{{family}}").eval()
            enc = tok({TEXT!r}, return_tensors="pt")
            with torch.no_grad():
                logits = model(input_ids=enc["input_ids"]).logits.numpy()
            expected = np.load(f"{{family}}_expected.npy")
            out[family] = {{
                "ids": enc["input_ids"][0].tolist(),
                "decoded": tok.decode(enc["input_ids"][0], skip_special_tokens=True),
                "max_abs_diff": float(np.abs(logits - expected).max()),
                "shape": list(logits.shape),
            }}
        rm = AutoModelForSequenceClassification.from_pretrained("reward")
        out["gauge"] = getattr(rm.config, {GAUGE_KEY!r}, None)
        out["rlpipe_modules"] = sorted(
            m for m in sys.modules if m.split(".")[0] in ("models", "pipeline", "evals", "rlpipe"))
        print(json.dumps(out))
        """
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1", TRANSFORMERS_VERBOSITY="error")
    done = subprocess.run(
        [sys.executable, "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["rlpipe_modules"] == []
    for family in ("llama", "gpt2"):
        assert out[family]["ids"] == expected_ids
        assert out[family]["decoded"] == TEXT
        assert out[family]["shape"] == [1, len(expected_ids), len(tokenizer)]
        assert out[family]["max_abs_diff"] < 1e-5
    assert out["gauge"] == pytest.approx(gauge)
    assert out["gauge"]["reference"] == "train/chosen"


def test_reward_model_keeps_its_gauge_and_gauged_scores_are_standardised(
    checkpoints, tokenizer, examples, tmp_path
):
    """fit_gauge = (mean, std) of the raw scores; after set_gauge + save_pretrained the
    reloaded model has the same head (same raw scores), the gauge in its config, and
    gauged(raw) has mean 0 and standard deviation 1 on the reference set."""
    pad = tokenizer.pad_token_id
    rm = load_reward_model(checkpoints / "llama")
    raw = score_examples(rm, examples, pad)
    naive = torch.tensor([naive_score(rm, e) for e in examples])
    assert torch.allclose(raw, naive, atol=1e-4)
    gauge = fit_gauge(raw)
    assert gauge["offset"] == pytest.approx(float(raw.mean()))
    assert gauge["scale"] == pytest.approx(float(raw.std()))
    assert torch.equal(gauged(rm, raw), raw)  # no gauge recorded yet: identity
    set_gauge(rm, gauge, reference="train/chosen")
    rm.save_pretrained(tmp_path / "rm")
    assert GAUGE_KEY in json.loads((tmp_path / "rm" / "config.json").read_text())
    for reloaded in (
        AutoModelForSequenceClassification.from_pretrained(tmp_path / "rm").eval(),
        load_reward_model(tmp_path / "rm"),
    ):
        assert getattr(reloaded.config, GAUGE_KEY) == {**gauge, "reference": "train/chosen"}
        again = score_examples(reloaded, examples, pad)
        assert torch.allclose(again, raw, atol=1e-6)
        standard = gauged(reloaded, again)
        assert standard.mean().item() == pytest.approx(0.0, abs=1e-5)
        assert standard.std().item() == pytest.approx(1.0, abs=1e-5)
    # constant scores have no spread to divide by: scale falls back to 1
    assert fit_gauge(torch.full((5,), 3.0)) == {"offset": 3.0, "scale": 1.0}


def test_bt_loss_and_ece_by_hand_on_the_raw_and_the_gauged_scale():
    """r_c = (2, 0.5, 1), r_r = (1, 1.5, −1): Δ = (1, −1, 2), accuracy ⅔, BT loss
    mean log(1 + e^−Δ) = (0.31326 + 1.31326 + 0.12693)/3 = 0.58448. With 2 bins the
    two-way ECE is |mean σ(|Δ|) − accuracy| = |0.78097 − ⅔| = 0.11431. The gauge
    (offset 0.5, scale 2) keeps the accuracy but halves Δ: BT loss
    (0.47408 + 0.97408 + 0.31326)/3 = 0.58714, ECE |0.65866 − ⅔| = 0.00801."""
    chosen, rejected = np.array([2.0, 0.5, 1.0]), np.array([1.0, 1.5, -1.0])
    raw = pairwise_metrics(chosen, rejected, n_bins=2)
    standard = pairwise_metrics((chosen - 0.5) / 2.0, (rejected - 0.5) / 2.0, n_bins=2)
    assert raw["accuracy"] == standard["accuracy"] == pytest.approx(2 / 3)
    assert raw["bt_loss"] == pytest.approx(0.584484, abs=1e-6)
    assert raw["ece"] == pytest.approx(0.114305, abs=1e-6)
    assert standard["bt_loss"] == pytest.approx(0.587139, abs=1e-6)
    assert standard["ece"] == pytest.approx(0.008008, abs=1e-6)


def test_reward_records_report_the_trained_scale_and_the_gauged_one(checkpoints, pairs):
    """With a known gauge (offset 0.3, scale 0.05) on the reward model, ``bt_loss`` is
    mean −log σ(r_c − r_r) of the raw scores (the scale BT trained) and ``bt_loss_gauged``
    the same of (r − 0.3)/0.05, written out here; both ECEs likewise (2 bins: |mean σ(|Δ|) −
    accuracy|); calibration.json's tables are keyed ``raw`` and ``gauged``."""
    rm = load_reward_model(checkpoints / "llama")
    pad = rm.config.pad_token_id
    scores = score_examples(rm, [s for p in pairs for s in (p.chosen, p.rejected)], pad)
    delta = (scores[0::2] - scores[1::2]).double().numpy()
    set_gauge(rm, {"offset": 0.3, "scale": 0.05}, reference="test")
    records, calibration = reward_records(rm, pairs, pad, n_bins=2)
    value = {r.name: r.value for r in records}

    def by_hand(d: np.ndarray) -> tuple[float, float]:
        bt = np.mean([math.log1p(math.exp(-x)) for x in d])
        accuracy = np.mean(d > 0)
        return bt, abs(np.mean(1 / (1 + np.exp(-np.abs(d)))) - accuracy)

    (bt, ece), (bt_gauged, ece_gauged) = by_hand(delta), by_hand(delta / 0.05)
    assert value["bt_loss"] == pytest.approx(bt, abs=1e-5)
    assert value["calibration_ece"] == pytest.approx(ece, abs=1e-5)
    assert value["bt_loss_gauged"] == pytest.approx(bt_gauged, abs=1e-5)
    assert value["calibration_ece_gauged"] == pytest.approx(ece_gauged, abs=1e-5)
    assert abs(value["bt_loss"] - value["bt_loss_gauged"]) > 1e-3  # scale ≠ 1
    assert calibration["raw"]["ece"] == value["calibration_ece"]
    assert calibration["gauged"]["ece"] == value["calibration_ece_gauged"]
    assert calibration["gauged"]["gauge"] == {"offset": 0.3, "scale": 0.05, "reference": "test"}
    assert sum(calibration["raw"]["reliability"]["count"]) == 2 * len(pairs)


# ---- 8. the loop -----------------------------------------------------------------------------
def test_learning_rate_schedule_hand_values():
    """η = 1e-3, W = 10 warm-up steps, S = 110: warm-up η·s/W; after it p = (s − W − 1)/(S − W),
    so s = 61 is the midpoint (cosine ½(1 + cos π/2) = ½, linear 1 − ½), s = 36 is p = ¼, s = 11
    runs at the full η and the last step s = 110 at p = 0.99, still above 0."""
    base = {"steps": 110, "warmup_steps": 10, "learning_rate": 1e-3}
    cosine = LMLoopConfig(**base, schedule="cosine")
    for step, lr in [(1, 1e-4), (5, 5e-4), (10, 1e-3)]:
        for schedule in ("cosine", "linear", "constant"):
            cfg = LMLoopConfig(**base, schedule=schedule)
            assert learning_rate_at(step, cfg) == pytest.approx(lr, rel=1e-12)
    assert learning_rate_at(61, cosine) == pytest.approx(5e-4, rel=1e-12)
    assert learning_rate_at(36, cosine) == pytest.approx(0.5e-3 * (1 + math.cos(math.pi / 4)))
    assert learning_rate_at(11, cosine) == pytest.approx(1e-3, rel=1e-12)
    assert learning_rate_at(110, cosine) == pytest.approx(0.5e-3 * (1 + math.cos(0.99 * math.pi)))
    linear = LMLoopConfig(**base, schedule="linear")
    assert learning_rate_at(61, linear) == pytest.approx(5e-4, rel=1e-12)
    assert learning_rate_at(36, linear) == pytest.approx(7.5e-4, rel=1e-12)
    constant = LMLoopConfig(**base, schedule="constant")
    assert learning_rate_at(60, constant) == learning_rate_at(110, constant) == 1e-3
    no_warmup = LMLoopConfig(steps=5, warmup_steps=0, learning_rate=1e-3, schedule="linear")
    assert [learning_rate_at(s, no_warmup) for s in range(1, 6)] == pytest.approx(
        [1e-3, 8e-4, 6e-4, 4e-4, 2e-4]
    )


def test_batch_indices_cover_each_epoch_once_and_depend_only_on_the_step():
    """n = 10, B = 3: steps 1..10 give 30 indices, each run of 10 a permutation of range(10)
    (batches straddle epoch boundaries); any step recomputed alone, or in any order, is the
    same; another seed gives another order."""
    n, b = 10, 3
    stream = [i for s in range(1, 11) for i in batch_indices(s, n, b, seed=7)]
    for epoch in range(3):
        assert sorted(stream[epoch * n : (epoch + 1) * n]) == list(range(n))
    assert stream[:n] != stream[n : 2 * n]  # each epoch reshuffled
    backwards = {s: batch_indices(s, n, b, seed=7) for s in range(10, 0, -1)}
    assert [i for s in range(1, 11) for i in backwards[s]] == stream
    assert batch_indices(4, n, b, seed=7) == stream[9:12]
    assert [i for s in range(1, 11) for i in batch_indices(s, n, b, seed=8)] != stream
    # a batch larger than the data set spans several epochs, each still a permutation
    big = batch_indices(1, 4, 10, seed=0)
    assert sorted(big[:4]) == sorted(big[4:8]) == [0, 1, 2, 3]


class Killed(Exception):
    """Stands in for SIGKILL at a chosen step."""


def sft_run(tokenizer, examples, loop, resume_dir=None, metrics=None, kill_at=None):
    """SFT through train_loop from the seeded factory model; the loss function raises on its
    ``kill_at``-th call (grad_accum 1: at step kill_at, before that step's update)."""
    model = build_causal_lm(model_config(), tokenizer)
    pad = tokenizer.pad_token_id
    calls = 0

    def loss_fn(batch):
        nonlocal calls
        calls += 1
        if calls == kill_at:
            raise Killed
        return sft_batch_loss(model, batch)

    def make_batch(idx):
        return pack_examples([examples[i] for i in idx], pad, 64)

    train_loop(model, len(examples), make_batch, loss_fn, loop, "sft", metrics, resume_dir)
    return model


def assert_same_weights(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for key in sa:
        assert torch.equal(sa[key], sb[key]), key


def test_killed_and_resumed_sft_ends_bit_identical_to_an_unbroken_run(
    tokenizer, examples, tmp_path
):
    """7 steps, a checkpoint every 2, metrics every 3. Killed during step 4 (checkpoint 2, the
    step-3 line already written and to be redone), then during step 6 (checkpoint 4, in the
    middle of a logging window), then run to the end: the weights equal an uninterrupted run's
    bit for bit and metrics.jsonl is the same file, no line missing, doubled or changed."""
    loop = LMLoopConfig(
        steps=7,
        batch_size=3,
        learning_rate=1e-2,
        warmup_steps=2,
        log_every=3,
        checkpoint_every=2,
        pack_tokens=64,
    )
    unbroken = sft_run(tokenizer, examples, loop, tmp_path / "a" / "state", tmp_path / "a.jsonl")
    state, metrics = tmp_path / "b" / "state", tmp_path / "b.jsonl"
    step_of = lambda: json.loads((state / "training_state.json").read_text())["step"]  # noqa: E731
    with pytest.raises(Killed):
        sft_run(tokenizer, examples, loop, state, metrics, kill_at=4)
    assert step_of() == 2
    working = state.with_name(state.name + ".metrics.jsonl")  # kept with the checkpoint
    assert [json.loads(x)["step"] for x in working.read_text().splitlines()] == [3]
    assert not metrics.exists()  # written when training ends
    with pytest.raises(Killed):
        sft_run(tokenizer, examples, loop, state, metrics, kill_at=4)  # resumed at 2 → step 6
    assert step_of() == 4
    resumed = sft_run(tokenizer, examples, loop, state, metrics)
    assert_same_weights(resumed, unbroken)
    lines = (tmp_path / "a.jsonl").read_text()
    assert [json.loads(x)["step"] for x in lines.splitlines()] == [3, 6, 7]
    assert metrics.read_text() == lines
    # and training did move the weights
    fresh = build_causal_lm(model_config(), tokenizer)
    assert not torch.equal(
        fresh.state_dict()["lm_head.weight"], unbroken.state_dict()["lm_head.weight"]
    )


def test_a_checkpoint_from_another_configuration_is_not_resumed(tokenizer, examples, tmp_path):
    """Killed at step 4 under η = 1e-2, re-run under η = 5e-3: the old state is ignored, so the
    result equals a fresh run under the new configuration (never a splice of the two)."""
    common = dict(steps=5, batch_size=3, warmup_steps=0, checkpoint_every=2, pack_tokens=64)
    first = LMLoopConfig(**common, learning_rate=1e-2)
    second = LMLoopConfig(**common, learning_rate=5e-3)
    state = tmp_path / "state"
    with pytest.raises(Killed):
        sft_run(tokenizer, examples, first, state, kill_at=4)
    resumed = sft_run(tokenizer, examples, second, state)
    assert_same_weights(resumed, sft_run(tokenizer, examples, second))


def test_a_kill_between_the_two_renames_leaves_a_loadable_state(tmp_path):
    """save_state swaps directories with two renames; killed between them only ``.old``
    exists, and load_state reads it. A half-written ``.tmp`` is never read."""
    state = tmp_path / "state"
    save_state(state, {"w.safetensors": {"x": torch.arange(3.0)}}, {"step": 2})
    save_state(state, {"w.safetensors": {"x": torch.arange(3.0) + 1}}, {"step": 4})
    assert not state.with_name("state.old").exists()
    files, meta = load_state(state, ("w.safetensors",))
    assert meta == {"step": 4} and torch.equal(files["w.safetensors"]["x"], torch.arange(3.0) + 1)
    state.rename(state.with_name("state.old"))  # the instant between the renames
    state.with_name("state.tmp").mkdir()  # and a fresh state not yet complete
    files, meta = load_state(state, ("w.safetensors",))
    assert meta == {"step": 4}
    assert load_state(tmp_path / "never", ("w.safetensors",)) is None


def test_same_seed_same_weights_other_seed_other_weights(tokenizer, examples):
    """Training is a pure function of the seed: two runs agree bit for bit; a different loop
    seed (a different data order) does not."""
    loop = LMLoopConfig(steps=3, batch_size=2, learning_rate=1e-2, warmup_steps=0)
    pad = tokenizer.pad_token_id
    runs = []
    for seed in (0, 0, 1):
        model = build_causal_lm(model_config(), tokenizer)
        train_sft(model, examples, pad, loop.model_copy(update={"seed": seed}))
        runs.append(model)
    assert_same_weights(runs[0], runs[1])
    key = "model.embed_tokens.weight"
    assert not torch.equal(runs[0].state_dict()[key], runs[2].state_dict()[key])


def capture_grads(run) -> tuple[list[torch.Tensor], object]:
    """The gradients the optimiser steps with (clipping off), via a global step pre-hook."""
    grads: list[torch.Tensor] = []

    def hook(optimizer, args, kwargs):
        for group in optimizer.param_groups:
            grads.extend(p.grad.detach().clone() for p in group["params"])

    handle = register_optimizer_step_pre_hook(hook)
    try:
        result = run()
    finally:
        handle.remove()
    return grads, result


def test_grad_accumulation_equals_one_big_batch_for_the_reward_loss(reward_model, pairs, tokenizer):
    """The BT loss is a mean over pairs, so 2 micro-batches of 4 pairs, each loss halved,
    give the gradient of one batch of 8 (to 1e-6), and the same logged loss."""
    margins = [0.5, 0.0, 1.0, 0.2, 0.0, 0.3, 0.1, 0.0]
    results = {}
    for accum in (1, 2):
        model = copy.deepcopy(reward_model)
        loop = LMLoopConfig(
            steps=1,
            batch_size=8,
            grad_accum=accum,
            warmup_steps=0,
            schedule="constant",
            max_grad_norm=1e9,
        )
        config = RewardConfig(margin=True, center_coef=0.01, loop=loop)
        results[accum] = capture_grads(
            lambda model=model, config=config: train_reward_model(
                model, pairs, margins, tokenizer.pad_token_id, config
            )
        )
    (g1, r1), (g2, r2) = results[1], results[2]
    assert len(g1) == len(g2) > 0
    assert max((a - b).abs().max().item() for a, b in zip(g1, g2, strict=True)) < 1e-6
    assert sum(float(g.abs().sum()) for g in g1) > 1e-3  # not vacuously zero
    assert r1.last_metrics["loss"] == pytest.approx(r2.last_metrics["loss"], abs=1e-6)
    assert r1.last_metrics["grad_norm"] == pytest.approx(r2.last_metrics["grad_norm"], abs=1e-6)


def test_nan_or_runaway_loss_stops_with_a_message_naming_the_step(tokenizer, examples):
    """A NaN loss at step 3 (after two fine steps) raises DivergenceError naming step 3 and
    suggesting a lower learning rate or longer warm-up; so does a loss past loss_limit."""
    model = build_causal_lm(model_config(), tokenizer)
    weight = model.get_input_embeddings().weight
    calls = 0

    def nan_at_three(batch):
        nonlocal calls
        calls += 1
        value = float("nan") if calls == 3 else 1.0
        return (weight.sum() * 0 + value), {}

    loop = LMLoopConfig(steps=5, batch_size=2, warmup_steps=0)
    with pytest.raises(DivergenceError, match="diverged at step 3") as info:
        train_loop(model, 4, lambda idx: None, nan_at_three, loop, "sft")
    message = str(info.value)
    assert "loss=nan" in message and "learning_rate" in message and "warm-up" in message
    limit = loop.model_copy(update={"loss_limit": 10.0})
    with pytest.raises(DivergenceError, match=r"reward diverged at step 1: loss=1000 \(limit 10\)"):
        train_loop(
            model, 4, lambda idx: None, lambda b: (weight.sum() * 0 + 1e3, {}), limit, "reward"
        )


# ---- DPO end to end --------------------------------------------------------------------------
def test_dpo_starts_at_log_two_and_its_training_raises_the_implicit_margin(tokenizer, pairs):
    """Policy = reference: every Δ is 0, so the loss is log 2 and the implicit rewards 0; the
    cached reference log-probs equal the naive per-sequence sums. A few DPO steps on the
    same pairs then make the chosen side more likely relative to the reference."""
    model = build_causal_lm(model_config(), tokenizer)
    pad = tokenizer.pad_token_id
    ref_c, ref_r = reference_logps(model, pairs, pad)
    naive_c = torch.stack([completion_token_logps(model, p.chosen).sum() for p in pairs])
    naive_r = torch.stack([completion_token_logps(model, p.rejected).sum() for p in pairs])
    assert torch.allclose(ref_c, naive_c, atol=1e-4)
    assert torch.allclose(ref_r, naive_r, atol=1e-4)
    config = DPOConfig(
        beta=0.1,
        rpo_alpha=0.0,
        loop=LMLoopConfig(steps=8, batch_size=4, learning_rate=5e-3, warmup_steps=0),
    )
    batch = DPOBatch(pad_examples(pair_sequences(pairs), pad), ref_c, ref_r)
    with torch.no_grad():
        loss, metrics = dpo_batch_loss(model, batch, config)
        rpo, rpo_metrics = dpo_batch_loss(model, batch, DPOConfig(beta=0.1))
    assert loss.item() == pytest.approx(math.log(2), abs=1e-4)
    # the default adds α = 1 times the token-mean NLL of the chosen completions (RPO)
    chosen_tokens = sum(len(p.chosen.completion_ids) for p in pairs)
    nll = -naive_c.sum().item() / chosen_tokens
    assert rpo_metrics["nll_loss"].item() == pytest.approx(nll, rel=1e-5)
    assert rpo.item() == pytest.approx(math.log(2) + nll, rel=1e-5)
    assert metrics["rewards/margins"].item() == pytest.approx(0.0, abs=1e-4)
    train_dpo(model, pairs, (ref_c, ref_r), pad, config)
    with torch.no_grad():
        after, metrics = dpo_batch_loss(model, batch, config)
    assert after.item() < math.log(2) - 0.01
    assert metrics["rewards/margins"].item() > 0.1


def test_the_cheaper_layout_is_chosen_per_batch():
    """32 sequences of 30 tokens pad into 32×30 slots (cost 32·30·(1 + 30/256) ≈ 1,073) while
    packing into 256-token rows costs 4·256·2 = 2,048: padded. 31 sequences of 10 tokens and one
    of 200 pad into 32×200 slots (≈ 11,400) but pack into 2 rows of ≤ 256 (≤ 2,048): packed."""
    from models.alignment.data import cheapest_layout, layout_cost

    def examples(lengths):
        return [Example([1] * 2, [5] * (n - 2)) for n in lengths]

    alike = cheapest_layout(examples([30] * 32), 0, 256)
    assert alike.attention_mask is not None and alike.input_ids.shape == (32, 30)
    assert layout_cost(32, 30) < layout_cost(4, 256)
    skewed = cheapest_layout(examples([10] * 31 + [200]), 0, 256)
    assert skewed.attention_mask is None and skewed.input_ids.shape == (3, 250)
    assert skewed.n_sequences == 32 and int((skewed.segment_ids >= 0).sum()) == 510


@pytest.mark.parametrize("family", ["llama", "gpt2"])
def test_shared_prompt_rows_score_both_sides_as_their_own_sequences(
    family, tokenizer, pairs, tmp_path
):
    """pair_rows holds each prompt once (prompt, chosen, rejected; the rejected side attends to
    the prompt and itself only, its positions continuing from the prompt): completion log-probs
    and reward-model scores equal those of one padded row per sequence, with fewer tokens."""
    model = build_causal_lm(model_config(family), tokenizer)
    pad = tokenizer.pad_token_id
    shared, padded = pair_rows(pairs, pad), pad_examples(pair_sequences(pairs), pad)
    assert int((shared.segment_ids >= 0).sum()) < int((padded.segment_ids >= 0).sum())
    with torch.no_grad():
        assert torch.allclose(
            completion_logps(model, shared), completion_logps(model, padded), atol=1e-4
        )
    directory = tmp_path / "lm"
    model.save_pretrained(directory)
    tokenizer.save_pretrained(directory)
    torch.manual_seed(0)
    scorer = load_reward_model(directory)
    with torch.no_grad():
        assert torch.allclose(
            sequence_scores(scorer, shared), sequence_scores(scorer, padded), atol=1e-4
        )


def test_the_pair_batcher_shares_prompts_when_that_is_cheapest(tokenizer, pairs):
    """Prompt-heavy pairs: the shared-prompt layout costs less than padding or packing both
    sides, so the pair batcher picks it (a 4-d attention mask), and the DPO loss on it equals
    the loss on padded rows."""
    from models.alignment.trainers import make_pair_batcher

    model = build_causal_lm(model_config(), tokenizer)
    pad = tokenizer.pad_token_id
    batch = make_pair_batcher(model, pairs, pad, 256)(pairs)
    assert batch.attention_mask is not None and batch.attention_mask.dim() == 4
    ref = reference_logps(model, pairs, pad)
    config = DPOConfig(beta=0.1)
    with torch.no_grad():
        shared, _ = dpo_batch_loss(model, DPOBatch(batch, *ref), config)
        plain, _ = dpo_batch_loss(
            model, DPOBatch(pad_examples(pair_sequences(pairs), pad), *ref), config
        )
    assert shared.item() == pytest.approx(plain.item(), abs=1e-5)
