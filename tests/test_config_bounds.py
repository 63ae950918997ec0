"""Every size, count and resample setting has an upper bound, and going past it is a one-line
config error that names the file, the key and the bound (issue 27, item 7).

The fields are found by walking the pydantic models, so a new unbounded integer fails here
before it can hang a stage: an int field (or an int inside a list, dict or Optional) must carry
``le``/``lt``, a list of ints a ``max_length``, unless ``UNBOUNDED`` names it and says why.
"""

from __future__ import annotations

import typing
from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel, ValidationError

from evals.gates.policy import GatePolicy
from pipeline.cli import EXIT_CONFIG, main
from pipeline.config import (
    ConfigError,
    PipelineConfig,
    RewardSpec,
    format_validation_error,
    load_config,
    parse_config,
)
from pipeline.stages.gate import load_gate_policy
from tests._lm import tiny_pipeline_toml

REPO = Path(__file__).resolve().parent.parent

# (model, field) whose integers are not sizes or counts, so no bound is needed.
UNBOUNDED: set[tuple[type[BaseModel], str]] = {
    # Identifier compared with logged action ids; nothing is sized or iterated by it.
    (RewardSpec, "silent_action"),
    # The model itself refuses every value but GATE_POLICY_VERSION.
    (GatePolicy, "version"),
}
UNBOUNDED_NAMES = {
    # Seeds: any non-negative integer TOML can write seeds numpy and torch; no loop runs over it.
    "seed",
}
MINIMAL_POLICY: dict[str, Any] = {
    "checks": [{"name": "value holds", "metric": "policy_value", "role": "guardrail"}]
}


def _strip_optional(annotation: Any) -> Any:
    args = typing.get_args(annotation)
    if type(None) in args and len(args) == 2:
        return next(a for a in args if a is not type(None))
    return annotation


def _has(metadata: list[Any], name: str) -> Any:
    return next((getattr(m, name) for m in metadata if getattr(m, name, None) is not None), None)


def _unannotated(annotation: Any) -> tuple[Any, list[Any]]:
    if typing.get_origin(annotation) is not typing.Annotated:
        return annotation, []
    base, *extras = typing.get_args(annotation)
    return base, [m for e in extras for m in getattr(e, "metadata", [e])]


def int_settings(model: type[BaseModel], prefix: str = "") -> list[dict[str, Any]]:
    """Every integer setting reachable from ``model``: its dotted key (``[]`` for a list
    entry), how it is held (``int``, ``item`` of a list, ``length`` of a list of ints), its
    upper bound or None, and whether ``UNBOUNDED`` exempts it."""
    found: list[dict[str, Any]] = []
    for name, field in model.model_fields.items():
        exempt = (model, name) in UNBOUNDED or name in UNBOUNDED_NAMES
        found += _settings(field.annotation, list(field.metadata), prefix + name, exempt)
    return found


def _settings(annotation: Any, metadata: list[Any], key: str, exempt: bool) -> list[dict]:
    annotation, extra = _unannotated(_strip_optional(annotation))
    metadata = metadata + extra
    origin = typing.get_origin(annotation)
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return int_settings(annotation, key + ".")
    if origin in (list, tuple, set):
        inner = _settings(typing.get_args(annotation)[0], [], key + "[]", exempt)
        if any(s["kind"] in ("int", "item") and s["key"] == key + "[]" for s in inner):
            for s in inner:
                if s["key"] == key + "[]":
                    s["kind"] = "item"
            most = _has(metadata, "max_length")
            inner.append({"key": key, "kind": "length", "bound": most, "exempt": exempt})
        return inner
    if origin is dict:
        return _settings(typing.get_args(annotation)[1], [], key + "{}", exempt)
    if annotation is int:
        bound = _has(metadata, "le")
        if bound is None and _has(metadata, "lt") is not None:
            bound = _has(metadata, "lt") - 1
        return [{"key": key, "kind": "int", "bound": bound, "exempt": exempt}]
    return []


PIPELINE_SETTINGS = int_settings(PipelineConfig)
POLICY_SETTINGS = int_settings(GatePolicy)


def test_the_walk_finds_unbounded_integers_wherever_they_are():
    class Inner(BaseModel):
        width: int

    class Probe(BaseModel):
        count: int
        sizes: list[int]
        by_name: dict[str, int | None]
        inner: Inner
        seed: int

    flagged = {s["key"] for s in int_settings(Probe) if s["bound"] is None and not s["exempt"]}
    assert flagged == {"count", "sizes[]", "sizes", "by_name{}", "inner.width"}
    keys = {s["key"] for s in PIPELINE_SETTINGS}
    assert {"ope.fqe.hidden_sizes[]", "ope.fqe.hidden_sizes", "ope.fqe.batch_size"} <= keys
    assert "checks[].min_units" in {s["key"] for s in POLICY_SETTINGS}


