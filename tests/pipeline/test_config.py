"""Configs: presets derive from one base; overrides are checked key by key."""

import json

import pytest

from pipeline.config import (
    PRESETS,
    ReconstructionConfig,
    apply_overrides,
    parse_assignment,
    preset,
    resolve,
)
from pipeline.errors import ConfigError


def test_every_preset_validates_and_records_its_name():
    for name in PRESETS:
        config = preset(name)
        assert config.preset == name
        assert isinstance(config, ReconstructionConfig)


def flatten(tree: dict, prefix: str = "") -> dict:
    flat = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            flat.update(flatten(value, f"{prefix}{key}."))
        else:
            flat[prefix + key] = value
    return flat


def test_presets_differ_only_where_they_say():
    base = flatten(ReconstructionConfig().model_dump())
    for name, overrides in PRESETS.items():
        expected = {**base, **flatten(overrides), "preset": name}
        got = flatten(preset(name).model_dump())
        assert got == {
            k: type(got[k])(v) if isinstance(v, tuple) else v for k, v in expected.items()
        }, name


def test_parse_assignment_types_values():
    assert parse_assignment("poses.max_num_features=2000") == {"poses": {"max_num_features": 2000}}
    assert parse_assignment("data.downscale=2.5") == {"data": {"downscale": 2.5}}
    assert parse_assignment("method=bog") == {"method": "bog"}
    with pytest.raises(ConfigError, match="key.path=value"):
        parse_assignment("poses.matcher")


def test_unknown_key_names_the_key_and_the_allowed_ones():
    with pytest.raises(ConfigError) as err:
        resolve("tiny", assignments=["poses.matchr=exhaustive"])
    assert "poses.matchr" in str(err.value) and "matcher" in str(err.value)
    with pytest.raises(ConfigError, match="unknown config key 'colour'"):
        apply_overrides(ReconstructionConfig(), {"colour": 1})


def test_bad_value_names_the_key_and_the_allowed_values():
    with pytest.raises(ConfigError) as err:
        resolve("tiny", assignments=["poses.matcher=fastest"])
    message = str(err.value)
    assert "poses.matcher" in message and "exhaustive" in message and "fastest" in message
    with pytest.raises(ConfigError, match="data.downscale"):
        resolve("tiny", assignments=["data.downscale=0.5"])


def test_section_cannot_be_set_to_a_scalar():
    with pytest.raises(ConfigError, match="is a section"):
        resolve("tiny", assignments=["poses=3"])


def test_unknown_preset():
    with pytest.raises(ConfigError, match="tiny, preview, standard, paper"):
        preset("huge")


def test_file_then_assignments_then_method(tmp_path):
    path = tmp_path / "job.yaml"
    path.write_text("preset: tiny\nposes:\n  matcher: sequential\n  max_num_features: 1000\n")
    config = resolve("paper", method="bog", file=path, assignments=["poses.max_num_features=3000"])
    assert config.preset == "tiny"
    assert config.poses.matcher == "sequential"
    assert config.poses.max_num_features == 3000
    assert config.method == "bog"
    # A resolved config survives a JSON round trip (it is saved with each job).
    again = ReconstructionConfig.model_validate(json.loads(config.model_dump_json()))
    assert again == config


def test_bad_config_file(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text("{not json")
    with pytest.raises(ConfigError, match="not valid json"):
        resolve(file=path)
    with pytest.raises(ConfigError, match="cannot read"):
        resolve(file=tmp_path / "missing.yaml")
