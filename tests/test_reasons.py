"""The reason codes have one home, pipeline/io/reasons.py: datasets/README.md lists exactly
its codes with their meanings, and the io package names a code only through it."""

from __future__ import annotations

import ast
import re
from pathlib import Path

from pipeline.io import reasons
from pipeline.io.reasons import FILE_REASONS, MEANINGS, RECORD_REASONS, RELATION_REASONS

ROOT = Path(__file__).resolve().parents[1]
IO = ROOT / "pipeline" / "io"
README = ROOT / "datasets" / "README.md"
# what takes a reason code, and at which position (or as ``code=`` or ``reason=``)
CODE_TAKERS = {"Rejection": 0, "SourceIssue": 0, "_Damage": 0, "_reject": 2, "reject": 2}
CODE_TAKERS["QuarantineRow"] = 3
CODE_KEYWORDS = {"code", "reason"}


def test_codes_are_distinct_stable_strings():
    groups = [RECORD_REASONS, RELATION_REASONS, FILE_REASONS]
    assert sum(map(len, groups)) == len(MEANINGS) == 27
    for code, meaning in MEANINGS.items():
        assert re.fullmatch(r"[a-z0-9]+(_[a-z0-9]+)*", code)
        assert getattr(reasons, code.upper()) == code
        assert meaning and "\n" not in meaning and "|" not in meaning


def test_readme_lists_every_code_with_its_meaning():
    text = README.read_text("utf-8")
    assert reasons.markdown_table() in text
    listed = re.findall(r"^\| `([a-z0-9_]+)` \| (?:record|file) \| ", text, flags=re.MULTILINE)
    assert listed == list(MEANINGS)


def _string_codes(tree: ast.AST) -> set[tuple[int, str]]:
    """Reason codes written as string literals, and any literal where a code is taken."""
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and node.value in MEANINGS:
            found.add((node.lineno, node.value))
        if isinstance(node, ast.Call):
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            if name not in CODE_TAKERS:
                continue
            at = CODE_TAKERS[name]
            args = [k.value for k in node.keywords if k.arg in CODE_KEYWORDS]
            args += node.args[at : at + 1]
            found |= {(a.lineno, a.value) for a in args if isinstance(a, ast.Constant)}
    return found


def test_a_code_written_as_a_string_is_found():
    source = 'raise Rejection("too_deep", "x")\nSourceIssue(code="new_code")\nf(x, "too_deep")'
    assert _string_codes(ast.parse(source)) == {(1, "too_deep"), (2, "new_code"), (3, "too_deep")}


def test_the_io_package_names_codes_only_through_the_registry():
    bare = {
        f"{path.name}:{line}: {code}"
        for path in IO.glob("*.py")
        if path.name != "reasons.py"
        for line, code in _string_codes(ast.parse(path.read_text("utf-8")))
    }
    assert not bare, "reason codes written as strings instead of pipeline.io.reasons names"
