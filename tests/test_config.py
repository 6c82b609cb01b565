"""BevConnectorConfig: defaults, derived values, validation errors, serialisation, AutoConfig."""

import pytest
from transformers import AutoConfig

import bev_connector.modeling_bev_connector  # noqa: F401  (registers the Auto classes)
from bev_connector.configuration_bev_connector import BevConnectorConfig


def test_defaults_are_valid_and_derived_values_follow_the_fields():
    config = BevConnectorConfig()
    assert config.model_type == "bev_connector"
    assert config.bev_resolution_m == 2.0  # 64 m half range over 64 cells
    assert config.temporal_window == "causal" and config.current_frame_index == config.num_frames - 1
    assert config.num_injected_tokens == config.ego_token_grid**2 + config.num_query_tokens == 32
    symmetric = BevConnectorConfig(temporal_window="symmetric", num_frames=5)
    assert symmetric.current_frame_index == 2
    assert BevConnectorConfig(bev_height=32, bev_width=32, bev_range_m=48.0).bev_resolution_m == 3.0


@pytest.mark.parametrize(
    "field,value",
    [
        ("bev_channels", 0),
        ("num_frames", -1),
        ("max_agents", 2.5),
        ("num_query_tokens", True),
        ("llm_hidden_size", "4096"),
        ("qformer_num_hidden_layers", 0),
        ("bev_range_m", 0.0),
        ("temporal_window", "future"),
        ("modality", "radar"),
        ("helper_fusion", "mean"),
        ("dropout", 1.0),
        ("target_embedding_std", -0.1),
        ("use_qformer", "yes"),
        ("use_helpers", 1),
    ],
)
def test_bad_field_values_raise_a_value_error_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        BevConnectorConfig(**{field: value})


@pytest.mark.parametrize(
    "fields,named",
    [
        (dict(bev_height=64, bev_width=32), "square"),
        (dict(temporal_window="symmetric", num_frames=4), "num_frames"),
        (dict(bev_channels=30, temporal_num_heads=4), "temporal_num_heads"),
        (dict(qformer_hidden_size=100, qformer_num_attention_heads=3), "qformer_num_attention_heads"),
        (dict(bev_height=30, bev_width=30, bev_patch_size=4), "bev_patch_size"),
    ],
)
def test_inconsistent_fields_raise_a_value_error(fields, named):
    with pytest.raises(ValueError, match=named):
        BevConnectorConfig(**fields)


def test_round_trip_through_json_and_auto_config(tmp_path):
    config = BevConnectorConfig(
        bev_channels=16, temporal_num_heads=2, use_qformer=False, temporal_window="symmetric", num_frames=5,
        llm_hidden_size=576, target_embedding_std=0.07, backbone_name_or_path="SmolLM2-135M-Instruct",
    )  # fmt: skip
    config.save_pretrained(tmp_path)
    for loaded in (BevConnectorConfig.from_pretrained(tmp_path), AutoConfig.from_pretrained(tmp_path)):
        assert type(loaded) is BevConnectorConfig
        for field in ("bev_channels", "use_qformer", "temporal_window", "num_frames", "target_embedding_std"):
            assert getattr(loaded, field) == getattr(config, field)
        assert loaded.backbone_name_or_path == "SmolLM2-135M-Instruct"


def test_loading_a_bad_config_file_is_validated(tmp_path):
    BevConnectorConfig().save_pretrained(tmp_path)
    text = (
        (tmp_path / "config.json")
        .read_text()
        .replace('"temporal_window": "causal"', '"temporal_window": "x"')
    )
    (tmp_path / "config.json").write_text(text)
    with pytest.raises(ValueError, match="temporal_window"):
        BevConnectorConfig.from_pretrained(tmp_path)
