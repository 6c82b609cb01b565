"""The paper's experiments at a preset (`bev-connector experiments`): Table I, Table II, Fig. 3 and Fig. 4.

- `plan`: the presets and the runs each one implies.
- `runner`: `ExperimentRunner` / `run_experiments`, resumable from every finished step.
- `steps`: the runner's steps (simulate, pre-train the encoder, cache features, train, evaluate).
- `report`: `report.md`, the figures and the comparison with the paper.
- `paper_numbers`: the paper's reported figures, for side-by-side tables.
- `cli`: the `bev-connector experiments` sub-command.

`bev_connector.eval` below it holds the metrics, scoring and baselines these experiments use; nothing there
imports this package.
"""
