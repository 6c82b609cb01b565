"""The link's geometry on the BEV grid: the RSU seen from an agent's pose, the segment and the RSU blob."""

import math

import pytest
import torch
from test_connector import LLM, B, build, make_inputs, relative_change, run, tiny_config

from bev_connector import geometry
from bev_connector.link_geometry import link_maps, rsu_in_agent_frame, sample_along_link

SIZE, RANGE = 64, 64.0  # 2 m cells


def test_the_rsu_is_expressed_in_the_agents_frame():
    # an agent at (5, 2) facing north (yaw 90 deg) sees a point 10 m north of it straight ahead
    pose = torch.tensor([[5.0, 2.0, 0.0, 0.0, 0.0, math.pi / 2]])
    rsu = torch.tensor([[5.0, 12.0, 4.0]])
    torch.testing.assert_close(
        rsu_in_agent_frame(pose, rsu), torch.tensor([[10.0, 0.0, 4.0]]), atol=1e-5, rtol=0
    )


def test_the_segment_runs_from_the_agent_to_the_rsu_and_the_blob_sits_on_the_rsu():
    pose = torch.zeros(1, 6)
    maps = link_maps(rsu_in_agent_frame(pose, torch.tensor([[20.0, 0.0, 4.0]]))[:, :2], SIZE, RANGE)[0]
    assert maps.shape == (2, SIZE, SIZE) and maps.min() >= 0 and maps.max() <= 1
    segment, blob = maps
    # cell centres: x = 64 - (row + 0.5) * 2, y = 64 - (col + 0.5) * 2; column 31 is y = +1 m
    assert segment[25, 31] == pytest.approx(math.exp(-1 / 8), rel=1e-4)  # x = 13 m, 1 m off the line
    assert segment[25, 20] < 1e-6  # 23 m to the left
    assert segment[40, 31] < 1e-6  # behind the agent, beyond the segment's start
    assert segment[15, 31] < 1e-6  # x = 33 m, beyond the RSU
    row, col = divmod(int(blob.argmax()), SIZE)
    x, y = geometry.grid_to_metric(torch.tensor([row, col], dtype=torch.float32), SIZE, RANGE).tolist()
    assert abs(x - 20.0) <= 1.0 and abs(y) <= 1.0


def test_turning_the_agent_turns_the_drawn_link():
    rsu = torch.tensor([[20.0, 0.0, 4.0]])
    facing_north = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, math.pi / 2]])
    segment = link_maps(rsu_in_agent_frame(facing_north, rsu)[:, :2], SIZE, RANGE)[0, 0]
    # the RSU, 20 m east, is on the agent's right (y < 0): the row of x = +1 m (row 31), right half
    assert segment[31, 40] > 0.8 and segment[31, 23] < 1e-6
    expected = link_maps(torch.tensor([[0.0, -20.0]]), SIZE, RANGE)[0, 0]
    torch.testing.assert_close(segment, expected, atol=1e-5, rtol=0)


def _rsu(batch: int = B) -> torch.Tensor:
    return torch.tensor([[8.0, -4.0, 4.0]]).expand(batch, 3).clone()


@pytest.mark.parametrize("use_helpers", [True, False])
def test_the_connector_reads_the_rsu_position_when_it_draws_the_link(use_helpers):
    config = tiny_config(use_link_geometry=True, use_helpers=use_helpers)
    model = build(config)
    inputs = make_inputs()
    out = run(model, {**inputs, "rsu_position": _rsu()})
    n_plain = config.ego_token_grid**2 + config.num_query_tokens
    assert config.num_injected_tokens == n_plain + 1
    assert out.inputs_embeds.shape == (B, n_plain + 1, LLM) and out.link_tokens.shape == (B, 1, LLM)
    torch.testing.assert_close(out.link_tokens, out.inputs_embeds[:, -1:])
    assert out.bev_tokens.shape == (B, config.num_query_tokens, LLM)
    moved = run(model, {**inputs, "rsu_position": _rsu() + torch.tensor([6.0, 6.0, 0.0])})
    assert relative_change(moved.aggregated_bev, out.aggregated_bev) > 1e-3
    # at initialisation the learned queries dominate the tokens, so they move less than the map (rounding: ~1e-7)
    assert relative_change(moved.inputs_embeds, out.inputs_embeds) > 1e-5
    # the link token reads the map along the segment: it moves with the RSU from the start
    assert relative_change(moved.link_tokens, out.link_tokens) > 1e-2
    # without the switch the position is not read, and the aggregator has no link channels
    plain = build(tiny_config(use_helpers=use_helpers))
    assert plain.aggregator.conv.in_channels + 2 == model.aggregator.conv.in_channels
    assert plain.link_token is None and run(plain, inputs).link_tokens is None
    torch.testing.assert_close(
        run(plain, {**inputs, "rsu_position": _rsu()}).inputs_embeds, run(plain, inputs).inputs_embeds
    )


