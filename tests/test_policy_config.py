"""Training configs: pipelines/train/*.yaml load, validate, fill defaults and name bad keys."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from geohat_data.config import ConfigError, schema_errors
from geohat_data.policy import PolicyConfig
from geohat_data.resources import pipelines_dir
from geohat_data.training.config import TrainingConfig, load_train_config, parse_overrides

DEFAULT_TRAINING = TrainingConfig().to_dict()


def test_shipped_configs_load_complete_and_revalidate() -> None:
    for name in ("geohat_paper", "geohat_cpu_tiny", "geohat_cpu_fast"):
        cfg = load_train_config(name)
        assert set(cfg) == {"description", "model", "training"}
        assert set(cfg["training"]) == set(DEFAULT_TRAINING)
        # The filled result is itself a valid file, so it can be saved with a checkpoint.
        assert schema_errors(cfg, "train") == []
        assert PolicyConfig.from_dict(cfg["model"]).to_dict() == cfg["model"]


def test_paper_config_has_the_papers_values() -> None:
    cfg = load_train_config("geohat_paper")
    m, t = PolicyConfig.from_dict(cfg["model"]), cfg["training"]
    assert (m.hidden_dim, m.vision.embed_dim, m.vision.patch_size, m.vision.pretrain_grid) == (
        512,
        768,
        14,
        37,
    )
    assert (m.vision.lora.rank, m.vision.lora.dropout, m.vision.freeze) == (16, 0.1, True)
    assert (m.geometry.num_bands, m.fusion, m.geometry.input) == (4, "gated", "pointmap")
    d = m.decoder
    assert (d.num_blocks, d.num_heads, d.mlp_ratio, d.top_k, d.state_hidden_dim) == (
        24,
        8,
        4.0,
        64,
        2048,
    )
    assert d.action_representation == "hybrid"
    df = m.diffusion
    assert (
        df.num_train_timesteps,
        df.num_inference_steps,
        df.beta_schedule,
        df.prediction_type,
    ) == (100, 10, "squaredcos_cap_v2", "sample")
    assert t["optimizer"]["lr"] == 1e-4 and t["optimizer"]["weight_decay"] == 1e-6
    assert t["lr_scheduler"] == {"name": "cosine", "warmup_steps": 500}
    assert (t["batch_size"], t["max_steps"], t["ema"]["power"]) == (64, 30000, 0.75)
    assert (t["horizon"], t["n_action_steps"], t["crop_size"]) == (16, 8, 126)


def test_name_resolves_inside_pipelines_train() -> None:
    assert (pipelines_dir() / "train" / "geohat_cpu_tiny.yaml").is_file()
    by_name = load_train_config("geohat_cpu_tiny")
    by_path = load_train_config(pipelines_dir() / "train" / "geohat_cpu_tiny.yaml")
    assert by_name == by_path
    with pytest.raises(ConfigError, match="no train definition named 'nope'"):
        load_train_config("nope")


def _write(tmp_path: Path, data: dict) -> Path:
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_errors_name_the_file_and_the_key(tmp_path: Path) -> None:
    path = _write(tmp_path, {"model": {"decoder": {"top_k": 0}}})
    with pytest.raises(ConfigError) as err:
        load_train_config(path)
    assert str(path) in str(err.value) and "model/decoder/top_k" in str(err.value)

    path = _write(tmp_path, {"model": {"fusion": "multiply"}})
    with pytest.raises(ConfigError, match="model/fusion"):
        load_train_config(path)

    path = _write(tmp_path, {"model": {}, "training": {"optimiser": {}}})
    with pytest.raises(ConfigError, match="optimiser"):
        load_train_config(path)

    # A constraint between keys the schema cannot express.
    path = _write(tmp_path, {"model": {"hidden_dim": 100, "decoder": {"num_heads": 8}}})
    with pytest.raises(ConfigError) as err:
        load_train_config(path)
    assert str(path) in str(err.value) and "model/hidden_dim" in str(err.value)

    path = _write(tmp_path, {"model": {}, "training": {"horizon": 4, "n_action_steps": 8}})
    with pytest.raises(ConfigError, match="n_action_steps"):
        load_train_config(path)


def test_defaults_fill_a_partial_file(tmp_path: Path) -> None:
    path = _write(
        tmp_path, {"model": {"decoder": {"num_blocks": 3}}, "training": {"ema": {"power": 0.5}}}
    )
    cfg = load_train_config(path)
    assert cfg["model"]["decoder"]["num_blocks"] == 3
    assert cfg["model"]["decoder"]["top_k"] == 64
    assert cfg["training"]["ema"] == {**DEFAULT_TRAINING["ema"], "power": 0.5}
    assert cfg["training"]["batch_size"] == 64


def test_a_base_file_is_merged_under_the_variants_own_keys(tmp_path: Path) -> None:
    tiny = load_train_config("geohat_cpu_tiny")
    fast = load_train_config("geohat_cpu_fast")
    # The variant states only what it changes; everything else is its base's.
    changed = {
        ("vision", "depth"): 1,
        ("vision", "patch_size"): 21,
        ("vision", "pretrain_grid"): 6,
        ("decoder", "mlp_ratio"): 2.0,
        ("decoder", "top_k"): 32,
    }
    for (section, key), value in changed.items():
        assert fast["model"][section][key] == value != tiny["model"][section][key]
    for section in tiny["model"]:
        if not isinstance(tiny["model"][section], dict):
            assert fast["model"][section] == tiny["model"][section]
            continue
        for key, value in tiny["model"][section].items():
            if (section, key) not in changed:
                assert fast["model"][section][key] == value, (section, key)
    assert fast["training"] == tiny["training"]
    assert fast["description"] != tiny["description"]

    # A base by path, two levels deep; overrides still apply last and are validated.
    mid = tmp_path / "mid.yaml"
    mid.write_text(yaml.safe_dump({"base": "geohat_cpu_fast", "training": {"batch_size": 16}}))
    top = tmp_path / "top.yaml"
    top.write_text(yaml.safe_dump({"base": str(mid), "model": {"decoder": {"top_k": 8}}}))
    cfg = load_train_config(top, overrides={"training.horizon": 8})
    assert cfg["model"]["decoder"]["top_k"] == 8
    assert cfg["model"]["vision"]["patch_size"] == 21
    assert (cfg["training"]["batch_size"], cfg["training"]["horizon"]) == (16, 8)
    assert schema_errors(cfg, "train") == []


def test_a_bad_base_is_named_with_the_file_that_gives_it(tmp_path: Path) -> None:
    path = _write(tmp_path, {"base": "no_such_config", "training": {"batch_size": 8}})
    with pytest.raises(ConfigError) as err:
        load_train_config(path)
    assert str(path) in str(err.value) and "no train definition named 'no_such_config'" in str(
        err.value
    )

    a, b = tmp_path / "a.yaml", tmp_path / "b.yaml"
    a.write_text(yaml.safe_dump({"base": str(b)}))
    b.write_text(yaml.safe_dump({"base": str(a), "model": {}}))
    with pytest.raises(ConfigError, match="base chain loops"):
        load_train_config(a)

    path = _write(tmp_path, {"base": 3, "model": {}})
    with pytest.raises(ConfigError, match="base must be the name or path"):
        load_train_config(path)

    # A key the schema does not know is still caught after the merge, naming the variant.
    path = _write(tmp_path, {"base": "geohat_cpu_tiny", "model": {"vision": {"depht": 1}}})
    with pytest.raises(ConfigError) as err:
        load_train_config(path)
    assert str(path) in str(err.value) and "depht" in str(err.value)


def test_overrides_switch_the_ablations_and_are_validated() -> None:
    cfg = load_train_config(
        "geohat_cpu_tiny",
        overrides={
            "model.fusion": "addition",
            "model.decoder.top_k": None,
            "model.decoder.action_representation": "ordered_stream",
            "model.geometry.input": "none",
            "training.max_steps": 10,
        },
    )
    m = PolicyConfig.from_dict(cfg["model"])
    assert (m.fusion, m.decoder.top_k, m.decoder.action_representation, m.uses_geometry) == (
        "addition",
        None,
        "ordered_stream",
        False,
    )
    assert cfg["training"]["max_steps"] == 10
    with pytest.raises(ConfigError, match="model/decoder/action_representation"):
        load_train_config("geohat_cpu_tiny", overrides={"model.decoder.action_representation": "x"})


def test_from_dict_rejects_unknown_keys_and_keeps_tuples_as_lists() -> None:
    with pytest.raises(ConfigError, match="model/vision"):
        PolicyConfig.from_dict({"vision": {"embed_dimension": 3}})
    cfg = PolicyConfig.from_dict({"geometry": {"hidden_dims": [32, 16]}})
    assert cfg.geometry.hidden_dims == (32, 16)
    assert cfg.to_dict()["geometry"]["hidden_dims"] == [32, 16]
    assert PolicyConfig.from_dict(None) == PolicyConfig()


def test_schema_and_dataclasses_name_the_same_training_keys() -> None:
    """The training section's keys are declared twice by necessity (JSON Schema for the files,
    dataclasses for the code): they must name the same keys, the loader's from DatasetConfig."""
    from geohat_data.config import load_schema
    from geohat_data.dataset import DatasetConfig

    section = load_schema("train")["$defs"]["training"]
    assert section.get("additionalProperties") is False
    assert set(section["properties"]) == set(DEFAULT_TRAINING)
    assert set(DatasetConfig.TRAINING_KEYS) <= set(DEFAULT_TRAINING)
    for key in DatasetConfig.TRAINING_KEYS:
        default = getattr(TrainingConfig().data, key)
        assert DEFAULT_TRAINING[key] == (list(default) if isinstance(default, tuple) else default)


