"""The BEV-injection connector: shapes, gradients, ablation switches, masking, validation, save/load."""

import math

import numpy as np
import pytest
import torch
from transformers import AutoConfig, AutoModel

from bev_connector import geometry
from bev_connector.configuration_bev_connector import BevConnectorConfig
from bev_connector.modeling_bev_connector import (
    BevConnectorOutput,
    BevInjectionConnector,
    _all_finite_per_agent,
    component_parameter_counts,
    max_fuse,
)

B, A, T, C, HW, LLM = 2, 3, 3, 8, 16, 24
RANGE = 16.0  # 2 m cells on a 16 x 16 grid
RES = 2.0 * RANGE / HW


def tiny_config(**overrides) -> BevConnectorConfig:
    fields = dict(
        bev_channels=C, bev_height=HW, bev_width=HW, bev_range_m=RANGE, num_frames=T, max_agents=A,
        aggregator_channels=16, bev_patch_size=2, temporal_num_heads=2, num_query_tokens=4,
        qformer_hidden_size=32, qformer_num_hidden_layers=2, qformer_num_attention_heads=4,
        qformer_intermediate_size=64, max_instruction_tokens=8, ego_token_grid=2, llm_hidden_size=LLM,
    )  # fmt: skip
    fields.update(overrides)
    return BevConnectorConfig(**fields)


def build(config: BevConnectorConfig, seed: int = 0) -> BevInjectionConnector:
    torch.manual_seed(seed)
    return BevInjectionConnector(config).eval()


def make_inputs(seed: int = 0, num_agents: int = A) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    poses = torch.zeros(B, num_agents, T, 6)
    poses[..., :2] = torch.randn(B, num_agents, T, 2, generator=generator) * 6.0
    poses[..., 5] = torch.rand(B, num_agents, T, generator=generator) * 2 * math.pi - math.pi
    return {
        "bev": torch.randn(B, num_agents, T, C, HW, HW, generator=generator),
        "poses": poses,
        "agent_mask": torch.ones(B, num_agents, dtype=torch.bool),
        "instruction_embeds": torch.randn(B, 5, LLM, generator=generator) * 0.02,
    }


def relative_change(new: torch.Tensor, old: torch.Tensor) -> float:
    """RMS of the change over the RMS of the old tensor. Identical computations give exactly 0; a randomly
    initialised connector fed i.i.d. noise maps moves its outputs by ~1e-3..1e-1 of their scale (pooling and
    near-uniform attention average the noise), so 1e-4 is far above rounding (~1e-7) and far below real change."""
    return float((new.float() - old.float()).pow(2).mean().sqrt() / old.float().pow(2).mean().sqrt())


def run(model: BevInjectionConnector, inputs: dict) -> BevConnectorOutput:
    with torch.no_grad():
        return model(**inputs)


# ------------------------------------------------------------------------------------ shapes, grads
def test_forward_shapes_and_contract():
    config = tiny_config()
    out = run(build(config), make_inputs())
    n_inj = config.ego_token_grid**2 + config.num_query_tokens
    assert isinstance(out, BevConnectorOutput)
    assert out.inputs_embeds.shape == (B, n_inj, LLM) == (B, config.num_injected_tokens, LLM)
    assert out.attention_mask.shape == (B, n_inj) and out.attention_mask.dtype == torch.long
    assert torch.all(out.attention_mask == 1)
    assert out.ego_tokens.shape == (B, 4, LLM) and out.bev_tokens.shape == (B, 4, LLM)
    torch.testing.assert_close(torch.cat([out.ego_tokens, out.bev_tokens], 1), out.inputs_embeds)
    assert out.aggregated_bev.shape == (B, config.aggregator_channels, HW, HW)
    assert torch.isfinite(out.inputs_embeds).all()
    as_tuple = build(config)(**make_inputs(), return_dict=False)
    assert isinstance(as_tuple, tuple) and torch.equal(as_tuple[0], out.inputs_embeds)


