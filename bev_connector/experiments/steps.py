"""The experiment runner's stage functions that drive other parts of the package (simulator, encoder, heads).

Each function does one stage's work for `bev_connector.experiments.runner.ExperimentRunner`; they call the
components' Python entry points in-process (no subprocesses), so progress bars and errors surface directly.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ..eval.baselines import (
    HeadTrainingArguments,
    SequenceHeadConfig,
    predict_logits,
    train_sequence_head,
)
from ..eval.metrics import EvalRecord, records_to_dicts
from ..tasks import TASKS

SPLITS = ("train", "validation", "test")


# ------------------------------------------------------------------------------------------------ dataset
def dataset_is_complete(dataset_dir: str | Path) -> bool:
    """A finished `bev-connector simulate` folder: its summary and its samples are written."""
    folder = Path(dataset_dir)
    return (folder / "simulation.json").is_file() and (folder / "samples").is_dir()


def simulate_dataset(
    preset: str,
    out_dir: str | Path,
    overrides: Mapping[str, Any] | None = None,
    workers: int = 1,
    progress: bool = True,
) -> Path:
    """Simulate a dataset of the simulator's `preset` (with `SimulationConfig` overrides) into `out_dir`.

    The simulator resumes on its own: finished episodes in `out_dir` are kept, and an assembled dataset of the
    same configuration is returned as it is.
    """
    from ..sim.config import preset_config
    from ..sim.runner import generate

    config = preset_config(preset, **simulation_overrides(preset, overrides or {}))
    result = generate(config, out_dir, workers=workers, progress=progress)
    if result["status"] == "partial" or not dataset_is_complete(out_dir):
        raise ValueError(
            f"the simulator did not finish the dataset in {out_dir} (status {result['status']!r})"
        )
    return Path(out_dir)


def dataset_matches(preset: str, out_dir: str | Path, overrides: Mapping[str, Any] | None = None) -> bool:
    """`out_dir` already holds the assembled dataset of exactly this preset + overrides."""
    from ..sim.config import preset_config
    from ..sim.runner import is_assembled

    return is_assembled(out_dir, preset_config(preset, **simulation_overrides(preset, overrides or {})))


def simulation_overrides(preset: str, overrides: Mapping[str, Any]) -> dict[str, Any]:
    """`SimulationConfig` overrides with nested settings given as dicts (e.g. `{"lidar": {"beams": 8}}`) turned
    into the component configs of the preset, changed in those fields only."""
    import dataclasses

    from ..sim.config import preset_config

    base = preset_config(preset)
    result = {}
    for key, value in overrides.items():
        if isinstance(value, Mapping) and dataclasses.is_dataclass(getattr(base, key, None)):
            value = dataclasses.replace(getattr(base, key), **value)
        result[key] = value
    return result


def simulate_command(preset: str, out_dir: str | Path, overrides: Mapping[str, Any], workers: int) -> str:
    """The `bev-connector simulate` command of a preset with overrides (a comment for non-flag overrides)."""
    flags = {"seed": "--seed", "num_episodes": "--episodes", "num_frames": "--frames"}
    command = f"bev-connector simulate --preset {preset} --out {out_dir} --workers {workers}"
    command += "".join(f" {flags[k]} {v}" for k, v in overrides.items() if k in flags)
    rest = {k: v for k, v in overrides.items() if k not in flags}
    if rest:
        command += "  # and SimulationConfig overrides " + json.dumps(rest, sort_keys=True)
    return command


def _samples(dataset_dir: str | Path) -> dict[str, Any]:
    """`{split: datasets.Dataset}` of the sample splits that exist and are not empty."""
    from ..data.dataset import load_samples

    tables = {}
    for split in SPLITS:
        try:
            tables[split] = load_samples(dataset_dir, split)
        except ValueError:  # a split the dataset does not have (e.g. a one-episode dataset)
            continue
    return tables


def split_episodes(dataset_dir: str | Path, by: str | None = None) -> dict[str, Any]:
    """Episodes of each sample split: `{split: [episode ids]}`, or with `by="weather"` `{split: {weather: [ids]}}`."""
    samples = _samples(dataset_dir)
    result: dict[str, Any] = {}
    for split in samples:
        columns = samples[split].select_columns(["episode_id", "weather"])[:]
        pairs = sorted(set(zip(columns["episode_id"], columns["weather"], strict=True)))
        if by == "weather":
            grouped: dict[str, list[int]] = {}
            for episode, weather in pairs:
                grouped.setdefault(weather, []).append(int(episode))
            result[split] = grouped
        else:
            result[split] = sorted({int(episode) for episode, _ in pairs})
    return result


def dataset_summary(dataset_dir: str | Path) -> dict[str, Any]:
    """Samples per split / task / label and episodes per split / weather, plus the simulation's seed."""
    samples = _samples(dataset_dir)
    summary: dict[str, Any] = {"path": str(dataset_dir), "splits": {}}
    info_path = Path(dataset_dir) / "simulation.json"
    if info_path.is_file():
        info = json.loads(info_path.read_text())
        config = info.get("config", info)
        summary["seed"] = config.get("seed")
        summary["simulation_preset"] = config.get("preset", info.get("preset"))
    episodes = split_episodes(dataset_dir, by="weather")
    for split in samples:
        columns = samples[split].select_columns(["task", "label"])[:]
        counts: dict[str, dict[str, int]] = {}
        for task, label in zip(columns["task"], columns["label"], strict=True):
            counts.setdefault(task, {"0": 0, "1": 0})[str(int(label))] += 1
        summary["splits"][split] = {
            "samples": len(samples[split]),
            "labels": counts,
            "episodes_by_weather": episodes.get(split, {}),
        }
    return summary


