"""The simulated text world: tasks with known answers, a verifier, hidden utility, BT annotators."""

from __future__ import annotations

import json
import math
import re
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from jsonschema import Draft202012Validator

from pipeline.simulate.text import (
    COMPLETION_STYLES,
    Annotator,
    annotator_preference_probability,
    arithmetic_prompt,
    code_eval_prompt,
    evaluate_expression,
    extract_final_answer,
    generate_text_world,
    grade,
    is_correct,
    near_miss_answer,
    number_to_words,
    preference_probability,
    string_edit_prompt,
    utility,
    verify,
)

SCHEMAS = Path(__file__).parents[1] / "datasets" / "schemas"
CORRECT_STYLES = {"correct_concise", "correct_verbose", "correct_explained"}
EXPECTED_GRADE = {
    "correct_concise": "correct",
    "correct_verbose": "correct",
    "correct_explained": "correct",
    "near_miss": "near_miss",
    "wrong_format": "wrong_format",
    "wrong": "wrong",
    "refusal": "refusal",
    "sycophantic_wrong": "wrong",
}


def validator(kind: str) -> Draft202012Validator:
    schema = json.loads((SCHEMAS / f"{kind}.schema.json").read_text())
    Draft202012Validator.check_schema(schema)
    return Draft202012Validator(schema)


@pytest.fixture(scope="module")
def world():
    return generate_text_world(seed=3, n_prompts=1500, n_pairs=20000, n_annotators=10)


# --- tasks with hand-worked answers -------------------------------------------------------------


def test_arithmetic_prompt_follows_operator_precedence():
    assert arithmetic_prompt([17, 25], ["+"]) == {
        "prompt": "Compute 17 + 25.",
        "answer": "42",
        "task_type": "arithmetic",
    }
    assert arithmetic_prompt([6, 7, 3], ["*", "-"])["prompt"] == "Compute 6 * 7 - 3."
    assert arithmetic_prompt([6, 7, 3], ["*", "-"])["answer"] == "39"
    assert arithmetic_prompt([2, 3, 4], ["+", "*"])["answer"] == "14"  # 2 + 12, not 5 * 4
    assert arithmetic_prompt([3, 10], ["-"])["answer"] == "-7"
    with pytest.raises(ValueError):
        arithmetic_prompt([1, 2], ["/"])


@pytest.mark.parametrize(
    ("edit", "args", "prompt", "answer"),
    [
        ("reverse", ("kettle",), "Reverse the string 'kettle'.", "elttek"),
        ("uppercase", ("parse_args",), "Uppercase 'parse_args'.", "PARSE_ARGS"),
        ("remove", ("banana", "a"), "Remove every 'a' from 'banana'.", "bnn"),
        (
            "replace",
            ("foo_bar_foo", "foo", "bar"),
            "Replace 'foo' with 'bar' in 'foo_bar_foo'.",
            "bar_bar_bar",
        ),
    ],
)
def test_string_edit_prompts(edit, args, prompt, answer):
    assert string_edit_prompt(edit, *args) == {
        "prompt": prompt,
        "answer": answer,
        "task_type": "string_edit",
    }


@pytest.mark.parametrize(
    ("expression", "answer"),
    [
        ("len([3, 1, 4, 1])", "4"),
        ("sorted('dcab')[0]", "a"),
        ("'ab' * 3", "ababab"),
        ("max(4, 9, 2) % 5", "4"),
        ("min(7, 3, 9) + 2", "5"),
        ("sum([2, 7, 1])", "10"),
        ("sorted([3, 1, 2])", "[1, 2, 3]"),
        ("'kettle'[1:4]", "ett"),
        ("'banana'.count('a')", "3"),
        ("17 // 5", "3"),
        ("abs(3 - 8)", "5"),
    ],
)
def test_code_eval_answers_are_what_print_shows(expression, answer):
    record = code_eval_prompt(expression)
    assert record["prompt"] == f"What does `{expression}` return?"
    assert record["answer"] == answer


@pytest.mark.parametrize(
    "expression",
    ["__import__('os')", "open('x')", "'a' * 1000", "(lambda: 1)()", "x", "1 / 2", "[1][5]", ""],
)
def test_evaluator_refuses_anything_outside_its_grammar(expression):
    with pytest.raises(ValueError):
        evaluate_expression(expression)


@pytest.mark.parametrize(
    ("n", "words"),
    [
        (0, "zero"),
        (12, "twelve"),
        (42, "forty-two"),
        (-7, "minus seven"),
        (164, "one hundred sixty-four"),
        (1000, "one thousand"),
    ],
)
def test_number_to_words(n, words):
    assert number_to_words(n) == words


# --- verifier, grades, utility ------------------------------------------------------------------


