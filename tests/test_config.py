"""Config errors name the file, the key path and the allowed values, before any work."""

from __future__ import annotations

import tomllib

import pytest

from models.alignment.config import LMLoopConfig, PPOConfig
from pipeline.cli import EXIT_CONFIG, main
from pipeline.config import (
    ConfigError,
    PipelineConfig,
    RewardSpec,
    SimulateConfig,
    default_config_toml,
    load_config,
)


def _write(tmp_path, text: str):
    path = tmp_path / "pipeline.toml"
    path.write_text(text)
    return path


def _error(tmp_path, text: str) -> str:
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    message = str(exc.value)
    assert str(path) in message
    return message


def test_valid_file_overrides_defaults(tmp_path):
    cfg = load_config(_write(tmp_path, "[simulate]\nsessions = 12\n[reward]\ntau = 0.25\n"))
    assert cfg.simulate.sessions == 12 and cfg.reward.tau == 0.25
    assert cfg.simulate.users == PipelineConfig().simulate.users


def test_unknown_key_names_key_and_allowed_keys(tmp_path):
    message = _error(tmp_path, "[simulate]\nsesions = 12\n")
    assert "simulate.sesions: unknown key" in message
    assert "sessions" in message.split("allowed keys here:")[1]


def test_unknown_nested_key(tmp_path):
    message = _error(tmp_path, "[simulate.faults]\nnan_rate = 0.1\n")
    assert "simulate.faults.nan_rate: unknown key" in message and "nan" in message


def test_unknown_section(tmp_path):
    message = _error(tmp_path, "[simulte]\nsessions = 1\n")
    assert "simulte: unknown key" in message and "simulate" in message


def test_wrong_type_names_key_and_expected_type(tmp_path):
    message = _error(tmp_path, '[simulate]\nsessions = "many"\n')
    assert "simulate.sessions" in message and "expected int" in message and "'many'" in message


def test_string_number_is_a_wrong_type(tmp_path):
    message = _error(tmp_path, '[reward]\ntau = "0.3"\n')
    assert "reward.tau" in message


def test_out_of_range_names_key_and_bounds(tmp_path):
    message = _error(tmp_path, "[reward]\ntau = 1.5\n")
    assert "reward.tau" in message and ">= 0.0 and <= 1.0" in message and "1.5" in message


def test_literal_lists_allowed_values(tmp_path):
    message = _error(tmp_path, '[simulate]\nformat = "csv"\n')
    assert "simulate.format" in message and "'mcap', 'jsonl', 'parquet'" in message


def test_every_problem_is_reported_at_once(tmp_path):
    message = _error(tmp_path, "[simulate]\nsessions = 0\nfiles = -1\n")
    assert "simulate.sessions" in message and "simulate.files" in message


def test_one_problem_is_one_line_and_several_are_one_line_each(tmp_path):
    assert _error(tmp_path, "[ope.fqe]\nbatch_size = 2_000_000\n") == (
        f"invalid configuration: {tmp_path / 'pipeline.toml'}: ope.fqe.batch_size: Input should "
        "be less than or equal to 1048576 (got 2000000); expected int >= 1 and <= 1048576"
    )
    lines = _error(tmp_path, "[ope.fqe]\nbatch_size = 0\nhidden_sizes = [8, 0]\n").splitlines()
    assert lines[0] == "invalid configuration:"
    assert [line.split(": ")[1] for line in lines[1:]] == [
        "ope.fqe.hidden_sizes.1",
        "ope.fqe.batch_size",
    ]


def test_cross_field_check(tmp_path):
    message = _error(
        tmp_path, '[simulate]\nformat = "jsonl"\n[simulate.faults]\nbad_crc_files = 1\n'
    )
    assert "bad_crc_files needs format = 'mcap'" in message


def test_bad_toml_and_missing_file(tmp_path):
    message = _error(tmp_path, "[simulate\n")
    assert "not valid TOML" in message
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "absent.toml")


def test_dotted_overrides_are_validated():
    assert load_config(None, {"simulate.sessions": 5}).simulate.sessions == 5
    with pytest.raises(ConfigError, match="simulate.sessions"):
        load_config(None, {"simulate.sessions": -5})


def test_default_toml_documents_every_key_and_round_trips():
    text = default_config_toml()
    assert PipelineConfig.model_validate(tomllib.loads(text)) == PipelineConfig()
    for name, field in SimulateConfig.model_fields.items():
        if name != "faults":  # an unset default is a commented line (TOML has no null)
            shown = f"\n{name} = " in text or f"\n# {name} = " in text
            assert shown and field.description in text


def test_reward_spec_hash_changes_with_spec():
    assert RewardSpec().spec_hash() == RewardSpec().spec_hash()
    assert RewardSpec(tau=0.2).spec_hash() != RewardSpec().spec_hash()


def test_cli_reports_config_error_before_work(tmp_path, capsys):
    path = _write(tmp_path, "[simulate]\nsessions = 0\n")
    out = tmp_path / "logs"
    assert main(["simulate", "--config", str(path), "--out", str(out)]) == EXIT_CONFIG
    err = capsys.readouterr().err
    assert "simulate.sessions" in err and str(path) in err
    assert not out.exists()


def test_a_partial_section_keeps_that_sections_own_defaults(tmp_path):
    """`[align.ppo.loop] threads = 2` changes the threads only: PPO's loop keeps its own
    defaults (60 steps, batch 32, its learning rate), not the generic loop's (300, 16, 1e-3);
    an override behaves the same; a table of weights given by the user replaces the default
    table whole instead of being merged with it."""
    path = tmp_path / "c.toml"
    path.write_text("[align.ppo.loop]\nthreads = 2\n[align.grpo.rewards]\nverifier = 2.0\n")
    config = load_config(path, {"align.dpo.loop.threads": 2})
    default = load_config(None)
    for kind in ("ppo", "dpo"):
        loop = getattr(config.align, kind).loop
        assert loop.threads == 2
        assert loop.model_dump(exclude={"threads"}) == getattr(default.align, kind).loop.model_dump(
            exclude={"threads"}
        )
    generic = LMLoopConfig(threads=2)
    assert config.align.ppo.loop == PPOConfig().loop.model_copy(update={"threads": 2}) != generic
    assert config.align.grpo.rewards == {"verifier": 2.0}


def test_rl_reward_weights_name_known_functions_and_one_is_non_zero(tmp_path):
    assert "unknown reward 'brevity'" in _error(tmp_path, "[align.grpo.rewards]\nbrevity = 1.0\n")
    assert "no reward function has a non-zero weight" in _error(
        tmp_path, "[align.ppo.rewards]\nreward_model = 0.0\n"
    )
