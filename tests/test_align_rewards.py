"""The RL reward functions on hand-worked examples, and the reward model against a naive scorer.

The reward model is tiny (width 32, 1 layer, 32 tokens of context, a byte-level tokenizer), so
scoring a batch takes milliseconds.
"""

from __future__ import annotations

import math
import sys
import textwrap

import numpy as np
import pytest
import torch

from models.alignment.config import GRPOConfig, ModelConfig, RewardsConfig, TokenizerConfig
from models.alignment.data import SkipReport, encode_examples
from models.alignment.factory import build_causal_lm, build_tokenizer, load_reward_model
from models.alignment.rewards import (
    RewardLoadError,
    RewardModelReward,
    build_reward_functions,
    combine_rewards,
    format_reward,
    load_callable,
    make_overlong_reward,
    overlong_reward,
    verifier_reward,
)
from models.alignment.trainers import gauged, score_examples, set_gauge

CONTEXT = 32


# ---- verifier --------------------------------------------------------------------------------
def test_verifier_reward_is_one_for_the_reference_answer_and_none_without_one():
    """The stated answer, bare or after "the answer is", scores 1; a near miss or a quoted
    answer 0; a prompt without an answer (None or blank) has no verifier reward at all. Extra
    columns are ignored."""
    completions = ["The answer is 42.", "41", "'Paris'", "anything", "anything"]
    answer = ["42", "42", "Paris", None, "  "]
    rewards = verifier_reward(
        ["q"] * 5, completions, answer=answer, task_type=["math"] * 5, finished=[True] * 5
    )
    assert rewards == [1.0, 0.0, 0.0, None, None]


# ---- format ----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("completion", "expected", "why"),
    [
        ("42", 1.0, "a bare single-line answer"),
        ("42.", 1.0, "the trailing full stop is dropped"),
        ("The answer is 42.", 1.0, "the marker, then the answer"),
        ("Let me see.\nThe answer is: 42", 1.0, "reasoning lines are fine after a marker"),
        ("  Paris \n", 1.0, "surrounding whitespace is stripped first"),
        ("", 0.0, "empty"),
        (" \n\t", 0.0, "blank"),
        ("'42'", 0.0, "a quoted answer, which verify rejects"),
        ('The answer is "42".', 0.0, "quoted after the marker"),
        ("`42`", 0.0, "backticks"),
        ("“Paris”", 0.0, "typographic quotes"),
        ("The answer is", 0.0, "a marker with nothing after it"),
        ("The answer is .", 0.0, "a marker followed only by a full stop"),
        ("I think\nmaybe", 0.0, "two lines and no marker: no committed answer"),
        ("It's 42", 1.0, "a quote inside the answer is not a wrapping pair"),
    ],
)
def test_format_reward_accepts_exactly_the_forms_the_verifier_reads(completion, expected, why):
    assert format_reward(["q"], [completion], answer=["42"]) == [expected], why


# ---- overlong --------------------------------------------------------------------------------
def test_overlong_reward_ramps_from_zero_to_minus_one_over_the_window():
    """L_max = 10, L_cache = 4: no penalty up to 6 tokens, −1/4 per token from 7 to 10
    (−(L − 6)/4), −1 beyond 10."""
    lengths = [0, 5, 6, 7, 8, 9, 10, 11, 50]
    expected = [0.0, 0.0, 0.0, -0.25, -0.5, -0.75, -1.0, -1.0, -1.0]
    assert overlong_reward([[1] * n for n in lengths], max_tokens=10, window=4) == expected


def test_overlong_reward_function_reads_the_config_and_the_token_ids():
    """The EOS counts as a token: 8 ids under L_max = 8, L_cache = 2 is the last ramp step."""
    reward = make_overlong_reward(RewardsConfig(overlong_tokens=8, overlong_window=2))
    ids = [[5] * 6, [5] * 7, [5] * 7 + [2], [5] * 9]
    assert reward(["q"] * 4, ["a"] * 4, completion_ids=ids, answer=[None] * 4) == [
        0.0,
        -0.5,
        -1.0,
        -1.0,
    ]


def test_overlong_window_must_be_positive():
    with pytest.raises(ValueError, match="window"):
        overlong_reward([[1]], max_tokens=4, window=0)