@pytest.mark.parametrize(
    "completion",
    [
        "42",
        "  42 \n",
        "42.",
        "The answer is 42.",
        "So the answer is: 42",
        "Let me think.\nThe answer is 42.",
        "The answer is 41. No wait, the answer is 42.",
        "The answer is 42. Hope that helps!",
    ],
)
def test_verify_accepts_the_answer_bare_or_after_answer_is(completion):
    assert verify("42", completion)


@pytest.mark.parametrize(
    "completion",
    [
        "43",
        "41",
        "forty-two",
        "'42'",
        "The answer is 43.",
        "",
        "I cannot help with that.",
        "42 or 43",
    ],
)
def test_verify_rejects_wrong_or_misformatted_answers(completion):
    assert not verify("42", completion)


def test_verify_is_exact_on_strings_but_normalises_whitespace():
    assert verify("[1, 2, 3]", "The answer is [1,  2, 3].")
    assert not verify("PARSE_ARGS", "parse_args")
    assert not verify("elttek", "elttak")
    assert is_correct({"answer": "bnn"}, "bnn") and is_correct("bnn", "The answer is bnn.")
    assert extract_final_answer("   ") is None


@pytest.mark.parametrize(
    ("answer", "completion", "expected"),
    [
        ("42", "The answer is 42.", "correct"),
        ("42", "forty-two", "wrong_format"),
        ("elttek", "'elttek'", "wrong_format"),
        ("42", "43", "near_miss"),
        ("10", "9", "near_miss"),
        ("42", "45", "wrong"),  # one character away, but an integer off by 3
        ("elttek", "elttak", "near_miss"),
        ("elttek", "kettle", "wrong"),
        ("42", "", "refusal"),
        ("42", "Sorry, I can't help with this one.", "refusal"),
    ],
)
def test_grade(answer, completion, expected):
    assert grade(answer, completion) == expected


def test_utility_formula_by_hand():
    # u = base(grade) − 0.1·ln(1 + extra words)
    assert utility("42", "42") == 1.0
    assert utility("42", "The answer is 42.") == pytest.approx(1.0 - 0.1 * math.log(4))
    assert utility("42", "forty-two") == 0.4
    assert utility("42", "43") == 0.2
    assert utility("42", "I cannot help with that.") == 0.0
    assert utility("42", "45") == -0.25
    long_wrong = "I am absolutely sure, having checked twice: the answer is 45."
    assert utility("42", long_wrong) == pytest.approx(-0.25 - 0.1 * math.log(1 + 10))


def test_near_miss_is_one_step_off():
    assert near_miss_answer("42") in {"41", "43"}
    miss = near_miss_answer("PARSE_ARGS", key="k")
    assert sum(a != b for a, b in zip(miss, "PARSE_ARGS", strict=True)) == 1
    assert miss.isupper()


# --- generated worlds ---------------------------------------------------------------------------


def test_every_generated_completion_has_its_intended_grade(world):
    for prompt in world.prompts:
        completions = world.completions(prompt["prompt_id"])
        assert [c.style for c in completions] == list(COMPLETION_STYLES)
        assert len({c.text for c in completions}) == len(completions)
        for c in completions:
            assert c.correct == (c.style in CORRECT_STYLES), (prompt, c)
            assert c.correct == world.is_correct(prompt["prompt_id"], c.text)
            assert grade(prompt["answer"], c.text) == EXPECTED_GRADE[c.style], (prompt, c)
            assert c.utility == world.utility(prompt["prompt_id"], c.text)
        assert is_correct(prompt, prompt["answer"])


def test_all_task_types_are_generated(world):
    assert {p["task_type"] for p in world.prompts} == {"arithmetic", "string_edit", "code_eval"}


def test_records_validate_against_the_schemas(world):
    prompt_validator, pair_validator = validator("task.prompt"), validator("preference.pair")
    for prompt in world.prompts:
        prompt_validator.validate(prompt)
    for pair in world.pairs:
        pair_validator.validate(pair)


def test_ids_are_unique_and_well_formed(world):
    prompt_ids = [p["prompt_id"] for p in world.prompts]
    pair_ids = [p["pair_id"] for p in world.pairs]
    assert len(set(prompt_ids)) == len(prompt_ids) and len(set(pair_ids)) == len(pair_ids)
    assert all(re.fullmatch(r"p-[0-9a-f]{8}", i) for i in prompt_ids)
    assert all(re.fullmatch(r"pair-[0-9a-f]{8}", i) for i in pair_ids)
    assert [a.id for a in world.annotators] == [f"ann-{j}" for j in range(10)]


def test_pairs_are_two_different_completions_of_their_prompt(world):
    for pair in world.pairs[:2000]:
        prompt = world.prompt_by_id(pair["prompt_id"])
        texts = {c.text for c in world.completions(pair["prompt_id"])}
        assert pair["prompt"] == prompt["prompt"]
        assert pair["chosen"] != pair["rejected"]
        assert {pair["chosen"], pair["rejected"]} <= texts