def test_output_scale_starts_at_target_embedding_std():
    out = run(build(tiny_config(target_embedding_std=0.05, qformer_hidden_size=64)), make_inputs())
    rms = out.inputs_embeds.pow(2).mean(-1).sqrt()  # per token
    assert torch.all((rms > 0.035) & (rms < 0.055))


def test_backward_reaches_every_parameter():
    model = build(tiny_config()).train()
    out = model(**make_inputs())
    (out.inputs_embeds.square().sum() + out.inputs_embeds.sum()).backward()
    missing = [
        name for name, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()
    ]
    assert missing == []
    assert all(p.grad.abs().sum() > 0 for p in model.parameters())


def test_bfloat16_connector_runs_and_stays_close_to_float32():
    model = build(tiny_config())
    inputs = make_inputs()
    reference = run(model, inputs).inputs_embeds
    out = run(model.to(torch.bfloat16), inputs).inputs_embeds
    assert out.dtype == torch.bfloat16
    cosine = torch.nn.functional.cosine_similarity(out.float(), reference, dim=-1)
    assert cosine.min() > 0.95


# ---------------------------------------------------------------------------------- ablation switches
ABLATIONS = {
    "use_temporal_fusion": dict(use_temporal_fusion=False),
    "use_multi_agent_warp": dict(use_multi_agent_warp=False),
    "use_helpers": dict(use_helpers=False),
    "use_qformer": dict(use_qformer=False),
    "use_ego_cross_attention": dict(use_ego_cross_attention=False),
    "temporal_window": dict(temporal_window="symmetric"),
}


def ablated_with_shared_weights(overrides: dict) -> tuple[BevInjectionConnector, BevInjectionConnector]:
    """The full connector and an ablated one that carries every full-model weight of matching name and shape,
    so a difference in output comes from the computation, not from a different initialisation."""
    full = build(tiny_config())
    ablated = build(tiny_config(**overrides), seed=1)
    ablated_state = ablated.state_dict()
    shared = {
        k: v for k, v in full.state_dict().items() if k in ablated_state and ablated_state[k].shape == v.shape
    }
    ablated.load_state_dict(shared, strict=False)
    return full, ablated


@pytest.mark.parametrize("switch", list(ABLATIONS))
def test_each_ablation_switch_changes_the_output(switch):
    full, ablated = ablated_with_shared_weights(ABLATIONS[switch])
    inputs = make_inputs()
    out_full, out_ablated = run(full, inputs), run(ablated, inputs)
    assert out_ablated.inputs_embeds.shape == out_full.inputs_embeds.shape
    assert relative_change(out_ablated.inputs_embeds, out_full.inputs_embeds) > 1e-4
    if switch in ("use_temporal_fusion", "use_multi_agent_warp", "use_helpers", "temporal_window"):
        # These act before the ConvFuser: its GroupNorm-ed output moves by a large fraction of its scale.
        assert relative_change(out_ablated.aggregated_bev, out_full.aggregated_bev) > 0.05


def test_ego_cross_attention_switch_touches_only_the_ego_tokens():
    full, ablated = ablated_with_shared_weights(ABLATIONS["use_ego_cross_attention"])
    inputs = make_inputs()
    out_full, out_ablated = run(full, inputs), run(ablated, inputs)
    torch.testing.assert_close(out_full.bev_tokens, out_ablated.bev_tokens, atol=0, rtol=0)
    assert relative_change(out_ablated.ego_tokens, out_full.ego_tokens) > 1e-4


