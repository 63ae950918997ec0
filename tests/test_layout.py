"""Repository layout rules of DESIGN.md."""

from __future__ import annotations

import json
import subprocess
import sys

from jsonschema import Draft202012Validator

from pipeline.schemas import RECORD_KINDS, schemas_dir


def test_hf_datasets_importable_from_repo_root(repo_root):
    # datasets/ is a data folder; it must not shadow the Hugging Face package.
    code = (
        "import datasets, sys; print(datasets.__file__); assert hasattr(datasets, 'load_from_disk')"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=repo_root, capture_output=True, text=True, check=True
    )
    assert "site-packages" in result.stdout


def test_no_python_in_datasets(repo_root):
    assert not list((repo_root / "datasets").rglob("*.py"))


def test_schemas_are_valid_and_versioned(repo_root):
    assert schemas_dir() == repo_root / "datasets" / "schemas"
    for kind in RECORD_KINDS:
        schema = json.loads((schemas_dir() / f"{kind}.schema.json").read_text())
        Draft202012Validator.check_schema(schema)
        assert schema["title"] == kind and schema["x-version"] == 1
        assert schema["$id"].endswith(f"/{kind}/1")


def test_dataset_card_explains_every_field(repo_root):
    card = (repo_root / "datasets" / "README.md").read_text()
    for kind in RECORD_KINDS:
        schema = json.loads((schemas_dir() / f"{kind}.schema.json").read_text())
        for field in schema["properties"]:
            assert f"`{field}" in card, f"{kind}.{field} not in the dataset card"
    assert "Never features" in card
