"""What only a helper sees reaches the injected tokens: a connector learns it, an ego-only one cannot see it."""

import torch
from test_connector import HW, LLM, C, tiny_config

from bev_connector.modeling_bev_connector import BevInjectionConnector


def helper_only_object_batch(n: int, generator: torch.Generator) -> tuple[dict, torch.Tensor]:
    """Noise maps; with label 1 the helper's map (not the ego's) holds a 3x3 object in channel 0. The helper sits
    within 4 m of the ego, turned by up to ±0.5 rad, so the object lands inside the ego's map after the warp."""
    label = torch.randint(0, 2, (n,), generator=generator)
    bev = torch.randn(n, 2, 1, C, HW, HW, generator=generator) * 0.3
    rows = torch.randint(4, 12, (n,), generator=generator)
    cols = torch.randint(4, 12, (n,), generator=generator)
    for i in torch.nonzero(label).flatten().tolist():
        bev[i, 1, 0, 0, rows[i] - 1 : rows[i] + 2, cols[i] - 1 : cols[i] + 2] += 3.0
    poses = torch.zeros(n, 2, 1, 6)
    poses[:, 1, 0, :2] = (torch.rand(n, 2, generator=generator) - 0.5) * 8.0
    poses[:, 1, 0, 5] = torch.rand(n, generator=generator) - 0.5
    inputs = {"bev": bev, "poses": poses, "agent_mask": torch.ones(n, 2, dtype=torch.bool)}
    return inputs, label.float()


def test_connector_learns_an_object_only_a_helper_sees():
    torch.manual_seed(0)
    config = tiny_config(num_frames=1, max_agents=2)
    connector = BevInjectionConnector(config)
    probe = torch.nn.Linear(config.num_injected_tokens * LLM, 1)  # stands in for the frozen LLM's read-out
    optimizer = torch.optim.AdamW([*connector.parameters(), *probe.parameters()], lr=1e-3)

    def logits(inputs: dict) -> torch.Tensor:
        tokens = connector(**inputs).inputs_embeds / config.target_embedding_std
        return probe(tokens.flatten(1)).squeeze(-1)

    generator = torch.Generator().manual_seed(1)
    for _ in range(120):  # measured: final training loss 0.008
        inputs, label = helper_only_object_batch(32, generator)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(logits(inputs), label)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    connector.eval()
    inputs, label = helper_only_object_batch(256, torch.Generator().manual_seed(99))
    with torch.no_grad():
        accuracy = ((logits(inputs) > 0).float() == label).float().mean()
    assert accuracy > 0.85  # 0.988 measured; the majority class of this held-out batch is 0.54


def test_ego_only_connector_cannot_see_the_helper_object():
    torch.manual_seed(0)
    connector = BevInjectionConnector(tiny_config(num_frames=1, max_agents=2, use_helpers=False)).eval()
    inputs, label = helper_only_object_batch(8, torch.Generator().manual_seed(2))
    assert 0 < label.sum() < 8
    without_object = {**inputs, "bev": inputs["bev"].clone()}
    without_object["bev"][:, 1] = torch.randn_like(without_object["bev"][:, 1]) * 0.3
    with torch.no_grad():
        out, out_without = connector(**inputs).inputs_embeds, connector(**without_object).inputs_embeds
    torch.testing.assert_close(out, out_without, atol=0, rtol=0)