def test_parameter_counts_follow_the_switches():
    full = component_parameter_counts(tiny_config())
    assert sum(v for k, v in full.items() if k != "total") == full["total"]
    assert full["total"] == sum(p.numel() for p in build(tiny_config()).parameters())
    assert full["bev_pooling"] == full["link_token"] == full["readout_token"] == 0
    assert all(full[k] > 0 for k in full if k not in ("bev_pooling", "link_token", "readout_token"))
    linked = component_parameter_counts(tiny_config(use_link_geometry=True))
    # the link token's projection (16 samples of B_agg + the length) and LayerNorm; 2 more ConvFuser channels
    width, channels = tiny_config().qformer_hidden_size, tiny_config().aggregator_channels
    assert linked["link_token"] == (16 * channels + 1) * width + width + 2 * width
    assert linked["aggregator"] - full["aggregator"] == 2 * 9 * channels
    counts = {name: component_parameter_counts(tiny_config(**o)) for name, o in ABLATIONS.items()}
    assert counts["use_temporal_fusion"]["temporal_fusion"] == 0
    assert counts["use_helpers"]["aggregator"] < full["aggregator"]
    assert counts["use_qformer"]["qformer"] == 0 and counts["use_qformer"]["bev_pooling"] > 0
    assert counts["use_ego_cross_attention"]["ego_cross_attention"] == 0
    for name in ("use_temporal_fusion", "use_helpers", "use_qformer", "use_ego_cross_attention"):
        assert counts[name]["total"] < full["total"], name
    # The warp and the window choice are pure computation: they cost no parameters.
    assert counts["use_multi_agent_warp"] == full and counts["temporal_window"] == full
    # Helpers cost exactly one (C + 1)-channel 3x3 slot each in the ConvFuser; max fusion one slot for all.
    per_slot = (C + 1) * 9 * tiny_config().aggregator_channels
    assert full["aggregator"] - counts["use_helpers"]["aggregator"] == (A - 1) * per_slot
    for max_agents in (2, A, 6):
        pooled = component_parameter_counts(tiny_config(helper_fusion="max", max_agents=max_agents))
        assert pooled["aggregator"] - counts["use_helpers"]["aggregator"] == per_slot


def test_parameter_counts_reject_other_objects():
    with pytest.raises(ValueError, match="model_or_config"):
        component_parameter_counts({"bev_channels": 8})


# ------------------------------------------------------------------------------------------ masking
@pytest.mark.parametrize("helper_fusion", ["concat", "max"])
def test_absent_agent_contributes_nothing(helper_fusion):
    model = build(tiny_config(helper_fusion=helper_fusion))
    inputs = make_inputs()
    inputs["agent_mask"][0, 1] = False
    inputs["agent_mask"][1, 2] = False
    reference = run(model, inputs)
    changed = {k: v.clone() for k, v in inputs.items()}
    changed["bev"][0, 1] = torch.randn_like(changed["bev"][0, 1]) * 100
    changed["poses"][0, 1] = float("nan")  # never read for an absent agent
    changed["bev"][1, 2] = float("inf")
    changed["poses"][1, 2, :, :2] += 3.0
    out = run(model, changed)
    for field in ("inputs_embeds", "aggregated_bev"):
        torch.testing.assert_close(out[field], reference[field], atol=0, rtol=0)
    # ... while a present helper does change the result.
    present = {k: v.clone() for k, v in inputs.items()}
    present["bev"][0, 2] = torch.randn_like(present["bev"][0, 2])
    changed_present = run(model, present)
    assert relative_change(changed_present.inputs_embeds[0], reference.inputs_embeds[0]) > 1e-4
    assert relative_change(changed_present.aggregated_bev[0], reference.aggregated_bev[0]) > 0.05


@pytest.mark.parametrize("helper_fusion", ["concat", "max"])
@pytest.mark.parametrize("kept", [1, 2])
def test_missing_agent_slots_equal_absent_agents(kept, helper_fusion):
    model = build(tiny_config(helper_fusion=helper_fusion))
    inputs = make_inputs()
    inputs["agent_mask"][:, kept:] = False
    fewer = {k: (v[:, :kept] if k in ("bev", "poses", "agent_mask") else v) for k, v in inputs.items()}
    torch.testing.assert_close(
        run(model, fewer).inputs_embeds, run(model, inputs).inputs_embeds, atol=0, rtol=0
    )