def test_a_missing_or_malformed_rsu_position_is_refused():
    model = build(tiny_config(use_link_geometry=True))
    inputs = make_inputs()
    with pytest.raises(ValueError, match=r"pass rsu_position.*\[B, 3\]"):
        run(model, inputs)
    with pytest.raises(ValueError, match=r"rsu_position must be a tensor of shape \[B, 3\]"):
        run(model, {**inputs, "rsu_position": torch.zeros(B, 2)})
    with pytest.raises(ValueError, match="finite"):
        run(model, {**inputs, "rsu_position": torch.full((B, 3), float("nan"))})


def test_the_link_survives_save_and_load(tmp_path):
    model = build(tiny_config(use_link_geometry=True))
    model.save_pretrained(tmp_path)
    loaded = type(model).from_pretrained(tmp_path).eval()
    assert loaded.config.use_link_geometry
    inputs = {**make_inputs(), "rsu_position": _rsu()}
    torch.testing.assert_close(run(loaded, inputs).inputs_embeds, run(model, inputs).inputs_embeds)


def test_sampling_along_the_link_reads_the_cells_the_segment_crosses():
    size, rng = 16, 16.0  # 2 m cells
    bev = torch.zeros(1, 1, size, size)
    # mark the cell at x = +7 m, y = -3 m (row = (16 - 7) / 2 - 0.5 = 4, col = (16 + 3) / 2 - 0.5 = 9)
    bev[0, 0, 4, 9] = 1.0
    rsu_on_it = torch.tensor([[14.0, -6.0]])  # the segment passes the cell's centre at its midpoint
    samples = sample_along_link(bev, rsu_on_it, 16, rng)[0, :, 0]
    assert (
        samples.shape == (16,) and samples.max() > 0.5 and samples[:4].max() == 0 and samples[-3:].max() == 0
    )
    away = sample_along_link(bev, torch.tensor([[-14.0, 6.0]]), 16, rng)
    assert away.abs().max() == 0
    off_grid = sample_along_link(bev + 1.0, torch.tensor([[60.0, 0.0]]), 16, rng)[0, :, 0]
    assert off_grid[0] == 1.0 and off_grid[-1] == 0.0  # zero beyond the grid's edge


def test_an_instruction_aware_link_token_starts_as_the_plain_one_and_learns_to_follow_the_question():
    plain = build(tiny_config(use_link_geometry=True))
    aware = build(tiny_config(use_link_geometry=True, instruction_aware_link_token=True))
    film = aware.link_token.instruction_film[-1]
    assert torch.count_nonzero(film.weight) == 0 and torch.count_nonzero(film.bias) == 0  # zero-initialised
    # Same weights everywhere else: at initialisation the tokens are the plain connector's, for any question.
    missing, unexpected = aware.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and all("instruction_film" in name for name in missing)
    inputs = {**make_inputs(), "rsu_position": _rsu()}
    torch.testing.assert_close(run(aware, inputs).inputs_embeds, run(plain, inputs).inputs_embeds)
    # Once the branch has weights, another question changes the link token, and only through the link token
    # of a connector whose Q-Former is switched off.
    torch.nn.init.normal_(film.weight, std=0.5)
    other = {**inputs, "instruction_embeds": torch.randn_like(inputs["instruction_embeds"])}
    before, after = run(aware, inputs), run(aware, other)
    assert relative_change(after.link_tokens, before.link_tokens) > 1e-2
    # Padding is left out of the instruction's mean.
    padded = {
        **inputs,
        "instruction_embeds": torch.cat([inputs["instruction_embeds"], torch.randn(B, 3, LLM)], 1),
        "instruction_mask": torch.cat([torch.ones(B, 5), torch.zeros(B, 3)], 1).long(),
    }
    torch.testing.assert_close(run(aware, padded).link_tokens, before.link_tokens)
    no_qformer = build(tiny_config(use_link_geometry=True, instruction_aware_link_token=True, use_qformer=False))
    torch.nn.init.normal_(no_qformer.link_token.instruction_film[-1].weight, std=0.5)
    before, after = run(no_qformer, inputs), run(no_qformer, other)
    torch.testing.assert_close(after.bev_tokens, before.bev_tokens)
    assert relative_change(after.link_tokens, before.link_tokens) > 1e-2


def test_an_instruction_aware_link_token_needs_the_link():
    with pytest.raises(ValueError, match="instruction_aware_link_token=True needs use_link_geometry=True"):
        tiny_config(instruction_aware_link_token=True)
    with pytest.raises(ValueError, match="instruction_aware_link_token must be True or False"):
        tiny_config(use_link_geometry=True, instruction_aware_link_token="yes")