def majority_records(dataset_dir: str | Path, split: str = "test") -> list[EvalRecord]:
    """The reference every learned system must beat: the training split's most frequent label per task."""
    from ..eval.references import majority_records as references_majority

    samples = _samples(dataset_dir)
    if "train" not in samples or split not in samples:
        raise ValueError(f"{dataset_dir} needs a train and a {split} split for the majority-class reference")
    return references_majority(dataset_dir, split, source="train")


# the runner's names of the references (`majority` is the train majority, the name older results use)
REFERENCE_SYSTEMS = {
    "majority": "train_majority",
    "test_majority": "test_majority",
    "shortcuts": "shortcuts",
    "oracle": "oracle",
    "oracle_ego_visible": "oracle_ego_visible",
    "oracle_shared_visible": "oracle_shared_visible",
}


def reference_systems(dataset_dir: str | Path, split: str = "test") -> tuple[dict[str, Any], list[str]]:
    """Every reference of `bev_connector.eval.references` on `split`: `({name: {"purpose", "records"}}, notes)`.

    A reference the dataset cannot give (e.g. a table written before a column existed) is left out with a note,
    so the references never stop a finished experiment from being reported.
    """
    from ..eval.references import REFERENCES

    systems: dict[str, Any] = {}
    notes: list[str] = []
    for name, key in REFERENCE_SYSTEMS.items():
        purpose, function = REFERENCES[key]
        try:
            records = function(dataset_dir, split)
        except (KeyError, ValueError) as error:  # a missing column or split
            notes.append(f"reference {name} not computed: {type(error).__name__}: {error}")
            continue
        systems[name] = {"purpose": purpose, "records": records}
    return systems, notes


def probe_accuracies(training_results: str | Path) -> dict[str, Any] | None:
    """The connector's probe beside its LLM, from a training run's `all_results.json`.

    Returns:
        `{split: {"llm": {task: accuracy}, "probe": {task: accuracy}}}` for each split the training evaluated
        (the validation split; the test split only if the recipe was given one), or `None` when the file is
        missing or the run has no probe (`probe_accuracy_<task>` absent).
    """
    path = Path(training_results)
    if not path.is_file():
        return None
    metrics = json.loads(path.read_text()).get("metrics", {})
    result = {}
    for split, figures in metrics.items():
        if not isinstance(figures, dict):
            continue
        # the recipe writes keys without the Trainer's `eval_` prefix; accept both
        def pick(name: str, figures: dict = figures) -> dict[str, float]:
            return {
                task: float(figures[key])
                for task in TASKS
                for key in (f"{name}_{task}", f"eval_{name}_{task}")
                if key in figures
            }

        probe = pick("probe_accuracy")
        if probe:
            result[split] = {"llm": pick("accuracy"), "probe": probe}
    return result or None


# ------------------------------------------------------------------------------------------------ encoder
def cache_is_complete(folder: str | Path) -> bool:
    """A complete feature cache folder (the cache writer renames `.partial` only when done)."""
    folder = Path(folder)
    return (folder / "cache.json").is_file() and (folder / "features.npy").is_file()


def check_cache_current(dataset_dir: str | Path, folder: str | Path) -> None:
    """Refuse a feature cache written for another version of the dataset (e.g. re-simulated in place)."""
    from ..encoder.inputs import load_split_table

    info = json.loads((Path(folder) / "cache.json").read_text())
    agent_frames = load_split_table(dataset_dir, "agent_frames")
    current = (len(agent_frames), getattr(agent_frames, "_fingerprint", None))
    cached = (info.get("rows"), info.get("dataset_fingerprint"))
    if cached != current:
        raise ValueError(
            f"the feature cache {folder} was written for other agent frames (rows, fingerprint {cached}) than "
            f"the dataset now holds {current}: delete it (or re-encode with `bev-connector encode --overwrite`)"
        )