def test_max_fusion_does_not_depend_on_the_helpers_order():
    model = build(tiny_config(helper_fusion="max", max_agents=4))
    inputs = make_inputs(num_agents=4)
    inputs["agent_mask"][1, 2] = False
    order = [0, 3, 1, 2]
    swapped = {k: (v[:, order] if k in ("bev", "poses", "agent_mask") else v) for k, v in inputs.items()}
    reference = run(model, inputs)
    torch.testing.assert_close(run(model, swapped).inputs_embeds, reference.inputs_embeds)
    # ... while the concatenating aggregator gives each slot its own weights.
    concat = build(tiny_config(max_agents=4))
    assert relative_change(run(concat, swapped).inputs_embeds, run(concat, inputs).inputs_embeds) > 1e-4


def test_max_fuse_takes_the_largest_covering_present_helper():
    # one sample, three helpers, one channel, a 1 x 4 grid
    warped = torch.tensor([[[[[5.0, -1.0, 2.0, 7.0]]], [[[3.0, -4.0, 9.0, 8.0]]], [[[100.0] * 4]]]])
    valid = torch.tensor([[[[[1.0, 1.0, 0.0, 0.0]]], [[[0.0, 1.0, 1.0, 0.0]]], [[[1.0] * 4]]]])
    present = torch.tensor([[True, True, False]])  # the third helper is absent: its 100s never count
    warped.requires_grad_(True)
    pooled, coverage = max_fuse(warped, valid, present, slots=5)
    # cell 0: only helper 0 covers it; cell 1: both (negative values stay); cell 2: helper 1; cell 3: nobody
    assert pooled.flatten().tolist() == [5.0, -1.0, 9.0, 0.0]
    assert coverage.flatten().tolist() == pytest.approx([0.2, 0.4, 0.2, 0.0])
    pooled.sum().backward()
    assert torch.isfinite(warped.grad).all()
    assert warped.grad.flatten().tolist() == [1, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0]


def test_samples_of_a_batch_do_not_influence_each_other():
    model = build(tiny_config())
    inputs = make_inputs()
    other = {k: v.clone() for k, v in inputs.items()}
    other["bev"][1] = torch.randn_like(other["bev"][1])
    other["instruction_embeds"][1] = torch.randn_like(other["instruction_embeds"][1])
    torch.testing.assert_close(run(model, other).inputs_embeds[0], run(model, inputs).inputs_embeds[0])


def test_padded_instruction_tokens_are_ignored():
    model = build(tiny_config())
    inputs = make_inputs()
    inputs["instruction_mask"] = torch.tensor([[1, 1, 1, 0, 0], [1, 1, 1, 1, 1]])
    reference = run(model, inputs).inputs_embeds
    changed = dict(inputs, instruction_embeds=inputs["instruction_embeds"].clone())
    changed["instruction_embeds"][0, 3:] = torch.randn(2, LLM)
    out = run(model, changed).inputs_embeds
    torch.testing.assert_close(out[0], reference[0], atol=1e-6, rtol=0)
    # A real token of the instruction does matter.
    changed["instruction_embeds"][0, 1] = torch.randn(LLM)
    assert relative_change(run(model, changed).inputs_embeds[0], reference[0]) > 1e-4


def test_instruction_shapes_bev_tokens_only_with_the_qformer():
    inputs = make_inputs()
    other = dict(inputs, instruction_embeds=torch.randn_like(inputs["instruction_embeds"]))
    with_qformer = build(tiny_config())
    assert relative_change(run(with_qformer, other).bev_tokens, run(with_qformer, inputs).bev_tokens) > 1e-4
    pooled = build(tiny_config(use_qformer=False))
    torch.testing.assert_close(run(pooled, inputs).bev_tokens, run(pooled, other).bev_tokens, atol=0, rtol=0)
    long_instruction = dict(inputs, instruction_embeds=torch.randn(B, 20, LLM))  # > max_instruction_tokens
    torch.testing.assert_close(run(pooled, long_instruction).bev_tokens, run(pooled, inputs).bev_tokens)
    no_instruction = dict(inputs, instruction_embeds=None)
    assert run(with_qformer, no_instruction).bev_tokens.shape == (B, 4, LLM)


