"""Config choices typed as ``Literal``: checked when a TOML file or preset is loaded."""

import dataclasses
import typing

import pytest
from cli_helpers import assert_one_line_error, run

from gdna_cli import config as config_module
from gdna_cli.config import PRESETS, Config, ConfigError, ModelConfig, load_config


def test_activations_are_literal_choices():
    hints = typing.get_type_hints(ModelConfig)
    for name in ("occupancy_activation", "skinning_activation"):
        assert typing.get_origin(hints[name]) is typing.Literal
        assert set(typing.get_args(hints[name])) == {"softplus", "relu"}


def test_presets_pass_the_choice_check():
    for name in PRESETS:
        assert load_config(name) is PRESETS[name]


@pytest.mark.parametrize("value, shown", [('"nope"', "got 'nope'"), ('"Softplus"', "got 'Softplus'"), ("1", "got 1")])
def test_toml_value_outside_the_choices_names_field_value_and_choices(tmp_path, value, shown):
    path = tmp_path / "bad.toml"
    path.write_text(f"[model]\noccupancy_activation = {value}\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    message = str(err.value)
    assert "\n" not in message
    assert "ModelConfig.occupancy_activation" in message and "'softplus', 'relu'" in message
    assert message.endswith(shown)


def test_toml_choice_in_the_choices_is_taken(tmp_path):
    path = tmp_path / "good.toml"
    path.write_text('preset = "paper"\n[model]\nskinning_activation = "relu"\n')
    cfg = load_config(path)
    assert cfg.model.skinning_activation == "relu" and cfg.model.occupancy_activation == "softplus"


def test_preset_with_a_value_outside_the_choices_is_refused(monkeypatch):
    broken = dataclasses.replace(PRESETS["paper"], model=dataclasses.replace(ModelConfig(), skinning_activation="tanh"))
    monkeypatch.setitem(config_module.PRESETS, "paper", broken)
    with pytest.raises(ConfigError, match=r"preset paper: ModelConfig.skinning_activation must be one of .*got 'tanh'"):
        load_config("paper")


def test_model_file_config_is_checked_too():
    data = Config().to_dict()
    data["model"]["occupancy_activation"] = "gelu"
    with pytest.raises(ConfigError, match="occupancy_activation"):
        Config.from_dict(data)


def test_train_with_a_bad_choice_is_one_line_exit_2(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('[model]\noccupancy_activation = "nope"\n')
    data = tmp_path / "data"
    data.mkdir()
    code, out = run("train", data, "--config", path, "--out", tmp_path / "run")
    assert_one_line_error(code, out, "ModelConfig.occupancy_activation must be one of 'softplus', 'relu', got 'nope'")


def test_saved_detail_configs_without_real_maps_were_trained_with_block_means():
    data = Config().to_dict()
    assert data["detail"]["real_maps"] == "point" and Config.from_dict(data).detail.real_maps == "point"
    del data["detail"]["real_maps"]
    assert Config.from_dict(data).detail.real_maps == "box"
    assert load_config("cpu-small").detail.real_maps == "point"