# ---- reward model ----------------------------------------------------------------------------
PROMPTS = ["What is 2 + 2?", "Name a colour.", "Spell cat.", "Give a fruit.", "Say hi."]
COMPLETIONS = ["4", "Blue.", "c-a-t", "x" * 40, ""]  # the last two: too long, empty


@pytest.fixture(scope="module")
def tokenizer():
    return build_tokenizer(PROMPTS + COMPLETIONS, TokenizerConfig(kind="char"))


@pytest.fixture(scope="module")
def reward_model(tokenizer, tmp_path_factory):
    """A 1-layer llama sequence classifier with a fresh score head and a non-trivial gauge."""
    directory = tmp_path_factory.mktemp("rm")
    config = ModelConfig(hidden_size=32, layers=1, heads=2, context_length=CONTEXT)
    build_causal_lm(config, tokenizer).save_pretrained(directory)
    torch.manual_seed(0)
    model = load_reward_model(directory)
    set_gauge(model, {"offset": 0.3, "scale": 2.0}, "test")
    return model


def test_reward_model_reward_is_the_gauged_score_of_the_encoded_sequence(reward_model, tokenizer):
    """Usable completions get gauged(score_examples(...)) of the trainers' encoding, which is
    also (r − 0.3)/2 with r the model's own logit on that one unpadded sequence; the 40-token
    completion does not fit the 32-token context and the empty one cannot be encoded: None."""
    reward = RewardModelReward(reward_model, tokenizer, batch_size=2)
    rewards = reward(PROMPTS, COMPLETIONS, prompt_id=[f"p{i}" for i in range(5)])

    examples, kept = encode_examples(
        tokenizer, PROMPTS, COMPLETIONS, list("abcde"), CONTEXT, SkipReport()
    )
    assert kept == [0, 1, 2]
    expected = gauged(reward_model, score_examples(reward_model, examples, tokenizer.pad_token_id))
    assert rewards[:3] == pytest.approx(expected.tolist(), abs=1e-6)
    assert rewards[3:] == [None, None]

    with torch.no_grad():
        naive = [
            float(reward_model(input_ids=torch.tensor([e.prompt_ids + e.completion_ids])).logits)
            for e in examples
        ]
    assert rewards[:3] == pytest.approx([(r - 0.3) / 2.0 for r in naive], abs=1e-5)


def test_reward_model_reward_of_nothing_usable_is_all_none(reward_model, tokenizer):
    reward = RewardModelReward(reward_model, tokenizer)
    assert reward(["q", "q"], ["", "y" * 40]) == [None, None]


# ---- custom functions ------------------------------------------------------------------------
@pytest.fixture
def custom_module(tmp_path, monkeypatch) -> str:
    """An importable module ``rlpipe_custom_rewards`` with a reward and a non-callable."""
    name = "rlpipe_custom_rewards"
    (tmp_path / f"{name}.py").write_text(
        textwrap.dedent(
            """
            def length_bonus(prompts, completions, **_):
                return [len(c) / 10 for c in completions]

            SCALE = 3
            """
        )
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, name, raising=False)
    return name


def test_load_callable_imports_module_colon_function(custom_module):
    length_bonus = load_callable(f"{custom_module}:length_bonus")
    assert length_bonus(["q", "q"], ["abcde", ""], answer=[None, None]) == [0.5, 0.0]
    assert load_callable("math:sqrt") is math.sqrt


@pytest.mark.parametrize(
    ("target", "message"),
    [
        ("rlpipe_no_such_module:f", "cannot import 'rlpipe_no_such_module'"),
        ("{module}:missing", "has no 'missing'"),
        ("{module}:SCALE", "is a int, not callable"),
        ("no_colon", "is not 'module:function'"),
    ],
)
def test_load_callable_names_the_target_that_cannot_be_loaded(custom_module, target, message):
    target = target.format(module=custom_module)
    with pytest.raises(RewardLoadError, match=message) as caught:
        load_callable(target)
    assert repr(target) in str(caught.value)
    assert isinstance(caught.value, ValueError)


# ---- building and combining ------------------------------------------------------------------
def test_build_reward_functions_keeps_the_weighted_names(custom_module):
    config = RewardsConfig(custom={"length": f"{custom_module}:length_bonus"})
    weights = {"verifier": 1.0, "format": 0.1, "overlong": 0.0, "length": 0.5}
    functions = build_reward_functions(weights, config)
    assert list(functions) == ["verifier", "format", "length"]  # overlong weighs 0
    assert functions["verifier"] is verifier_reward
    assert functions["format"] is format_reward