def test_only_the_queries_cross_attend_to_the_bev():
    model = build(tiny_config())
    seen = []
    for layer in model.qformer.qformer.encoder.layer:
        layer.crossattention.register_forward_hook(
            lambda module, args, kwargs, out: seen.append(args[0].shape), with_kwargs=True
        )
    run(model, make_inputs())
    assert seen == [torch.Size([B, 4, 32])] * 2  # N_q = 4 queries per layer; the 5 instruction tokens do not


# --------------------------------------------------------------------------------- geometry in place
def capture_aggregator_input(model: BevInjectionConnector) -> list[torch.Tensor]:
    captured = []
    model.aggregator.register_forward_pre_hook(lambda module, args: captured.append(args[0]))
    return captured


def test_helper_map_is_warped_into_the_ego_frame():
    # One lit cell in the helper's current map must land where the per-point transform puts it.
    model = build(tiny_config(use_temporal_fusion=False))
    captured = capture_aggregator_input(model)
    inputs = make_inputs()
    pose_ego = [10.0, -5.0, 0.0, 0.0, 0.0, 0.4]
    pose_helper = [14.0, -1.0, 0.0, 0.0, 0.0, -1.0]
    inputs["poses"][0, 0, -1], inputs["poses"][0, 1, -1] = torch.tensor(pose_ego), torch.tensor(pose_helper)
    inputs["bev"][0, 1, -1] = 0.0
    inputs["bev"][0, 1, -1, 3, 6, 9] = 1.0  # channel 3, row 6, col 9
    run(model, inputs)
    helper_slot = captured[0][0, C : C + C + 1]  # [C features + 1 valid, H, W]
    x_a, y_a = RANGE - 6.5 * RES, RANGE - 9.5 * RES
    T_ego_agent = geometry.relative_transform(
        geometry.pose_to_matrix(torch.tensor(pose_ego, dtype=torch.float64)),
        geometry.pose_to_matrix(torch.tensor(pose_helper, dtype=torch.float64)),
    )
    x_e, y_e, _ = (T_ego_agent @ torch.tensor([x_a, y_a, 0.0, 1.0], dtype=torch.float64))[:3].tolist()
    expected = np.array([(RANGE - x_e) / RES - 0.5, (RANGE - y_e) / RES - 0.5])
    image = helper_slot[3]
    peak = np.unravel_index(int(image.argmax()), image.shape)
    assert np.abs(np.array(peak) - expected).max() <= 1.0
    assert 0.7 < float(image.sum()) < 1.3
    assert float(helper_slot[C, int(round(expected[0])), int(round(expected[1]))]) == pytest.approx(1.0)
    assert float(helper_slot[C].min()) == 0.0  # part of the ego map lies outside the helper's map


def test_temporal_alignment_follows_the_agent_own_motion():
    """A static scene seen by an agent driving forward 2 cells per frame fuses like the same scene seen by a
    standing agent, wherever every window frame covers the cell."""
    config = tiny_config()
    model = build(config)
    generator = torch.Generator().manual_seed(3)
    scene = torch.zeros(1, 1, C, HW, HW)
    scene[..., 4:12, 3:13] = torch.randn(C, 8, 10, generator=generator)  # away from the borders
    shift = 2  # cells per frame
    moving = torch.cat([torch.roll(scene, -shift * (T - 1 - tau), dims=-2) for tau in range(T)], dim=1)
    standing = scene.expand(1, T, C, HW, HW)
    poses_moving = torch.zeros(1, T, 6)
    poses_moving[0, :, 0] = torch.arange(T) * shift * RES + 30.0
    poses_moving[0, :, 1] = -7.0
    poses_standing = torch.zeros(1, T, 6)
    poses_standing[0, :, :2] = torch.tensor([30.0 + (T - 1) * shift * RES, -7.0])
    with torch.no_grad():
        fused_moving = model._fuse_time(moving, poses_moving)
        fused_standing = model._fuse_time(standing, poses_standing)
        not_aligned = model._fuse_time(moving, poses_standing)
    covered = slice((T - 1) * shift, HW)  # rows in front were beyond the oldest frame's map
    torch.testing.assert_close(
        fused_moving[..., covered, :], fused_standing[..., covered, :], atol=1e-5, rtol=0
    )
    assert (not_aligned[..., covered, :] - fused_standing[..., covered, :]).abs().max() > 1e-2