def encoder_grid_config(encoder_config: str | None, overrides: Mapping[str, Any]) -> Any:
    """The `BevEncoderConfig` of an encoder recipe's grid, range and classes (its YAML under the preset's
    overrides), without training one: the grid of the perception oracle's cache."""
    import yaml

    from ..encoder.configuration_bev_encoder import BevEncoderConfig

    values = yaml.safe_load(Path(encoder_config).read_text()) if encoder_config else {}
    values = {**(values or {}), **overrides}
    fields = ("bev_range_m", "bev_height", "bev_width", "semantic_classes", "class_mapping")
    return BevEncoderConfig(**{key: values[key] for key in fields if key in values})


def dataset_fingerprint(dataset_dir: str | Path) -> str | None:
    """The simulator's fingerprint of a dataset folder (`simulation.json`)."""
    path = Path(dataset_dir) / "simulation.json"
    return json.loads(path.read_text()).get("fingerprint") if path.is_file() else None


def pretrain_encoder_argv(
    dataset_dir: str | Path,
    encoder_dir: str | Path,
    modality: str,
    config_file: str | None,
    settings: Mapping[str, Any],
    seed: int,
) -> list[str]:
    """Flags of `recipes/pretrain_encoder.py` for the frozen BEV encoder of one modality."""
    argv = ["--config", config_file] if config_file else []
    values = {
        "dataset_dir": dataset_dir,
        "output_dir": encoder_dir,
        "modality": modality,
        "seed": seed,
        **settings,
    }
    for key, value in values.items():
        argv += [f"--{key}", *([str(v) for v in value] if isinstance(value, list | tuple) else [str(value)])]
    return argv


def pretrain_encoder(argv: list[str], encoder_dir: str | Path) -> None:
    """Pre-train (unless `encoder_dir` already holds it) with the encoder recipe's Python entry."""
    from ..encoder.pretrain_recipe import parse_pretraining_args, run_pretraining

    if not (Path(encoder_dir) / "config.json").is_file():
        run_pretraining(*parse_pretraining_args(argv))


# -------------------------------------------------------------------------------------------------- heads
def run_sequence_heads(
    kind: str,
    dataset_dir: str | Path,
    cache_name: str,
    preset: Any,
    progress: bool = True,
    test_ids: set[str] | None = None,
    test_block_frames: int = 256,
) -> dict[str, Any]:
    """Train one `kind` head per task (train split), early-stopped on validation, and predict the test split (its
    `test_ids` questions only, when given). The train and validation questions are those of every
    `preset.head_frame_stride`-th frame; the test split's windows are gathered `test_block_frames` distinct
    frames at a time, after training.

    `kind` is a `SequenceHeadConfig.kind` (the head reads the ego's windows) or `collaborative_<kind>` (the ego's
    windows beside the max-fused helpers', `head_windows(num_helpers=max_agents - 1)`). Returns
    `{"records": [...], "training": {task: summary}}` (JSON-ready)."""
    from ..data.dataset import (
        connector_fields_from_cache,
        load_rsu_positions,
        load_samples,
        open_feature_cache,
    )
    from ..eval.head_inputs import head_windows
    from .plan import COLLABORATIVE_PREFIX

    cache = open_feature_cache(dataset_dir, cache_name)
    # the heads see the same window, and the same link geometry, as the connectors
    num_frames = int(recipe_value(preset, "num_frames"))
    window = str(recipe_value(preset, "temporal_window"))
    bev_range_m = connector_fields_from_cache(cache)["bev_range_m"]
    inputs: dict[str, Any] = {"bev_range_m": bev_range_m}
    if recipe_value(preset, "use_link_geometry"):
        inputs["rsu_positions"] = load_rsu_positions(dataset_dir)
    if kind.startswith(COLLABORATIVE_PREFIX):
        kind = kind.removeprefix(COLLABORATIVE_PREFIX)
        inputs["num_helpers"] = int(recipe_value(preset, "max_agents")) - 1
    def questions(split: str) -> Any:
        samples = load_samples(dataset_dir, split)
        if split == "test":
            keep = None if test_ids is None else (lambda sample_id: sample_id in test_ids)
            column = "sample_id"
        else:
            stride = preset.head_frame_stride
            keep = None if stride == 1 else (lambda frame: frame % stride == 0)
            column = "frame_index"
        return samples if keep is None else samples.filter(keep, input_columns=column)

    # train and validation at once (the heads train on them); the test split afterwards, a block of frames at a
    # time: with the fused helpers a frame's window is 5.6 MB on the benchmark, and every split at once is more
    # than 24 GB
    splits = {split: head_windows(cache, questions(split), num_frames, window, **inputs) for split in SPLITS[:2]}
    channels = int(splits["train"].bev.shape[2])
    head_fields = dict(preset.head)
    models: dict[str, Any] = {}
    training: dict[str, Any] = {}
    for task_index, task in enumerate(TASKS):
        train, validation = (splits[s].of_task(task) for s in SPLITS[:2])
        if len(train) == 0 or len(validation) == 0:
            training[task] = {"skipped": f"no {task} samples in one of the splits"}
            continue
        config = SequenceHeadConfig(kind=kind, in_channels=channels, num_frames=num_frames, **head_fields)
        arguments = HeadTrainingArguments(seed=preset.seed + task_index, **preset.head_training)
        train_rows, train_labels = train.distinct_rows()
        validation_rows, validation_labels = validation.distinct_rows()
        trained = train_sequence_head(
            config, train.bev, train_labels, validation.bev, validation_labels, arguments, f"{kind}/{task}",
            progress=progress, train_rows=train_rows, validation_rows=validation_rows,
        )  # fmt: skip
        models[task] = trained.model
        training[task] = {
            **trained.summary(),
            "train_rows": int(train_labels.numel()),
            "seed": arguments.seed,
        }
    del splits, train, validation
    records = _predict_in_blocks(
        models, cache, questions("test"), num_frames, window, inputs, block_frames=test_block_frames
    )
    for task in models:
        if not any(record.task == task for record in records):
            training[task] = {"skipped": f"no {task} samples in one of the splits"}
    return {"records": records_to_dicts(records), "training": training}


