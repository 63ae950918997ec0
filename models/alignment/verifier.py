"""The verifier of ``task.prompt`` answers: does a completion commit to the reference answer?

Shared by verifiable rewards and by LM evaluation (pass rate); the simulator grades with it too.
Standard library only, so it sits below ``evals`` and ``pipeline`` and a foreign venv (the TRL
benchmark worker) can load it by path.
"""

from __future__ import annotations

import re

ANSWER_MARKER = re.compile(r"answer is\s*:?\s*", re.IGNORECASE)


def normalise(text: str) -> str:
    """Whitespace-normalised text: stripped, runs of whitespace collapsed to one space."""
    return " ".join(text.split())


def extract_final_answer(completion: str) -> str | None:
    """The final answer a completion commits to, or ``None`` for an empty completion.

    It is the text after the last "answer is" (optionally followed by ":"), up to the end of that
    sentence (". " or a newline); without that marker, the last non-empty line. One trailing "."
    is dropped and whitespace is normalised. So "42", "42." and "The answer is 42." all give "42".
    """
    text = completion.strip()
    if not text:
        return None
    markers = list(ANSWER_MARKER.finditer(text))
    if markers:
        tail = text[markers[-1].end() :]
        candidate = re.split(r"\.\s|\n", tail, maxsplit=1)[0]
    else:
        candidate = text.splitlines()[-1]
    candidate = candidate.strip()
    return normalise(candidate[:-1] if candidate.endswith(".") else candidate)


def verify(answer: str, completion: str) -> bool:
    """1[extract_final_answer(completion) == normalise(answer)] — exact match, case-sensitive.

    Accepted: the bare answer or "... the answer is X." Rejected: near misses, number words,
    quoted answers, refusals. This is the verifiable (GRPO) reward.
    """
    return extract_final_answer(completion) == normalise(answer)