# ---------------------------------------------------------------------------------------- bad input
def bad(field: str, **changes):
    inputs = make_inputs()
    inputs.update(changes)
    return field, inputs


def bad_cases():
    x = make_inputs()
    nan_poses, inf_bev, no_ego = x["poses"].clone(), x["bev"].clone(), x["agent_mask"].clone()
    nan_poses[1, 2, 0, 5] = float("nan")
    inf_bev[0, 0, 1, 2, 3, 4] = float("inf")
    no_ego[1, 0] = False
    return [
        bad("bev", bev=x["bev"][:, :, 0]),
        bad("bev", bev=x["bev"][:, :, :2]),
        bad("bev", bev=x["bev"][..., :8]),
        bad("bev", bev=x["bev"][:, :, :, :4]),
        bad("bev", bev=torch.cat([x["bev"], x["bev"][:, :1]], 1)),
        bad("bev", bev=x["bev"].long()),
        bad("poses", poses=x["poses"][..., :3]),
        bad("poses", poses=x["poses"][:, :, :2]),
        bad("agent count mismatch: poses", poses=x["poses"][:, :2]),
        bad("agent_mask", agent_mask=x["agent_mask"][0]),
        bad("agent count mismatch: agent_mask", agent_mask=x["agent_mask"][:, :2]),
        bad("agent_mask", agent_mask=x["agent_mask"].float()),
        bad("agent_mask", agent_mask=no_ego),
        bad("poses", poses=nan_poses),
        bad("bev", bev=inf_bev),
        bad("instruction_embeds", instruction_embeds=torch.zeros(B, 9, LLM)),
        bad("instruction_embeds", instruction_embeds=torch.zeros(B, 5, LLM + 1)),
        bad("instruction_embeds", instruction_embeds=torch.zeros(B, 5)),
        bad("instruction_embeds", instruction_embeds=torch.zeros(B + 1, 5, LLM)),
        bad("instruction_mask", instruction_mask=torch.ones(B, 4)),
    ]


@pytest.mark.parametrize("index", range(20))
def test_bad_input_raises_a_value_error_naming_the_field(index):
    field, inputs = bad_cases()[index]
    with pytest.raises(ValueError, match=field):
        build(tiny_config())(**inputs)


def test_integer_agent_mask_and_fewer_agents_are_accepted():
    model = build(tiny_config())
    inputs = make_inputs(num_agents=2)
    inputs["agent_mask"] = torch.tensor([[1, 0], [1, 1]])
    assert run(model, inputs).inputs_embeds.shape == (B, 8, LLM)


# -------------------------------------------------------------------------------------- save / load
@pytest.mark.parametrize(
    "overrides", [{}, {"use_qformer": False, "use_temporal_fusion": False}, {"helper_fusion": "max"}]
)
def test_save_and_reload_reproduces_the_outputs_exactly(tmp_path, overrides):
    model = build(tiny_config(**overrides))
    inputs = make_inputs()
    model.save_pretrained(tmp_path)
    assert (tmp_path / "model.safetensors").exists() and (tmp_path / "config.json").exists()
    for reloaded in (BevInjectionConnector.from_pretrained(tmp_path), AutoModel.from_pretrained(tmp_path)):
        assert type(reloaded) is BevInjectionConnector
        assert reloaded.config.to_diff_dict() | {"_name_or_path": ""} == model.config.to_diff_dict() | {
            "_name_or_path": ""
        }
        torch.testing.assert_close(
            run(reloaded.eval(), inputs).inputs_embeds, run(model, inputs).inputs_embeds, atol=0, rtol=0
        )