@pytest.mark.parametrize("model", [PipelineConfig, GatePolicy], ids=lambda m: m.__name__)
def test_every_size_and_count_setting_has_an_upper_bound(model):
    settings = int_settings(model)
    missing = [s["key"] for s in settings if s["bound"] is None and not s["exempt"]]
    assert missing == []


def _nested(key: str, value: Any) -> dict[str, Any]:
    *parents, leaf = key.split(".")
    data: dict[str, Any] = {leaf: value}
    for part in reversed(parents):
        data = {part: data}
    return data


def _too_big(setting: dict[str, Any]) -> tuple[str, Any, str, str]:
    """(TOML key, a value past the bound, the key the error names, the bound it states)."""
    bound = setting["bound"]
    if setting["kind"] == "length":
        return setting["key"], [1] * (bound + 1), setting["key"], f"at most {bound} entries"
    if setting["kind"] == "item":
        key = setting["key"].removesuffix("[]")
        return key, [bound + 1], f"{key}.0", f"<= {bound}"
    return setting["key"], bound + 1, setting["key"], f"<= {bound}"


def _bounded(settings: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [s for s in settings if s["bound"] is not None and "{}" not in s["key"]]


@pytest.mark.parametrize("setting", _bounded(PIPELINE_SETTINGS), ids=lambda s: s["key"])
def test_a_pipeline_value_past_its_bound_is_one_line_naming_file_key_and_bound(setting):
    key, value, named, bound = _too_big(setting)
    with pytest.raises(ConfigError) as exc:
        parse_config(_nested(key, value), "run.toml")
    message = str(exc.value)
    assert "\n" not in message
    assert message.startswith(f"invalid configuration: run.toml: {named}: ")
    assert bound in message


@pytest.mark.parametrize("setting", _bounded(POLICY_SETTINGS), ids=lambda s: s["key"])
def test_a_gate_policy_value_past_its_bound_is_one_line_naming_file_key_and_bound(setting):
    key, value, named, bound = _too_big(setting)
    policy = {"checks": [dict(MINIMAL_POLICY["checks"][0])]}
    if key.startswith("checks[]."):
        policy["checks"][0][key.removeprefix("checks[].")] = value
        named = named.replace("checks[]", "checks.0")
    else:
        policy[key] = value
    with pytest.raises(ValidationError) as exc:
        GatePolicy.model_validate(policy)
    message = format_validation_error(exc.value, "gate.toml", GatePolicy, "gate policy")
    assert "\n" not in message
    assert message.startswith(f"invalid gate policy: gate.toml: {named}: ")
    assert bound in message


@pytest.mark.parametrize("value", ["1e9", "1_000_000_000"])
def test_cli_refuses_a_gate_policy_with_a_billion_resamples(tmp_path, capsys, value):
    policy = tmp_path / "gate.toml"
    policy.write_text(
        f'resamples = {value}\n[[checks]]\nname = "v"\nmetric = "policy_value"\n'
        'role = "guardrail"\n'
    )
    out = tmp_path / "decision"
    (tmp_path / "metrics.json").write_text("[]")
    argv = ["gate", "--records", str(tmp_path), "--policy", str(policy), "--out", str(out)]
    assert main(argv) == EXIT_CONFIG
    got = "1000000000.0" if value == "1e9" else "1000000000"
    problem = (
        "Input should be a valid integer"
        if value == "1e9"
        else "Input should be less than or equal to 100000"
    )
    assert capsys.readouterr().err.splitlines() == [
        f"rlpipe: invalid gate policy: {policy}: resamples: {problem} (got {got}); "
        "expected int >= 100 and <= 100000"
    ]
    assert not out.exists()


def test_cli_refuses_a_billion_wide_fqe_layer_before_any_work(tmp_path, capsys):
    config = tmp_path / "run.toml"
    config.write_text("[ope.fqe]\nhidden_sizes = [1_000_000_000]\n")
    root = tmp_path / "store"
    assert main(["run", "--config", str(config), "--root", str(root), "--dry-run"]) == EXIT_CONFIG
    assert capsys.readouterr().err.splitlines() == [
        f"rlpipe: invalid configuration: {config}: ope.fqe.hidden_sizes.0: Input should be less "
        "than or equal to 65536 (got 1000000000); expected int >= 1 and <= 65536"
    ]
    assert not root.exists()


def test_shipped_and_test_configs_are_within_the_bounds(tmp_path):
    assert load_config(None) == PipelineConfig()
    for toml in sorted((REPO / "bench").glob("*.toml")):
        load_config(toml)
    (tmp_path / "tiny.toml").write_text(tiny_pipeline_toml(tmp_path / "root"))
    load_config(tmp_path / "tiny.toml")
    for policy in sorted((REPO / "pipeline" / "gates").glob("*.toml")):
        load_gate_policy(policy)
