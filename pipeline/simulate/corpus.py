"""The pretraining corpus the simulator writes: worked instances of its task families and filler.

A base model for the text world should already do part of its tasks, as a real RLHF pipeline
starts from a pretrained LM. The corpus teaches the skills, never the logged prompts: every
instance is a fresh task (``sample_task`` on the corpus's own random stream) whose canonical
prompt is none of the ``excluded`` ones (the simulator excludes every logged prompt, whatever its
split), rendered in one of several phrasings so the skill, not one template, is what is learnt:

- the task's own format (``prompt`` newline ``answer``), as SFT and evaluation use it;
- question and answer (``Q: … / A: …``), a sentence ("… so the answer is …"), an equation for
  arithmetic, a ``print(…)`` transcript for code, a worked solution with its steps;
- filler: short prose about code and arithmetic, so the model also sees ordinary sentences.

A document is one instance (so that, as in SFT and evaluation, the end of the answer is the end of
the document) or one filler paragraph. The corpus is a pure function of
``(seed, n_documents, excluded)``.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Collection, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.simulate.text import TASK_TYPES, WORDS, TextWorld, evaluate_expression, sample_task

FILLER_FRACTION = 0.1
MAX_DRAWS_PER_INSTANCE = 1000

_QUESTION_PREFIXES = ("Q: ", "Question: ", "")
_ANSWER_PREFIXES = ("A: ", "Answer: ")
_SUBJECTS = (
    "The function",
    "This module",
    "A good test",
    "The parser",
    "Every request",
    "The cache",
    "A short loop",
    "The build",
)
_VERBS = (
    "reads",
    "checks",
    "returns",
    "counts",
    "sorts",
    "copies",
    "stores",
    "compares",
)
_OBJECTS = (
    "each line of the file",
    "the length of the list",
    "the sum of the values",
    "a copy of the string",
    "the first item",
    "the result once",
    "every key in the table",
    "the largest number",
)
_ENDINGS = (
    "before it returns.",
    "and then stops.",
    "so the answer stays the same.",
    "without changing the input.",
    "in a single pass.",
    "and prints the result.",
)


CORPUS_STREAM = 3  # child of SeedSequence(seed) after the text world's prompts, annotators, pairs


def canonical_prompts(records: Sequence[Mapping[str, Any]]) -> set[str]:
    """The prompt texts a corpus must not teach (every ``task.prompt`` and pair prompt)."""
    return {r["prompt"] for r in records}


def write_corpus(path: Path, seed: int, n_documents: int, world: TextWorld) -> dict[str, Any]:
    """Write ``n_documents`` documents as JSONL (``{"text": …}`` per line) to ``path``, none
    teaching a prompt of ``world`` (its task prompts and its pairs' prompts); a summary."""
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(CORPUS_STREAM + 1)[-1])
    excluded = canonical_prompts(world.prompts) | canonical_prompts(world.pairs)
    documents = corpus_documents(rng, n_documents, excluded)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", encoding="utf-8") as fh:
        for text in documents:
            fh.write(json.dumps({"text": text}, ensure_ascii=False) + "\n")
    return {
        "file": path.name,
        "documents": len(documents),
        "characters": sum(len(d) for d in documents),
        "excluded_prompts": len(excluded),
    }


def corpus_documents(
    rng: np.random.Generator, n_documents: int, excluded: Collection[str]
) -> list[str]:
    """``n_documents`` corpus documents; none teaches a task whose prompt is in ``excluded``."""
    documents = []
    for _ in range(n_documents):
        if rng.random() < FILLER_FRACTION:
            documents.append(filler_paragraph(rng))
            continue
        family = TASK_TYPES[int(rng.integers(len(TASK_TYPES)))]
        documents.append(render(rng, fresh_task(rng, family, excluded)))
    return documents


def fresh_task(rng: np.random.Generator, family: str, excluded: Collection[str]) -> dict[str, str]:
    """A random task of ``family`` whose prompt is not in ``excluded``."""
    for _ in range(MAX_DRAWS_PER_INSTANCE):
        task = sample_task(rng, family)
        if task["prompt"] not in excluded:
            return task
    raise ValueError(
        f"no {family} task outside the {len(excluded)} excluded prompts in "
        f"{MAX_DRAWS_PER_INSTANCE} draws: the task space is exhausted"
    )


def render(rng: np.random.Generator, task: Mapping[str, str]) -> str:
    """One worked instance of ``task`` in a phrasing drawn from those of its family."""
    styles = _STYLES[task["task_type"]]
    return styles[int(rng.integers(len(styles)))](rng, task)


def _task_format(rng: np.random.Generator, task: Mapping[str, str]) -> str:
    return f"{task['prompt']}\n{task['answer']}"


def _question_answer(rng: np.random.Generator, task: Mapping[str, str]) -> str:
    q = _QUESTION_PREFIXES[int(rng.integers(len(_QUESTION_PREFIXES)))]
    a = _ANSWER_PREFIXES[int(rng.integers(len(_ANSWER_PREFIXES)))]
    return f"{q}{task['prompt']}\n{a}{task['answer']}"


def _sentence(rng: np.random.Generator, task: Mapping[str, str]) -> str:
    return f"{task['prompt']}\nThe answer is {task['answer']}."


def _equation(rng: np.random.Generator, task: Mapping[str, str]) -> str:
    expression = task["prompt"].removeprefix("Compute ").removesuffix(".")
    return f"{expression} = {task['answer']}"


def _worked_arithmetic(rng: np.random.Generator, task: Mapping[str, str]) -> str:
    """Products first, then sums and differences left to right, one step per clause."""
    terms = task["prompt"].removeprefix("Compute ").removesuffix(".").split()
    steps = []
    while "*" in terms:
        i = terms.index("*")
        value = int(terms[i - 1]) * int(terms[i + 1])
        steps.append(f"{terms[i - 1]} * {terms[i + 1]} = {value}")
        terms[i - 1 : i + 2] = [str(value)]
    while len(terms) > 1:
        value = evaluate_expression(" ".join(terms[:3]))
        steps.append(f"{' '.join(terms[:3])} = {value}")
        terms[:3] = [str(value)]
    return f"{task['prompt']}\n{', '.join(steps)}. The answer is {task['answer']}."


def _print_transcript(rng: np.random.Generator, task: Mapping[str, str]) -> str:
    expression = task["prompt"].removeprefix("What does `").removesuffix("` return?")
    return f">>> print({expression})\n{task['answer']}"


def _string_result(rng: np.random.Generator, task: Mapping[str, str]) -> str:
    return f"{task['prompt']}\nResult: {task['answer']}"


Style = Callable[[np.random.Generator, Mapping[str, str]], str]
_STYLES: Mapping[str, tuple[Style, ...]] = {
    family: (_task_format,) * 4 + others
    for family, others in (
        ("arithmetic", (_question_answer, _equation, _worked_arithmetic)),
        ("string_edit", (_question_answer, _sentence, _string_result)),
        ("code_eval", (_question_answer, _sentence, _print_transcript)),
    )
}


def filler_paragraph(rng: np.random.Generator) -> str:
    """Two to four template sentences about code, with a word or a number in each."""
    sentences = []
    for _ in range(int(rng.integers(2, 5))):
        parts = (_SUBJECTS, _VERBS, _OBJECTS, _ENDINGS)
        words = [p[int(rng.integers(len(p)))] for p in parts]
        name = WORDS[int(rng.integers(len(WORDS)))]
        sentences.append(f"{words[0]} {name} {words[1]} {words[2]} {words[3]}")
    return " ".join(sentences)
