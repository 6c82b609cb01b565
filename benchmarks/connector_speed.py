"""Forward and forward+backward time of the BEV-injection connector alone, per configuration.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/connector_speed.py [--batch 4] [--llm-hidden 576] [--device cpu]
    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/connector_speed.py --recipe smollm2 --grids 72,48 --configs full

Inputs are random maps of the config's size (default: 6 agents x 3 frames x 32 x 64 x 64) with random poses
and a 24-token instruction. Prints the median of `--repeats` timed runs after one warm-up. `--grids` times
every configuration at each grid size in the same process (the demo's coarser grid against the benchmark's);
`--recipe smollm2` uses the connector of the SmolLM2 recipe and the CPU presets (8 queries, a 2-layer Q-Former
of width 128, max-pooled helpers, the link segment) instead of the config defaults.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from bev_connector.configuration_bev_connector import BevConnectorConfig
from bev_connector.modeling_bev_connector import BevInjectionConnector, component_parameter_counts

# recipes/configs/smollm2.yaml's connector with the `small` / `benchmark` / `demo` presets' helper fusion
SMOLLM2_RECIPE = dict(num_frames=3, num_query_tokens=8, ego_token_grid=2, qformer_hidden_size=128,
                      qformer_num_hidden_layers=2, qformer_num_attention_heads=4, qformer_intermediate_size=256,
                      helper_fusion="max", use_link_geometry=True)  # fmt: skip

CONFIGS = {
    "full": {},
    "ego-only": {"use_helpers": False},
    "w/o temporal fusion": {"use_temporal_fusion": False},
    "w/o Q-Former": {"use_qformer": False},
}


def inputs_for(config: BevConnectorConfig, batch: int, device: torch.device, dtype: torch.dtype) -> dict:
    generator = torch.Generator().manual_seed(0)
    a, t = config.max_agents, config.num_frames
    poses = torch.zeros(batch, a, t, 6)
    poses[..., :2] = torch.randn(batch, a, t, 2, generator=generator) * 20.0
    poses[..., 5] = torch.rand(batch, a, t, generator=generator) * 6.28
    bev = torch.randn(
        batch, a, t, config.bev_channels, config.bev_height, config.bev_width, generator=generator
    )
    return {
        "bev": bev.to(device, dtype),
        "poses": poses.to(device),
        "agent_mask": torch.ones(batch, a, dtype=torch.bool, device=device),
        "instruction_embeds": (torch.randn(batch, 24, config.llm_hidden_size, generator=generator) * 0.02).to(
            device, dtype
        ),
        **({"rsu_position": torch.tensor([[10.0, 5.0, 6.0]] * batch, device=device)} if config.use_link_geometry else {}),
    }


def timed(fn, repeats: int, device: torch.device) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def measure(
    model: BevInjectionConnector, inputs: dict, repeats: int, device: torch.device
) -> tuple[float, float]:
    """Median seconds of a no-grad forward and of a forward+backward."""

    def forward():
        with torch.no_grad():
            model(**inputs)

    def forward_backward():
        model.zero_grad(set_to_none=True)
        model(**inputs).inputs_embeds.float().square().mean().backward()

    return timed(forward, repeats, device), timed(forward_backward, repeats, device)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--llm-hidden", type=int, default=576)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16", "float16"])
    parser.add_argument("--grids", default="64", help="comma-separated square grid sizes (cells per side)")
    parser.add_argument("--configs", default=",".join(CONFIGS), help=f"comma-separated, of {list(CONFIGS)}")
    parser.add_argument("--recipe", choices=["defaults", "smollm2"], default="defaults", help="connector sizes")
    args = parser.parse_args()
    device, dtype = torch.device(args.device), getattr(torch, args.dtype)
    names = args.configs.split(",")
    unknown = [name for name in names if name not in CONFIGS]
    if unknown:
        parser.error(f"--configs: unknown {unknown}; choose among {list(CONFIGS)}")
    recipe = SMOLLM2_RECIPE if args.recipe == "smollm2" else {}
    print(f"device={device} dtype={args.dtype} threads={torch.get_num_threads()} batch={args.batch} recipe={args.recipe}")
    print(f"{'config':22s} {'grid':>7s} {'params':>11s} {'forward s':>10s} {'fwd+bwd s':>10s}")
    for grid in (int(g) for g in args.grids.split(",")):
        for name in names:
            config = BevConnectorConfig(
                llm_hidden_size=args.llm_hidden, bev_height=grid, bev_width=grid, **{**recipe, **CONFIGS[name]}
            )
            torch.manual_seed(0)
            model = BevInjectionConnector(config).to(device, dtype).train()
            inputs = inputs_for(config, args.batch, device, dtype)

            fwd, both = measure(model, inputs, args.repeats, device)
            params = component_parameter_counts(model)["total"]
            print(f"{name:22s} {f'{grid}x{grid}':>7s} {params:11,d} {fwd:10.3f} {both:10.3f}")


if __name__ == "__main__":
    main()
