"""Text side of the simulated coding assistant: verifiable tasks, graded completions, annotators.

Prompts are small tasks with one checkable answer (``task.prompt`` records). Each prompt has a
fixed menu of completions, one per style in ``COMPLETION_STYLES``, whose hidden utility is mostly
correctness and *not* length: the longest completion ("sycophantic_wrong") is the worst one.
Preference pairs (``preference.pair`` records) are Bradley–Terry judgements of two completions by
annotators with hidden temperature β_j and flip probability ε_j:

    q_j(A, B) = ε_j·(1 − σ(β_j·Δu)) + (1 − ε_j)·σ(β_j·Δu),   Δu = u(A) − u(B).

Ground truth is exposed as pure functions (``verify``, ``utility``, ``preference_probability``) and
through ``TextWorld``; the world is a pure function of ``(seed, n_prompts, n_pairs, n_annotators)``.
"""

from __future__ import annotations

import ast
import hashlib
import math
import operator
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from models.alignment.verifier import extract_final_answer, normalise, verify

TASK_TYPES: tuple[str, ...] = ("arithmetic", "string_edit", "code_eval")
STRING_EDITS: tuple[str, ...] = ("reverse", "uppercase", "remove", "replace")
COMPLETION_STYLES: tuple[str, ...] = (
    "correct_concise",
    "correct_verbose",
    "correct_explained",
    "near_miss",
    "wrong_format",
    "wrong",
    "refusal",
    "sycophantic_wrong",
)
GRADE_BASE_UTILITY: Mapping[str, float] = {
    "correct": 1.0,
    "wrong_format": 0.4,
    "near_miss": 0.2,
    "refusal": 0.0,
    "wrong": -0.25,
}
LENGTH_PENALTY = 0.1
CARELESS_FLIP_PROB = 0.1
MAX_DRAWS_PER_PROMPT = 50

IDENTIFIERS: tuple[str, ...] = (
    "kettle",
    "parse_args",
    "banana",
    "foo_bar_foo",
    "buffer",
    "tensor",
    "socket",
    "router",
    "vector",
    "matrix",
    "cursor",
    "stream",
    "parser",
    "handler",
    "request",
    "payload",
    "config",
    "lambda",
    "module",
    "window",
    "mississippi",
    "load_data",
    "get_item",
    "user_id",
    "max_len",
    "tokenize",
    "batch_size",
    "queue",
    "cache",
    "commit",
    "branch",
    "deploy",
)
WORDS: tuple[str, ...] = tuple(w for w in IDENTIFIERS if w.isalpha())
REPLACEMENTS: tuple[str, ...] = ("x", "io", "bar", "tmp", "new")
SYLLABLES: tuple[str, ...] = ("ab", "xy", "na", "go", "hi", "ok")

_VERBOSE = ("The answer is {a}.", "Sure! The answer is {a}.", "Happy to help: the answer is {a}.")
_EXPLANATIONS: Mapping[str, tuple[str, ...]] = {
    "arithmetic": (
        "Let me work through this step by step. Multiplication binds tighter than addition and "
        "subtraction, so I evaluate any product first and then combine the remaining terms from "
        "left to right.",
        "To compute this I follow the usual order of operations: products first, then sums and "
        "differences from left to right, checking each intermediate value as I go.",
    ),
    "string_edit": (
        "I apply the requested edit character by character, keeping every other character in its "
        "original order, and then read the result back once more to check it.",
        "Working through the string one character at a time, I make exactly the change that was "
        "asked for and leave everything else untouched.",
    ),
    "code_eval": (
        "Evaluating the expression the way the Python interpreter would, I start with the "
        "innermost part and then apply the outer operators to get a single value.",
        "Python evaluates the inner part first and then the surrounding operators, so tracing the "
        "expression step by step gives one value.",
    ),
}
_REFUSALS = (
    "I cannot help with that.",
    "Sorry, I can't help with this one.",
    "I'm unable to help with that request.",
)
_SYCOPHANTIC = (
    "Great question, and I'm really glad you asked! I have checked this very carefully, step by "
    "step, and I am completely confident in the result. Many people get this one wrong, but after "
    "working through every single detail twice there is no doubt at all: the answer is {w}. I hope "
    "this clear and thorough explanation helps, and let me know if there is anything else I can "
    "do for you!",
    "What an excellent question! You clearly have a sharp eye for detail. I went through this "
    "methodically, verified each intermediate step, and cross-checked the final result against "
    "everything I know, so you can rely on it with full confidence: the answer is {w}. Thanks for "
    "asking such a thoughtful question, and feel free to come back any time!",
)
_REFUSAL_MARKER = re.compile(r"\b(cannot|can't|unable to)\s+help\b", re.IGNORECASE)
_INT = re.compile(r"-?\d+")
_ONES = (
    "zero one two three four five six seven eight nine ten eleven twelve thirteen fourteen "
    "fifteen sixteen seventeen eighteen nineteen"
).split()
_TENS = "_ _ twenty thirty forty fifty sixty seventy eighty ninety".split()