def test_build_reward_functions_wraps_the_reward_model(reward_model, tokenizer):
    functions = build_reward_functions(
        {"reward_model": 1.0}, RewardsConfig(), reward_model, tokenizer, threads=1
    )
    assert isinstance(functions["reward_model"], RewardModelReward)


def test_asking_for_the_reward_model_without_one_is_a_clear_error():
    with pytest.raises(ValueError, match="no reward model"):
        build_reward_functions({"reward_model": 1.0}, RewardsConfig())
    with pytest.raises(ValueError, match="unknown reward 'novelty'"):
        build_reward_functions({"novelty": 1.0}, RewardsConfig())


def constant(value):
    def reward(prompts, completions, **_):
        return [value] * len(completions)

    return reward


def test_combined_reward_is_the_weighted_sum_over_the_functions_that_applied():
    """w = (2, 0.5, 1). Row 0 has all three: 2·1 + 0.5·4 + 1·(−1) = 3. Row 1 lacks b (None):
    2·0 + 1·(−1) = −1. Row 2 lacks a (a NaN counts as None): 0.5·2 + 1·(−1) = 0. Row 3: every
    function returned None, so no reward at all: NaN, not 0. The columns reach each function
    as keyword arguments."""
    seen = {}

    def a(prompts, completions, *, answer, **_):
        seen["answer"] = answer
        return [1.0, 0.0, float("nan"), None]

    def b(prompts, completions, **_):
        return [4, None, 2.0, None]

    def c(prompts, completions, *, finished, **_):
        return [-1.0 if f else None for f in finished]

    columns = {"answer": ["1", "2", "3", None], "finished": [True, True, True, False]}
    combined = combine_rewards(
        {"a": a, "b": b, "c": c}, {"a": 2.0, "b": 0.5, "c": 1.0}, ["q"] * 4, ["y"] * 4, columns
    )
    np.testing.assert_array_equal(combined.total, [3.0, -1.0, 0.0, np.nan])
    np.testing.assert_array_equal(combined.per_function["a"], [1.0, 0.0, np.nan, np.nan])
    np.testing.assert_array_equal(combined.per_function["b"], [4.0, np.nan, 2.0, np.nan])
    np.testing.assert_array_equal(combined.per_function["c"], [-1.0, -1.0, -1.0, np.nan])
    assert combined.total.dtype == np.float64
    assert seen["answer"] == ["1", "2", "3", None]


def test_grpo_default_rewards_on_three_completions():
    """GRPO's default weights (verifier 1, format 0.1): the right answer stated plainly earns
    1 + 0.1; a quoted right answer earns neither; a prompt without an answer still earns the
    format term, 0.1."""
    functions = build_reward_functions(GRPOConfig().rewards, RewardsConfig())
    combined = combine_rewards(
        functions,
        GRPOConfig().rewards,
        ["q1", "q2", "q3"],
        ["The answer is 42.", "'42'", "42"],
        {"answer": ["42", "42", None], "prompt_id": ["p1", "p2", "p3"]},
    )
    np.testing.assert_allclose(combined.total, [1.1, 0.0, 0.1])
    np.testing.assert_array_equal(combined.per_function["verifier"], [1.0, 0.0, np.nan])


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ([1.0], "'bad' returned 1 values for 2 completions"),
        (["1.0", 1.0], "'bad': value 0 is '1.0', not a number"),
        ([1.0, float("inf")], "'bad': value 1 is inf"),
        ([1.0, -math.inf], "'bad': value 1 is -inf"),
        (0.5, "'bad' returned a float, not a list"),
    ],
)
def test_a_malformed_reward_is_an_error_naming_the_function(values, message):
    def bad(prompts, completions, **_):
        return values

    with pytest.raises(ValueError, match=message):
        combine_rewards(
            {"ok": constant(1.0), "bad": bad}, {"ok": 1.0, "bad": 1.0}, ["q"] * 2, ["y"] * 2, {}
        )


def test_every_function_needs_a_weight():
    with pytest.raises(ValueError, match=r"\['b'\] have no weight"):
        combine_rewards({"a": constant(1.0), "b": constant(1.0)}, {"a": 1.0}, ["q"], ["y"], {})


def test_no_functions_give_no_reward():
    combined = combine_rewards({}, {}, ["q"], ["y"], {})
    assert np.isnan(combined.total).all() and combined.per_function == {}
