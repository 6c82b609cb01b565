"""Training the connector on a frozen backbone (`recipes/train.py`, `bev-connector train`).

- `arguments`: the recipe's argument dataclasses and YAML loading (the counterpart of TRL's `*_config` modules).
- `trainer`: `ConnectorTrainer`, a `transformers.Trainer` whose checkpoints hold the connector only.
- `probe_training`: stage 1, training the connector against a linear label probe before the language-model loss.
- `recipe`: the recipe itself: load, build datasets, align, train, evaluate, write the card, push.
- `cli`: the `bev-connector train` sub-command.
"""