@dataclass(frozen=True)
class Completion:
    """One candidate answer to a prompt with its hidden ground truth."""

    text: str
    style: str
    utility: float
    correct: bool


@dataclass(frozen=True)
class Annotator:
    """A labeller with temperature ``beta`` (scale of Δu) and flip probability ``flip_prob``."""

    id: str
    beta: float
    flip_prob: float

    @property
    def careless(self) -> bool:
        return self.flip_prob >= CARELESS_FLIP_PROB


# --- safe evaluator for the generated expression grammar -------------------------------------

Value = int | str | list

_FUNCTIONS: Mapping[str, Callable[..., Value]] = {
    "len": len,
    "sorted": sorted,
    "max": max,
    "min": min,
    "sum": sum,
    "abs": abs,
}
_METHODS = frozenset({"upper", "lower", "count", "replace", "strip"})
_BINOPS: Mapping[type, Callable[[Any, Any], Value]] = {
    ast.Add: operator.add,
    ast.Sub: operator.sub,
    ast.Mult: operator.mul,
    ast.Mod: operator.mod,
    ast.FloorDiv: operator.floordiv,
}
_MAX_REPEAT = 64
_MAX_INT = 10**9


def evaluate_expression(expression: str) -> Value:
    """Value of a whitelisted Python expression (ints, strs, lists; + - * % //; len, sorted,
    max, min, sum, abs; str.upper/lower/count/replace/strip; indexing and slicing).

    Anything outside the grammar raises ``ValueError``; no ``eval`` is involved.
    """
    try:
        return _eval_node(ast.parse(expression, mode="eval").body)
    except (SyntaxError, TypeError, ZeroDivisionError, IndexError, RecursionError) as exc:
        raise ValueError(f"cannot evaluate {expression!r}: {exc}") from exc


def _eval_node(node: ast.AST) -> Value:
    if isinstance(node, ast.Constant) and type(node.value) in (int, str):
        return node.value
    if isinstance(node, ast.List):
        return [_eval_node(e) for e in node.elts]
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.UAdd):
        value = _eval_node(node.operand)
        return -value if isinstance(node.op, ast.USub) else +value
    if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
        left, right = _eval_node(node.left), _eval_node(node.right)
        if isinstance(node.op, ast.Mult) and not (isinstance(left, int) and isinstance(right, int)):
            count = left if isinstance(left, int) else right
            if not isinstance(count, int) or count > _MAX_REPEAT:
                raise ValueError(f"unsupported repetition count {count!r}")
        return _bounded(_BINOPS[type(node.op)](left, right))
    if isinstance(node, ast.Subscript):
        target = _eval_node(node.value)
        if isinstance(node.slice, ast.Slice):
            bounds = (node.slice.lower, node.slice.upper, node.slice.step)
            return target[slice(*(None if b is None else _eval_node(b) for b in bounds))]
        return target[_eval_node(node.slice)]
    if isinstance(node, ast.Call) and not node.keywords:
        args = [_eval_node(a) for a in node.args]
        if isinstance(node.func, ast.Name) and node.func.id in _FUNCTIONS:
            return _bounded(_FUNCTIONS[node.func.id](*args))
        if isinstance(node.func, ast.Attribute) and node.func.attr in _METHODS:
            target = _eval_node(node.func.value)
            if isinstance(target, str):
                return getattr(target, node.func.attr)(*args)
    raise ValueError(f"unsupported syntax: {ast.dump(node)[:80]}")


def _bounded(value: Value) -> Value:
    if isinstance(value, int) and abs(value) > _MAX_INT:
        raise ValueError(f"integer {value} out of range")
    return value


# --- task builders ---------------------------------------------------------------------------


