"""The README's two commands work from a clean clone (fresh .venv, nothing pre-installed)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess

import pytest

INNER = "RLPIPE_INNER_CLONE"


@pytest.mark.timeout(1800)  # make demo and make test in a fresh clone, beside the other tests
@pytest.mark.skipif(os.environ.get(INNER) == "1", reason="already inside a clean clone")
def test_readme_commands_from_clean_clone(repo_root, tmp_path):
    if not (repo_root / ".git").exists() or shutil.which("git") is None:
        pytest.skip("not a git checkout")
    readme = (repo_root / "README.md").read_text()
    commands = re.findall(r"^make (\w+)", readme, flags=re.M)
    assert commands == ["demo", "test"], "README shows exactly the two commands"
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", str(repo_root), str(clone)], check=True)
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH")}
    env[INNER] = "1"
    demo = subprocess.run(
        ["make", "demo"], cwd=clone, env=env, capture_output=True, text=True, timeout=1800
    )
    assert demo.returncode == 0, demo.stdout[-3000:] + demo.stderr[-3000:]
    assert "records per topic" in demo.stdout and "true value=" in demo.stdout
    assert (clone / ".venv" / "bin" / "rlpipe").exists()
    test = subprocess.run(
        ["make", "test", "PYTEST_ARGS=-q tests/test_layout.py tests/test_config.py"],
        cwd=clone,
        env=env,
        capture_output=True,
        text=True,
        timeout=1800,
    )
    assert test.returncode == 0, test.stdout[-3000:] + test.stderr[-3000:]
    assert re.search(r"\d+ passed", test.stdout)