def _predict_in_blocks(
    models: Mapping[str, Any],
    cache: Any,
    samples: Any,
    num_frames: int,
    window: str,
    inputs: Mapping[str, Any],
    block_frames: int,
) -> list[EvalRecord]:
    """Each sample's record from its task's head, the windows gathered `block_frames` distinct frames at a time;
    the records in the order of the tasks, then of `samples` (as from one `head_windows` of the whole split)."""
    from ..eval.head_inputs import SAMPLE_COLUMNS, head_windows

    columns = {key: list(samples[key]) for key in SAMPLE_COLUMNS}
    frames = sorted(set(zip(columns["episode_id"], columns["frame_index"], strict=True)))
    block_of = {frame: index // block_frames for index, frame in enumerate(frames)}
    members: dict[int, list[int]] = {}
    for i, frame in enumerate(zip(columns["episode_id"], columns["frame_index"], strict=True)):
        members.setdefault(block_of[frame], []).append(i)
    ordered: list[tuple[int, int, EvalRecord]] = []
    for indices in members.values():
        block = head_windows(
            cache, {key: [values[i] for i in indices] for key, values in columns.items()}, num_frames, window,
            **inputs,
        )  # fmt: skip
        for task_index, task in enumerate(TASKS):
            if task not in models:
                continue
            positions = [p for p, name in enumerate(block.samples["task"]) if name == task]
            if not positions:
                continue
            part = block.select(positions)
            logits = predict_logits(models[task], part.bev, rows=part.frame_of_sample)  # [N, 2]
            predictions, margins = logits.argmax(-1).tolist(), (logits[:, 1] - logits[:, 0]).tolist()
            for p, i in enumerate(positions):
                row = {key: values[i] for key, values in block.samples.items()}
                record = EvalRecord(row["sample_id"], int(row["episode_id"]), task, row["weather"],
                                    int(row["label"]), int(predictions[p]), float(margins[p]))  # fmt: skip
                ordered.append((task_index, indices[i], record))
    return [record for _, _, record in sorted(ordered, key=lambda item: item[:2])]


def recipe_value(preset: Any, key: str) -> Any:
    """A connector field as the runs see it: the preset's override, else the recipe YAML's, else the default."""
    from ..configuration_bev_connector import BevConnectorConfig

    if key in preset.connector:
        return preset.connector[key]
    if preset.recipe_config is not None:
        import yaml

        from ..recipe_configs import resolve_recipe_config

        content = yaml.safe_load(resolve_recipe_config(preset.recipe_config).read_text()) or {}
        if key in content:
            return content[key]
    return getattr(BevConnectorConfig(), key)