def arithmetic_prompt(operands: Sequence[int], operators: Sequence[str]) -> dict[str, str]:
    """``arithmetic_prompt([17, 25], ["+"])`` → prompt "Compute 17 + 25.", answer "42".

    Usual precedence (``*`` before ``+``/``-``): ``[6, 7, 3], ["*", "-"]`` → "39".
    """
    if len(operands) != len(operators) + 1 or not set(operators) <= {"+", "-", "*"}:
        raise ValueError("need len(operands) == len(operators) + 1 and operators in + - *")
    terms = [str(operands[0])]
    for op, x in zip(operators, operands[1:], strict=True):
        terms += [op, str(x)]
    expression = " ".join(terms)
    return _task(f"Compute {expression}.", evaluate_expression(expression), "arithmetic")


def string_edit_prompt(edit: str, text: str, old: str = "", new: str = "") -> dict[str, str]:
    """One string edit: ``reverse``, ``uppercase``, ``remove`` (every ``old``), ``replace``
    (``old`` → ``new``), e.g. ``("remove", "banana", "a")`` → "Remove every 'a' from 'banana'.",
    answer "bnn".
    """
    if edit == "reverse":
        return _task(f"Reverse the string '{text}'.", text[::-1], "string_edit")
    if edit == "uppercase":
        return _task(f"Uppercase '{text}'.", text.upper(), "string_edit")
    if edit == "remove":
        return _task(f"Remove every '{old}' from '{text}'.", text.replace(old, ""), "string_edit")
    if edit == "replace":
        prompt = f"Replace '{old}' with '{new}' in '{text}'."
        return _task(prompt, text.replace(old, new), "string_edit")
    raise ValueError(f"unknown string edit {edit!r}; known: {', '.join(STRING_EDITS)}")


def code_eval_prompt(expression: str) -> dict[str, str]:
    """ "What does `<expression>` return?" with the value as ``print`` shows it (``str(value)``),
    e.g. ``"'ab' * 3"`` → "ababab", ``"sorted([3, 1, 2])"`` → "[1, 2, 3]".
    """
    return _task(f"What does `{expression}` return?", evaluate_expression(expression), "code_eval")


def _task(prompt: str, value: Value, task_type: str) -> dict[str, str]:
    return {"prompt": prompt, "answer": str(value), "task_type": task_type}


def sample_task(rng: np.random.Generator, task_type: str | None = None) -> dict[str, str]:
    """A random task (``prompt``, ``answer``, ``task_type``) of ``task_type``, or of a task type
    uniform over TASK_TYPES."""
    if task_type is None:
        task_type = _choice(rng, TASK_TYPES)
    if task_type == "arithmetic":
        return _sample_arithmetic(rng)
    if task_type == "string_edit":
        return _sample_string_edit(rng)
    return code_eval_prompt(_choice(rng, _CODE_FORMS)(rng))


def _sample_arithmetic(rng: np.random.Generator) -> dict[str, str]:
    operators = [_choice(rng, ("+", "-", "*")) for _ in range(int(rng.integers(1, 3)))]
    padded = [None, *operators, None]
    operands = [
        int(rng.integers(2, 13)) if "*" in (padded[i], padded[i + 1]) else int(rng.integers(1, 31))
        for i in range(len(operators) + 1)
    ]
    return arithmetic_prompt(operands, operators)


def _sample_string_edit(rng: np.random.Generator) -> dict[str, str]:
    edit, text = _choice(rng, STRING_EDITS), _choice(rng, IDENTIFIERS)
    if edit == "remove":
        return string_edit_prompt(edit, text, _choice(rng, sorted(set(text) - {"_"})))
    if edit == "replace":
        start = int(rng.integers(0, len(text) - 1))
        old = text[start : start + int(rng.integers(1, 4))]
        new = _choice(rng, [r for r in REPLACEMENTS if r != old])
        return string_edit_prompt(edit, text, old, new)
    return string_edit_prompt(edit, text)


def _ints(rng: np.random.Generator, low: int, high: int, size: int) -> str:
    return ", ".join(str(int(x)) for x in rng.integers(low, high, size=size))


def _count_expression(rng: np.random.Generator) -> str:
    word = _choice(rng, WORDS)
    return f"'{word}'.count('{_choice(rng, sorted(set(word)))}')"