def test_set_items_parse_as_yaml_values_and_a_bad_item_is_named() -> None:
    """`--set KEY=VALUE` (train, and the bench scripts): YAML values, 1e-3 a float (YAML 1.1 reads
    it as a string), lists and booleans as such; an item without '=' or with a value YAML cannot
    read is refused by name. The parsed overrides load."""
    sets = parse_overrides(
        ["training.optimizer.lr=1e-3", "model.auxiliary.feed_decoder=true",
         "training.aux_state=[obj_pos_wrt_base]", "model.auxiliary.weight=10"]
    )  # fmt: skip
    assert sets == {
        "training.optimizer.lr": 1e-3,
        "model.auxiliary.feed_decoder": True,
        "training.aux_state": ["obj_pos_wrt_base"],
        "model.auxiliary.weight": 10,
    }
    loaded = load_train_config("geohat_cpu_fast", sets)
    assert loaded["training"]["optimizer"]["lr"] == 1e-3
    assert loaded["model"]["auxiliary"]["weight"] == 10
    with pytest.raises(ConfigError, match="KEY=VALUE.*'training.optimizer.lr'"):
        parse_overrides(["training.optimizer.lr"])
    with pytest.raises(ConfigError, match="cannot parse the value"):
        parse_overrides(["model.fusion=[unclosed"])
