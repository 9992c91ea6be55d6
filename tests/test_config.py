import pytest

from occprophet.config import (ConfigError, allowed_values, list_presets, load_config,
                               parse_override)


def test_every_preset_validates():
    names = list_presets()
    for required in ("paper-nuscenes", "paper-lyft", "paper-r18", "ocfnet-nuscenes",
                     "cpu-smoke", "cpu-demo"):
        assert required in names
    for name in names:
        cfg = load_config(name)
        assert cfg.preset == name


def test_paper_preset_is_the_paper_configuration():
    cfg = load_config("paper-nuscenes")
    assert cfg.grid.label_shape == (512, 512, 40)
    assert cfg.grid.feature_shape == (128, 128, 10)
    assert cfg.grid.feature_voxel == pytest.approx(0.8)
    assert cfg.cameras.image_size == (448, 800) and cfg.cameras.num_cameras == 6
    assert cfg.model.depth_bins == 112 and cfg.model.voxel_channels == 32
    assert cfg.model.backbone == "r34-dcn-gc" and cfg.model.output_frames == 6
    assert load_config("paper-r18").model.backbone == "r18"
    assert load_config("paper-lyft").data.frame_rate_hz == 5.0
    ocf = load_config("ocfnet-nuscenes")
    assert ocf.model.architecture == "ocfnet" and ocf.cameras.image_size == (896, 1600)


def test_overrides_apply_and_parse_types():
    cfg = load_config("cpu-smoke", ["model.forecaster=linear", "model.observer=false",
                                    "train.lr=1e-3", "grid.lower=[-12.8, -12.8, -2.0]"])
    assert cfg.model.forecaster == "linear" and cfg.model.observer is False
    assert cfg.train.lr == pytest.approx(1e-3)
    assert parse_override("model.downsample_layers=2") == ("model.downsample_layers", 2)
    assert load_config("cpu-smoke", {"model.refiner": False}).model.refiner is False


@pytest.mark.parametrize("override, fragments", [
    ("model.forecastr=linear", ["model.forecastr", "did you mean 'forecaster'", "allowed:"]),
    ("modle.backbone=r18", ["modle", "did you mean 'model'"]),
    ("model.representation=voxel", ["model.representation", "'e4a', 'bev' or 'tpv'", "voxel"]),
    ("model.backbone=r101", ["model.backbone", "r34-dcn-gc", "r101"]),
    ("model.downsample_layers=5", ["model.downsample_layers", "less than or equal to 4"]),
    ("model=3", ["is a group", "backbone"]),
    ("model.num_classes=3", ["num_classes=3", "inflated-gmo"]),
    ("grid.label_voxel=0.3", ["grid", "label_voxel"]),
    ("model.backbone", ["key=value"]),
])
def test_bad_configs_name_the_key_and_allowed_values(override, fragments):
    with pytest.raises(ConfigError) as err:
        load_config("cpu-smoke", [override])
    for fragment in fragments:
        assert fragment in str(err.value)


def test_unknown_preset_suggests():
    with pytest.raises(ConfigError, match="did you mean 'paper-nuscenes'"):
        load_config("paper-nuscene")


def test_allowed_values_and_flat_dict():
    assert allowed_values("model.representation") == ("e4a", "bev", "tpv")
    flat = load_config("cpu-smoke").to_flat_dict()
    assert flat["model.backbone"] == "r18" and "train.lr" in flat and "grid.lower" in flat


def test_renamed_recompute_key_still_reads_and_fast_path_takes_yaml_words():
    from occprophet.config import Config, ConfigError, load_config

    old = load_config("cpu-smoke", ["train.activation_checkpointing=[observer,refiner]"])
    assert old.train.recompute == ["observer", "refiner"]
    assert old.train.recompute_stages == {"observer", "refiner"}
    tree = load_config("cpu-smoke").model_dump(mode="json")
    tree["train"]["activation_checkpointing"] = True
    del tree["train"]["recompute"]                 # a checkpoint's meta config from before
    assert Config.model_validate(tree).train.recompute is True
    tree["train"]["recompute"] = False
    with pytest.raises(ValueError, match="train.activation_checkpointing and train.recompute both"):
        Config.model_validate(tree)
    assert load_config("cpu-smoke", ["model.fast_path=off"]).model.fast_path == "off"
    assert load_config("cpu-smoke", ["model.fast_path=on"]).model.fast_path == "on"
    with pytest.raises(ConfigError, match="model.fast_path"):
        load_config("cpu-smoke", ["model.fast_path=fast"])