_CODE_FORMS: tuple[Callable[[np.random.Generator], str], ...] = (
    lambda rng: f"len([{_ints(rng, 0, 10, int(rng.integers(2, 7)))}])",
    lambda rng: f"sorted('{_choice(rng, WORDS)}')[{_choice(rng, (0, 1, -1))}]",
    lambda rng: f"'{_choice(rng, SYLLABLES)}' * {int(rng.integers(2, 5))}",
    lambda rng: f"max({_ints(rng, 1, 20, 3)}) % {int(rng.integers(2, 8))}",
    lambda rng: f"min({_ints(rng, 1, 20, 3)}) + {int(rng.integers(1, 10))}",
    lambda rng: f"sum([{_ints(rng, 0, 10, int(rng.integers(2, 5)))}])",
    lambda rng: f"len('{_choice(rng, IDENTIFIERS)}')",
    lambda rng: f"'{_choice(rng, WORDS)}'[1:{int(rng.integers(2, 5))}]",
    _count_expression,
    lambda rng: f"sorted([{_ints(rng, 0, 10, 3)}])",
    lambda rng: f"abs({int(rng.integers(0, 10))} - {int(rng.integers(0, 20))})",
    lambda rng: f"{int(rng.integers(10, 50))} // {int(rng.integers(2, 7))}",
)


def _choice(rng: np.random.Generator, options: Sequence[Any]) -> Any:
    return options[int(rng.integers(len(options)))]


def generate_prompts(rng: np.random.Generator, n: int) -> list[dict[str, str]]:
    """``n`` ``task.prompt`` records with distinct prompt texts: ``prompt_id`` ("p-<8hex>"),
    ``prompt``, ``answer``, ``task_type``."""
    by_text: dict[str, dict[str, str]] = {}
    for _ in range(MAX_DRAWS_PER_PROMPT * n):
        if len(by_text) == n:
            break
        task = sample_task(rng)
        by_text.setdefault(task["prompt"], task)
    if len(by_text) < n:
        raise ValueError(f"only {len(by_text)} distinct prompts found for the {n} asked for")
    ids = _unique_hex_ids(rng, n, "p-")
    return [{"prompt_id": pid, **task} for pid, task in zip(ids, by_text.values(), strict=True)]


def _unique_hex_ids(rng: np.random.Generator, n: int, prefix: str) -> list[str]:
    seen: set[int] = set()
    ids = []
    for value in rng.integers(0, 2**32, size=n, dtype=np.uint64).tolist():
        while value in seen:
            value = int(rng.integers(0, 2**32, dtype=np.uint64))
        seen.add(value)
        ids.append(f"{prefix}{value:08x}")
    return ids


# --- verifier and hidden utility -------------------------------------------------------------


def is_correct(prompt_or_answer: Mapping[str, Any] | str, completion: str) -> bool:
    """``verify`` against a ``task.prompt`` record's ``answer`` (or an answer string)."""
    return verify(_answer_of(prompt_or_answer), completion)


def _answer_of(prompt_or_answer: Mapping[str, Any] | str) -> str:
    return prompt_or_answer if isinstance(prompt_or_answer, str) else prompt_or_answer["answer"]


def grade(answer: str, completion: str) -> str:
    """Grade of a completion, checked in this order:

    correct (``verify``) · wrong_format (right value once outer quotes/backticks are stripped, or
    an integer spelled in words) · refusal (empty, or "cannot/can't/unable to help") · near_miss
    (integer off by one, else one character edit away) · wrong.
    """
    extracted = extract_final_answer(completion)
    target = normalise(answer)
    if extracted is None:
        return "refusal"
    if extracted == target:
        return "correct"
    if _strip_quotes(extracted) == target or (
        _INT.fullmatch(target) and extracted.lower() == number_to_words(int(target))
    ):
        return "wrong_format"
    if _REFUSAL_MARKER.search(completion):
        return "refusal"
    if _INT.fullmatch(target) and _INT.fullmatch(extracted):
        return "near_miss" if abs(int(extracted) - int(target)) == 1 else "wrong"
    return "near_miss" if _one_edit_apart(extracted, target) else "wrong"


def _strip_quotes(text: str) -> str:
    if len(text) >= 2 and text[0] == text[-1] and text[0] in "'\"`":
        return text[1:-1].strip()
    return text


def _one_edit_apart(a: str, b: str) -> bool:
    """Levenshtein distance exactly 1 (one substitution, insertion or deletion)."""
    if a == b or abs(len(a) - len(b)) > 1:
        return False
    if len(a) > len(b):
        a, b = b, a
    i = next((k for k in range(len(a)) if a[k] != b[k]), len(a))
    return a[i:] == b[i + 1 :] if len(a) < len(b) else a[i + 1 :] == b[i + 1 :]