def test_auto_classes_know_the_connector():
    config = tiny_config()
    assert type(AutoModel.from_config(config)) is BevInjectionConnector
    assert (
        type(AutoConfig.for_model("bev_connector", bev_channels=8, temporal_num_heads=2))
        is BevConnectorConfig
    )
    # Importing the module twice does not trip the registration. In a fresh interpreter: a reload here would
    # replace the classes for every later test (isinstance checks elsewhere would then fail).
    import subprocess
    import sys

    code = "import importlib, bev_connector.modeling_bev_connector as m; importlib.reload(m)"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_dropping_the_last_text_feed_forward_leaves_the_query_outputs_unchanged():
    from transformers import InstructBlipQFormerModel

    model = build(tiny_config())
    pruned = model.qformer.qformer
    intact = InstructBlipQFormerModel(pruned.config)
    intact.set_input_embeddings(torch.nn.Identity())
    missing, unexpected = intact.load_state_dict(pruned.state_dict(), strict=False)
    assert unexpected == [] and all(".layer.1.intermediate." in k or ".layer.1.output." in k for k in missing)
    generator = torch.Generator().manual_seed(5)
    text, queries, states = (torch.randn(B, n, 32, generator=generator) for n in (5, 4, 64))
    with torch.no_grad():
        kept = pruned(input_ids=text, query_embeds=queries, encoder_hidden_states=states).last_hidden_state[
            :, :4
        ]
        full = intact(input_ids=text, query_embeds=queries, encoder_hidden_states=states).last_hidden_state[
            :, :4
        ]
    torch.testing.assert_close(kept, full, atol=0, rtol=0)


def test_temporal_attention_equals_torch_multihead_attention_per_cell():
    fusion = build(tiny_config()).temporal_fusion
    reference = torch.nn.MultiheadAttention(C, 2, batch_first=True)
    with torch.no_grad():
        reference.in_proj_weight.copy_(
            torch.cat([fusion.query.weight, fusion.key.weight, fusion.value.weight])
        )
        reference.in_proj_bias.copy_(torch.cat([fusion.query.bias, fusion.key.bias, fusion.value.bias]))
        reference.out_proj.weight.copy_(fusion.output.weight)
        reference.out_proj.bias.copy_(fusion.output.bias)
    generator = torch.Generator().manual_seed(4)
    frames = torch.randn(2, T, C, HW, HW, generator=generator)
    valid = (torch.rand(2, T, 1, HW, HW, generator=generator) > 0.3).float()
    current = 1
    cells = frames.permute(0, 3, 4, 1, 2).reshape(-1, T, C)  # one sequence per cell
    tokens = cells + fusion.frame_embedding
    ignore = valid.permute(0, 3, 4, 1, 2).reshape(-1, T) < 0.5
    ignore[:, current] = False
    with torch.no_grad():
        attended, _ = reference(tokens[:, current : current + 1], tokens, tokens, key_padding_mask=ignore)
        expected = (
            fusion.norm(cells[:, current : current + 1] + attended).reshape(2, HW, HW, C).permute(0, 3, 1, 2)
        )
        got = fusion(frames, valid, current)
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
def test_finite_check_tells_bad_values_from_large_sums(dtype):
    """The check sums each agent's maps first: a sum that overflows must not pass for a NaN, nor hide one."""
    top = torch.finfo(dtype).max
    bev = torch.zeros(2, 3, T, C, HW, HW, dtype=dtype)
    bev[0, 1] = top  # finite, with a large sum (in float32 it overflows to inf)
    bev[1, 2, 0, 0, 0, 0] = float("nan")
    bev[1, 1, 0, 0, 0, 0] = float("inf")
    bev[1, 1, 0, 0, 0, 1] = -float("inf")  # the two infinities sum to NaN: still caught
    expected = torch.tensor([[True, True, True], [True, False, False]])
    assert torch.equal(_all_finite_per_agent(bev), expected)
    inputs = make_inputs()
    inputs["bev"] = inputs["bev"].to(dtype)
    inputs["bev"][1, 1] = top
    build(tiny_config())(**inputs)  # large finite maps are accepted
    inputs["bev"][1, 1, 0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="bev contains NaN or inf"):
        build(tiny_config())(**inputs)