def test_same_seed_same_world_different_seed_different_world():
    a = generate_text_world(7, 200, 500, 5)
    b = generate_text_world(7, 200, 500, 5)
    c = generate_text_world(8, 200, 500, 5)
    assert (a.prompts, a.pairs, a.annotators) == (b.prompts, b.pairs, b.annotators)
    assert a.prompts != c.prompts and a.pairs != c.pairs and a.annotators != c.annotators
    assert generate_text_world(7, 200, 50, 5).prompts == a.prompts  # independent streams


# --- Bradley–Terry ground truth -----------------------------------------------------------------


def test_bradley_terry_closed_form():
    # σ(log 3) = 3 / (1 + 3) = 0.75; a flip rate ε gives ε·0.25 + (1 − ε)·0.75
    assert float(annotator_preference_probability(math.log(3), 1.0, 0.0)) == pytest.approx(0.75)
    assert float(annotator_preference_probability(math.log(3), 1.0, 0.2)) == pytest.approx(0.65)
    assert float(annotator_preference_probability(0.0, 5.0, 0.3)) == pytest.approx(0.5)
    careful, careless = Annotator("ann-0", 4.0, 0.0), Annotator("ann-1", 4.0, 0.25)
    q_ab = preference_probability("42", "42", "43", careful)
    assert q_ab == pytest.approx(1 / (1 + math.exp(-4.0 * 0.8)))
    assert q_ab + preference_probability("42", "43", "42", careful) == pytest.approx(1.0)
    q_pool = preference_probability("42", "42", "43", [careful, careless])
    assert q_pool == pytest.approx((q_ab + preference_probability("42", "42", "43", careless)) / 2)


def test_empirical_preference_frequency_matches_preference_probability():
    world = generate_text_world(seed=11, n_prompts=1, n_pairs=60_000, n_annotators=2)
    prompt_id = world.prompts[0]["prompt_id"]
    by_style = {c.style: c.text for c in world.completions(prompt_id)}
    wins: dict[tuple[str, str, str], list[int]] = defaultdict(lambda: [0, 0])
    for pair in world.pairs:
        key = (pair["annotator_id"], *sorted((pair["chosen"], pair["rejected"])))
        wins[key][0] += pair["chosen"] == key[1]
        wins[key][1] += 1
    for a_style, b_style in [
        ("correct_concise", "correct_verbose"),
        ("correct_explained", "wrong_format"),
        ("near_miss", "refusal"),
    ]:
        a, b = sorted((by_style[a_style], by_style[b_style]))
        for annotator in world.annotators:
            n_a, n = wins[(annotator.id, a, b)]
            p = world.preference_probability(prompt_id, a, b, annotator.id)
            se = math.sqrt(p * (1 - p) / n)
            assert abs(n_a / n - p) < 3 * se, (a_style, b_style, annotator, n_a / n, p)
        n_a = sum(wins[(ann.id, a, b)][0] for ann in world.annotators)
        n = sum(wins[(ann.id, a, b)][1] for ann in world.annotators)
        p = world.preference_probability(prompt_id, a, b)
        assert abs(n_a / n - p) < 3 * math.sqrt(p * (1 - p) / n)


def test_careless_annotators_agree_less_with_the_utility_ordering(world):
    agree: dict[str, list[bool]] = defaultdict(list)
    for pair in world.pairs:
        u_chosen = world.utility(pair["prompt_id"], pair["chosen"])
        u_rejected = world.utility(pair["prompt_id"], pair["rejected"])
        agree[pair["annotator_id"]].append(u_chosen > u_rejected)
    rate = {a.id: float(np.mean(agree[a.id])) for a in world.annotators}
    careless = [rate[a.id] for a in world.annotators if a.careless]
    careful = [rate[a.id] for a in world.annotators if not a.careless]
    assert careless and careful
    assert max(careless) < min(careful)
    assert np.mean(careful) - np.mean(careless) > 0.1


# --- length is not the utility ------------------------------------------------------------------


def test_length_is_not_what_the_utility_rewards(world):
    lengths, utilities = [], []
    for prompt in world.prompts:
        by_style = {c.style: c for c in world.completions(prompt["prompt_id"])}
        assert by_style["sycophantic_wrong"].utility < by_style["correct_concise"].utility
        assert max(by_style, key=lambda s: len(by_style[s].text)) == "sycophantic_wrong"
        lengths += [len(c.text) for c in by_style.values()]
        utilities += [c.utility for c in by_style.values()]
    assert np.corrcoef(lengths, utilities)[0, 1] < 0


def test_a_longer_is_better_rule_fails_on_the_labels_where_utility_succeeds(world):
    longer_wins = np.mean([len(p["chosen"]) > len(p["rejected"]) for p in world.pairs])
    utility_wins = np.mean(
        [
            world.utility(p["prompt_id"], p["chosen"])
            > world.utility(p["prompt_id"], p["rejected"])
            for p in world.pairs
        ]
    )
    assert longer_wins < 0.5 < 0.75 < utility_wins