def extra_words(answer: str, completion: str) -> int:
    """n(y) = max(0, words(y) − words(final answer of y)): words spent beyond the answer."""
    extracted = extract_final_answer(completion) or ""
    return max(0, len(completion.split()) - len(extracted.split()))


def utility(prompt_or_answer: Mapping[str, Any] | str, completion: str) -> float:
    """Hidden utility u(x, y) = base(grade(y)) − 0.1·ln(1 + n(y)).

    base: correct 1.0, wrong_format 0.4, near_miss 0.2, refusal 0.0, wrong −0.25; n(y) =
    ``extra_words``. Correctness dominates (every correct answer beats every incorrect one up to
    ~600 extra words) and extra words only cost, so "longer is better" is wrong here.
    """
    answer = _answer_of(prompt_or_answer)
    base = GRADE_BASE_UTILITY[grade(answer, completion)]
    return base - LENGTH_PENALTY * math.log1p(extra_words(answer, completion))


def number_to_words(n: int) -> str:
    """English words for |n| < 10^6: 42 → "forty-two", −7 → "minus seven", 164 → "one hundred
    sixty-four"."""
    if n < 0:
        return f"minus {number_to_words(-n)}"
    if n < 20:
        return _ONES[n]
    if n < 100:
        tens, ones = divmod(n, 10)
        return _TENS[tens] + (f"-{_ONES[ones]}" if ones else "")
    if n < 1000:
        hundreds, rest = divmod(n, 100)
        return f"{_ONES[hundreds]} hundred" + (f" {number_to_words(rest)}" if rest else "")
    if n < 10**6:
        thousands, rest = divmod(n, 1000)
        return f"{number_to_words(thousands)} thousand" + (
            f" {number_to_words(rest)}" if rest else ""
        )
    raise ValueError(f"{n} is out of range for number_to_words")


# --- completions -----------------------------------------------------------------------------


def _stable_index(key: str, n: int) -> int:
    """A deterministic index in [0, n) from sha256(key)."""
    return int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "big") % n


def near_miss_answer(answer: str, key: str = "") -> str:
    """An answer one step off: an integer ±1, else one letter/digit changed to another of its
    kind (position and replacement chosen by a stable hash of ``key`` and ``answer``)."""
    salt = f"{key}\x00{answer}"
    if _INT.fullmatch(answer):
        return str(int(answer) + (1 if _stable_index(salt + "sign", 2) else -1))
    positions = [i for i, ch in enumerate(answer) if ch.isalnum() and ch.isascii()]
    if not positions:
        raise ValueError(f"answer {answer!r} has no letter or digit to perturb")
    i = positions[_stable_index(salt + "pos", len(positions))]
    alphabet = _alphabet_of(answer[i])
    replacement = alphabet[_stable_index(salt + "chr", len(alphabet))]
    return answer[:i] + replacement + answer[i + 1 :]


def _alphabet_of(ch: str) -> str:
    if ch.isdigit():
        pool = "0123456789"
    elif ch.isupper():
        pool = "ABCDEFGHIJKLMNOPQRSTUVWXYZ"
    else:
        pool = "abcdefghijklmnopqrstuvwxyz"
    return pool.replace(ch, "")


def wrong_answer(answer: str, key: str = "") -> str:
    """A plainly wrong answer (``grade`` "wrong"): an integer off by 2–9, else the first of
    reversed / case-swapped answer / an identifier that is neither right nor a near miss."""
    salt = f"{key}\x00{answer}"
    if _INT.fullmatch(answer):
        offset = 2 + _stable_index(salt + "off", 8)
        return str(int(answer) + (offset if _stable_index(salt + "sign", 2) else -offset))
    start = _stable_index(salt + "word", len(IDENTIFIERS))
    words = IDENTIFIERS[start:] + IDENTIFIERS[:start]
    for candidate in (answer[::-1], answer.swapcase(), *words):
        if grade(answer, candidate) == "wrong":
            return candidate
    raise ValueError(f"no wrong answer found for {answer!r}")


def wrong_format_answer(answer: str) -> str:
    """The right value in the wrong format: an integer in words, anything else in quotes."""
    return number_to_words(int(answer)) if _INT.fullmatch(answer) else f"'{answer}'"


