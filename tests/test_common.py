"""What every command shares: pydantic's errors named by field, -p pairs as nested data, configs in layers."""

from __future__ import annotations

import json

import pytest
from pydantic import BaseModel, Field, ValidationError, field_validator

from services.common import ConfigError, describe, load_config, parse_overrides, problems


class Inner(BaseModel):
    radius_m: float = Field(1.0, gt=0)
    passes: int = 2


class Outer(BaseModel):
    name: str = "default"
    speed_mps: float = 5.0
    inner: Inner = Inner()

    @field_validator("name")
    @classmethod
    def _no_spaces(cls, value: str) -> str:
        if " " in value:
            raise ValueError("no spaces, please")
        return value


def errors_of(data) -> ValidationError:
    with pytest.raises(ValidationError) as caught:
        Outer.model_validate(data)
    return caught.value


def test_describe_names_each_field_path_and_reason_without_pydantics_prefix():
    exc = errors_of({"inner": {"radius_m": -1, "passes": "two"}, "name": "a b"})
    found = problems(exc)
    assert found == [
        "name: no spaces, please",
        "inner.radius_m: Input should be greater than 0",
        "inner.passes: Input should be a valid integer, unable to parse string as an integer",
    ]
    assert describe(exc) == "; ".join(found)
    assert describe(exc, first_only=True) == "name: no spaces, please"


def test_describe_calls_an_error_of_the_whole_document_the_top_level():
    assert describe(errors_of([1, 2])).startswith("(top level): ")


def test_overrides_nest_on_dots_and_stay_strings_for_pydantic_to_convert():
    assert parse_overrides(["speed_mps=7", "inner.radius_m = 2.5", "inner.passes=3", "name=a=b"]) == {
        "speed_mps": "7",
        "inner": {"radius_m": "2.5", "passes": "3"},
        "name": "a=b",
    }


@pytest.mark.parametrize("pair", ["speed_mps", "=3", "inner..radius_m=1", "inner.=1"])
def test_an_override_that_is_not_key_equals_value_is_named_with_an_example(pair):
    with pytest.raises(ConfigError, match=r"-p .*expected KEY=VALUE, e\.g\. -p r_kd=5"):
        parse_overrides([pair])


def test_an_override_that_sets_a_value_and_keys_under_it_is_refused():
    with pytest.raises(ConfigError, match="inner is set to a value and also has keys"):
        parse_overrides(["inner=3", "inner.passes=2"])


def test_a_config_layers_defaults_then_the_file_then_p_then_flags(tmp_path):
    path = tmp_path / "outer.yaml"
    path.write_text("name: from-file\nspeed_mps: 6\ninner:\n  radius_m: 3\n  passes: 4\n")
    assert load_config(Outer) == Outer()
    assert load_config(Outer, path) == Outer(name="from-file", speed_mps=6, inner=Inner(radius_m=3, passes=4))
    layered = load_config(Outer, path, ["speed_mps=7", "inner.passes=5"], {"speed_mps": 8.0, "name": None})
    # -p beats the file key by key (inner.radius_m stays the file's), a flag beats -p, a None flag was not given
    assert layered == Outer(name="from-file", speed_mps=8.0, inner=Inner(radius_m=3, passes=5))


def test_a_json_config_reads_like_yaml(tmp_path):
    path = tmp_path / "outer.json"
    path.write_text(json.dumps({"inner": {"passes": 9}}))
    assert load_config(Outer, path).inner.passes == 9


def test_a_bad_config_file_is_named_with_the_field_and_the_reason(tmp_path):
    path = tmp_path / "outer.yaml"
    path.write_text("inner:\n  radius_m: -2\n")
    with pytest.raises(ConfigError) as caught:
        load_config(Outer, path)
    assert str(caught.value) == f"{path}: inner.radius_m: Input should be greater than 0"
    path.write_text("inner:\n  radius_m: 2\n")
    with pytest.raises(ConfigError, match=f"^{path} with -p: inner.passes: Input should be a valid integer"):
        load_config(Outer, path, ["inner.passes=many"])
    with pytest.raises(ConfigError, match="^-p: speed_mps: "):
        load_config(Outer, None, ["speed_mps=fast"])


@pytest.mark.parametrize(
    ("name", "content", "reason"),
    [
        ("outer.yaml", "inner: [unclosed\n", "not valid YAML: .* at line 2 column 1"),
        ("outer.json", "{", "not valid JSON: .* at line 1 column 2"),
        ("outer.yaml", "- 1\n- 2\n", "expected a mapping of settings, got list"),
        ("outer.toml", "name = 'x'\n", "expected a .json, .yaml or .yml file"),
    ],
)
def test_a_file_that_is_not_a_mapping_of_settings_is_named(tmp_path, name, content, reason):
    path = tmp_path / name
    path.write_text(content)
    with pytest.raises(ConfigError, match=reason) as caught:
        load_config(Outer, path)
    assert str(caught.value).startswith(f"{path}: ")
    assert "\n" not in str(caught.value)  # one line, not PyYAML's several


def test_a_missing_config_file_is_named(tmp_path):
    with pytest.raises(ConfigError, match="nope.yaml: no such file"):
        load_config(Outer, tmp_path / "nope.yaml")


def test_an_empty_config_file_means_the_defaults(tmp_path):
    path = tmp_path / "empty.yaml"
    path.write_text("")
    assert load_config(Outer, path) == Outer()


def test_a_bad_flag_is_named_by_the_flag_and_its_field(tmp_path):
    with pytest.raises(ConfigError) as caught:
        load_config(Outer, flags={"speed_mps": "fast"}, flag_names={"speed_mps": "--speed", "name": "--name"})
    assert (
        str(caught.value) == "--speed (speed_mps): Input should be a valid number, unable to parse string as a number"
    )
    path = tmp_path / "outer.yaml"
    path.write_text("name: a b\n")
    with pytest.raises(ConfigError) as caught:  # the name came from the file, not from --name
        load_config(Outer, path, flags={"name": None}, flag_names={"name": "--name"})
    assert str(caught.value) == f"{path}: name: no spaces, please"
