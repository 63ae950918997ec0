"""The README's two commands work from a clean clone (fresh .venv, nothing pre-installed)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess

import pytest

from tests._lm import tiny_pipeline_toml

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
    config = tmp_path / "tiny.toml"  # the default sizes take 7 minutes: measured by hand
    config.write_text(tiny_pipeline_toml(clone / "demo-out"))
    demo = subprocess.run(
        ["make", "demo", f"DEMO_ARGS=--config {config}"],
        cwd=clone,
        env=env,
        capture_output=True,
        text=True,
        timeout=1800,
    )
    assert demo.returncode == 0, demo.stdout[-3000:] + demo.stderr[-3000:]
    for shown in ("records per topic", "true value=", "decision", "run report:"):
        assert shown in demo.stdout, f"make demo did not print {shown!r}"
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