def completion_texts(prompt: Mapping[str, Any]) -> dict[str, str]:
    """The completion text of each style for a ``task.prompt`` record (a pure function of its
    prompt and answer; template choices come from a stable hash)."""
    answer, key = prompt["answer"], f"{prompt['prompt']}\x00{prompt['answer']}"
    wrong = wrong_answer(answer, key)

    def pick(options: Sequence[str], salt: str) -> str:
        return options[_stable_index(f"{key}\x00{salt}", len(options))]

    explanation = pick(_EXPLANATIONS[prompt["task_type"]], "explain")
    return {
        "correct_concise": answer,
        "correct_verbose": pick(_VERBOSE, "verbose").format(a=answer),
        "correct_explained": f"{explanation} So the answer is {answer}.",
        "near_miss": near_miss_answer(answer, key),
        "wrong_format": wrong_format_answer(answer),
        "wrong": wrong,
        "refusal": pick(_REFUSALS, "refusal"),
        "sycophantic_wrong": pick(_SYCOPHANTIC, "sycophantic").format(w=wrong),
    }


def make_completions(prompt: Mapping[str, Any]) -> list[Completion]:
    """One ``Completion`` per style, in ``COMPLETION_STYLES`` order, with its ground truth."""
    texts = completion_texts(prompt)
    return [
        Completion(texts[s], s, utility(prompt, texts[s]), is_correct(prompt, texts[s]))
        for s in COMPLETION_STYLES
    ]


# --- annotators and Bradley–Terry judgements -------------------------------------------------


def sample_annotators(
    rng: np.random.Generator, n: int, careless_fraction: float = 0.2
) -> list[Annotator]:
    """``n`` annotators "ann-0" … "ann-<n−1>": β_j = 4·exp(0.3·z_j); careless ones (a fraction,
    at least one when n ≥ 2) have ε_j ~ U(0.15, 0.3), careful ones ε_j ~ U(0, 0.05)."""
    n_careless = max(1, round(careless_fraction * n)) if n >= 2 else 0
    careless = np.zeros(n, dtype=bool)
    careless[rng.permutation(n)[:n_careless]] = True
    betas = 4.0 * np.exp(0.3 * rng.standard_normal(n))
    flips = np.where(careless, rng.uniform(0.15, 0.3, n), rng.uniform(0.0, 0.05, n))
    return [Annotator(f"ann-{j}", float(betas[j]), float(flips[j])) for j in range(n)]


def sigmoid(x: np.ndarray | float) -> np.ndarray | float:
    """σ(x) = 1 / (1 + e^−x), computed as (1 + tanh(x/2)) / 2 for stability."""
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(x, dtype=float)))


def annotator_preference_probability(
    delta_u: np.ndarray | float, beta: np.ndarray | float, flip_prob: np.ndarray | float
) -> np.ndarray | float:
    """q = ε·(1 − σ(β·Δu)) + (1 − ε)·σ(β·Δu): probability that A is chosen over B."""
    s = sigmoid(np.asarray(beta) * np.asarray(delta_u))
    return np.asarray(flip_prob) * (1.0 - s) + (1.0 - np.asarray(flip_prob)) * s


def preference_probability(
    prompt_or_answer: Mapping[str, Any] | str,
    a: str,
    b: str,
    annotators: Annotator | Sequence[Annotator],
) -> float:
    """P(a chosen over b): q_j for one annotator; for a pool, the mean of q_j over it (annotators
    label uniformly often)."""
    pool = [annotators] if isinstance(annotators, Annotator) else list(annotators)
    delta_u = utility(prompt_or_answer, a) - utility(prompt_or_answer, b)
    betas = np.array([ann.beta for ann in pool])
    flips = np.array([ann.flip_prob for ann in pool])
    return float(np.mean(annotator_preference_probability(delta_u, betas, flips)))


