"""Connector model cards, the folder a Hub upload would send, and loading a connector by Hub id (offline)."""

from __future__ import annotations

import shutil

import pytest
import torch
from huggingface_hub import ModelCard

from bev_connector import BevConnectorConfig, BevInjectedModel, attach
from bev_connector.backbones.loading import SMOLLM2_HUB_ID, load_backbone
from bev_connector.hub import connector_upload_files, render_model_card, write_model_card

TINY_CONNECTOR = dict(
    bev_channels=4, bev_height=8, bev_width=8, bev_range_m=16.0, num_frames=2, max_agents=2, aggregator_channels=8,
    temporal_num_heads=1, num_query_tokens=2, qformer_hidden_size=16, qformer_num_hidden_layers=1,
    qformer_num_attention_heads=2, qformer_intermediate_size=32, ego_token_grid=1, bev_patch_size=2,
)  # fmt: skip


def test_card_metadata_metrics_and_loading_instructions():
    config = BevConnectorConfig(backbone_name_or_path="smollm2", llm_hidden_size=576)
    metrics = {
        "validation": {"loss": 0.52, "accuracy_los": 0.81},
        "test": {"loss": 0.6, "macro_accuracy": 0.7},
    }
    card = render_model_card(config, repo_id_or_path="acme/bev-smollm2", metrics=metrics, num_parameters=1234)
    data = card.data.to_dict()
    assert data["base_model"] == SMOLLM2_HUB_ID
    assert data["library_name"] == "bev-connector"
    assert "bev-connector" in data["tags"] and "v2i" in data["tags"]
    results = {(r.dataset_split, r.metric_name): r.metric_value for r in card.data.eval_results}
    assert results == {
        ("validation", "accuracy_los"): 0.81,
        ("test", "macro_accuracy"): 0.7,
    }  # losses stay in the table
    assert "| validation | loss | 0.5200 |" in card.text
    assert 'BevInjectedModel.from_pretrained("acme/bev-smollm2", backbone)' in card.text
    assert 'load_backbone("smollm2")' in card.text
    assert "1,234" in card.text
    assert "chat template's default system message" in card.text
    config.system_prompt = "You predict the RSU link."
    card = render_model_card(config, repo_id_or_path="acme/bev-smollm2")
    assert "trained under the system message `You predict the RSU link.`" in card.text


def test_tiny_backbones_have_no_base_model_on_the_hub():
    card = render_model_card(BevConnectorConfig(backbone_name_or_path="tiny:llama", llm_hidden_size=32))
    assert "base_model" not in card.data.to_dict()
    with pytest.raises(ValueError, match="tasks must be among"):
        render_model_card(BevConnectorConfig(llm_hidden_size=32), tasks=["weather"])


@pytest.fixture(scope="module")
def saved_connector(tmp_path_factory):
    """A tiny connector saved with its card, next to Trainer leftovers that must not be uploaded."""
    backbone, tokenizer = load_backbone("tiny:llama")
    model = attach(backbone, tokenizer=tokenizer, **TINY_CONNECTOR)
    with torch.no_grad():
        for p in model.connector.parameters():
            p.add_(0.01)  # not the initialisation: the load must really read the file
    folder = tmp_path_factory.mktemp("connector")
    model.save_pretrained(folder)
    write_model_card(folder, model.config, metrics={"validation": {"loss": 1.0}})
    (folder / "checkpoint-3").mkdir()
    (folder / "checkpoint-3" / "model.safetensors").write_bytes(b"x")
    (folder / "all_results.json").write_text("{}")
    (folder / "training_args.bin").write_bytes(b"x")
    return model, folder


def test_upload_holds_connector_weights_config_and_card_only(saved_connector):
    _, folder = saved_connector
    assert connector_upload_files(folder) == ["README.md", "config.json", "model.safetensors"]
    card = ModelCard.load(folder / "README.md")
    assert card.data.library_name == "bev-connector"
    bare = folder.parent / "no_card"
    shutil.copytree(folder, bare, ignore=shutil.ignore_patterns("README.md", "checkpoint-*"))
    with pytest.raises(ValueError, match="has no card"):
        connector_upload_files(bare)


def test_hub_id_and_local_folder_load_the_same_connector(saved_connector, tmp_path):
    """Lay the folder out as a Hub cache snapshot and load it by repo id without network."""
    model, folder = saved_connector
    revision = "0" * 40
    repo = tmp_path / "models--acme--bev-tiny"
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(revision)
    snapshot = repo / "snapshots" / revision
    snapshot.mkdir(parents=True)
    for name in connector_upload_files(folder):
        shutil.copy(folder / name, snapshot / name)
    backbone, _ = load_backbone("tiny:llama")
    by_id = BevInjectedModel.from_pretrained(
        "acme/bev-tiny", backbone, cache_dir=str(tmp_path), local_files_only=True
    )
    by_folder = BevInjectedModel.from_pretrained(str(folder), backbone)
    for (name, a), (_, b), (_, c) in zip(
        by_id.connector.state_dict().items(),
        by_folder.connector.state_dict().items(),
        model.connector.state_dict().items(),
        strict=True,
    ):
        assert torch.equal(a, b) and torch.equal(a, c), name