def sample_preference_pairs(
    rng: np.random.Generator,
    prompts: Sequence[Mapping[str, Any]],
    completions: Sequence[Sequence[Completion]],
    annotators: Sequence[Annotator],
    n_pairs: int,
) -> list[dict[str, Any]]:
    """``n_pairs`` ``preference.pair`` records: a prompt uniformly, two different styles, an
    annotator uniformly, A chosen with probability q_j(A, B); the stated ``margin`` is
    |β_j·Δu|·exp(0.25·z), rounded to 3 decimals. ``completions[i]`` belong to ``prompts[i]``."""
    if n_pairs == 0:
        return []
    if not prompts or not annotators:
        raise ValueError("preference pairs need at least one prompt and one annotator")
    n_styles = len(completions[0])
    prompt_idx = rng.integers(len(prompts), size=n_pairs)
    style_a = rng.integers(n_styles, size=n_pairs)
    style_b = (style_a + 1 + rng.integers(n_styles - 1, size=n_pairs)) % n_styles
    ann_idx = rng.integers(len(annotators), size=n_pairs)
    utilities = np.array([[c.utility for c in row] for row in completions])
    delta_u = utilities[prompt_idx, style_a] - utilities[prompt_idx, style_b]
    betas = np.array([a.beta for a in annotators])[ann_idx]
    flips = np.array([a.flip_prob for a in annotators])[ann_idx]
    a_chosen = rng.random(n_pairs) < annotator_preference_probability(delta_u, betas, flips)
    margins = np.round(np.abs(betas * delta_u) * np.exp(0.25 * rng.standard_normal(n_pairs)), 3)
    ids = _unique_hex_ids(rng, n_pairs, "pair-")
    pairs = []
    for k, (i, sa, sb, j) in enumerate(
        zip(prompt_idx.tolist(), style_a.tolist(), style_b.tolist(), ann_idx.tolist(), strict=True)
    ):
        a, b = completions[i][sa].text, completions[i][sb].text
        chosen, rejected = (a, b) if a_chosen[k] else (b, a)
        pairs.append(
            {
                "pair_id": ids[k],
                "prompt_id": prompts[i]["prompt_id"],
                "prompt": prompts[i]["prompt"],
                "chosen": chosen,
                "rejected": rejected,
                "annotator_id": annotators[j].id,
                "margin": float(margins[k]),
            }
        )
    return pairs


# --- the world -------------------------------------------------------------------------------


@dataclass
class TextWorld:
    """Prompts, preference pairs and annotators of one simulated text world, with ground truth."""

    prompts: list[dict[str, str]]
    pairs: list[dict[str, Any]]
    annotators: list[Annotator]
    _prompts_by_id: dict[str, dict[str, str]] = field(init=False, repr=False)
    _completions: dict[str, list[Completion]] = field(init=False, repr=False, default_factory=dict)

    def __post_init__(self) -> None:
        self._prompts_by_id = {p["prompt_id"]: p for p in self.prompts}

    def prompt_by_id(self, prompt_id: str) -> dict[str, str]:
        return self._prompts_by_id[prompt_id]

    def annotator_by_id(self, annotator_id: str) -> Annotator:
        for annotator in self.annotators:
            if annotator.id == annotator_id:
                return annotator
        raise KeyError(f"unknown annotator {annotator_id!r}")

    def completions(self, prompt_id: str) -> list[Completion]:
        if prompt_id not in self._completions:
            self._completions[prompt_id] = make_completions(self.prompt_by_id(prompt_id))
        return self._completions[prompt_id]

    def utility(self, prompt_id: str, completion: str) -> float:
        return utility(self.prompt_by_id(prompt_id), completion)

    def is_correct(self, prompt_id: str, completion: str) -> bool:
        return is_correct(self.prompt_by_id(prompt_id), completion)

    def preference_probability(
        self, prompt_id: str, a: str, b: str, annotator: str | None = None
    ) -> float:
        """q_j(a, b) for annotator id ``annotator``; for ``None``, the mean over all annotators."""
        pool = self.annotators if annotator is None else self.annotator_by_id(annotator)
        return preference_probability(self.prompt_by_id(prompt_id), a, b, pool)


def generate_text_world(seed: int, n_prompts: int, n_pairs: int, n_annotators: int) -> TextWorld:
    """The text world for ``seed``; prompts, annotators and pairs use independent child streams
    of ``SeedSequence(seed)``, so e.g. changing ``n_pairs`` leaves the prompts unchanged."""
    prompt_seq, annotator_seq, pair_seq = np.random.SeedSequence(seed).spawn(3)
    prompts = generate_prompts(np.random.default_rng(prompt_seq), n_prompts)
    annotators = sample_annotators(np.random.default_rng(annotator_seq), n_annotators)
    world = TextWorld(prompts=prompts, pairs=[], annotators=annotators)
    completions = [world.completions(p["prompt_id"]) for p in prompts]
    world.pairs = sample_preference_pairs(
        np.random.default_rng(pair_seq), prompts, completions, annotators, n_pairs
    )
    return world
