"""The experiment runner: simulate, encode, train every system, evaluate on held-out test episodes, report.

    bev-connector experiments --preset small --out outputs/small
    python examples/reproduce_paper.py --preset small --out outputs/small

Stages (each caches its output under `OUT/`, so a rerun resumes where the last one stopped):

1. **dataset** `OUT/dataset/` (or `--dataset DIR`): the simulator's preset, with the experiment preset's overrides.
2. **encoders** `OUT/encoders/<modality>/`: one frozen BEV encoder pre-trained per modality (camera+lidar,
   camera, lidar), then its feature cache `DATASET/bev_cache/<modality>/`. A complete cache already in the dataset
   folder is reused as it is (its encoder is recorded in the results).
3. **runs** `OUT/runs/<system>/connector/`: every connector of `plan_runs(preset)`, trained by the training recipe
   (`run_training`, the function behind `recipes/train.py`), model selection on the validation split only. A
   finished connector is reused only if this invocation would train it with the same flags
   (`check_trained_as_planned`).
4. **evaluation** `OUT/runs/<system>/evaluation.json`: the test split, answers decoded by candidate likelihood
   (every system) and by parsed generation (the preset's `generation_systems`); Fig. 3's helper counts.
5. **heads** `OUT/heads/<kind>.json`: LSTM / GRU / Transformer heads, one per task, on the ego's cached windows.
6. **report** `OUT/results.json` (every figure, seeds, commands, timings), `OUT/report.md`, `OUT/*.png`.

The test split is touched only in stage 4-5's final predictions: no choice (checkpoint, epoch, threshold,
hyper-parameter) is made on it.
"""

from __future__ import annotations

import json
import math
import platform
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from ..atomic_write import atomic_write_json
from ..eval.metrics import (
    TASKS,
    EvalRecord,
    evaluate_records,
    metrics_by_task,
    paired_bootstrap,
    records_from_dicts,
    records_to_dicts,
    roc_auc,
    roc_curve,
    with_sample_fields,
)
from ..eval.prior_adjustment import PRIOR_ADJUSTED
from ..eval.test_questions import keep_questions
from ..output_guard import finished_record, run_fingerprint
from ..recipe_configs import resolve_recipe_config
from ..redaction import command_line
from .plan import COLLABORATIVE_PREFIX, HEAD_KINDS, ExperimentPreset, RunSpec, get_preset, plan_runs
from .report import READOUT_SUFFIX, write_report

RESULTS_FILE = "results.json"
# (A, B) pairs whose paired difference A - B every report shows, when both systems ran
# The same connector with every helper masked at evaluation (Fig. 3's zero-helper point), as a system of its own
HELPERS_DROPPED = "bev_injection_helpers_dropped"
PAIRED_COMPARISONS = (
    ("bev_injection", "ego_llm_img_lidar"),
    ("bev_injection", HELPERS_DROPPED),
    ("bev_injection", "lstm"),
    ("bev_injection", "collaborative_lstm"),
    ("collaborative_lstm", "lstm"),
    ("bev_injection", "lm_loss_only"),
    # Table II: the full connector against each ablation, trained at the same seeds on the same data
    ("bev_injection", "no_temporal_fusion"),
    ("bev_injection", "no_qformer"),
    ("bev_injection", "no_warp"),
    # Table I: what each of the ego's modalities adds to its LLM
    ("ego_llm_img_lidar", "ego_llm_lidar"),
    ("ego_llm_img_lidar", "ego_llm_image"),
    # the connectors' own verdicts (readout logit, no LLM): the comparison of what the two connectors know, apart
    # from how well each LLM stage learned to read it
    ("bev_injection_readout", "ego_llm_img_lidar_readout"),
    # the two LLMs' verdicts at the training prior's log-odds (eval.prior_adjustment)
    ("bev_injection_prior_adjusted", "ego_llm_img_lidar_prior_adjusted"),
    ("bev_injection_prior_adjusted", f"{HELPERS_DROPPED}_prior_adjusted"),
)
# the ROC figure's questions: the blockages that only a helper saw coming, the package's question
ROC_TASK, ROC_STRATUM = "blockage", "helper_only"
# a system name with one of these suffixes means that LLM system under another decoding than likelihood
DECODING_SUFFIXES = {READOUT_SUFFIX: "readout", f"_{PRIOR_ADJUSTED}": PRIOR_ADJUSTED}


def _write_json(path: Path, content: Any) -> None:
    """Write atomically (temporary file, fsync, rename): a reader (or a resumed run) never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, content, indent=2, default=_json_default)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, tuple | set):
        return list(value)
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def _flag(value: Any) -> list[str]:
    if isinstance(value, list | tuple):
        return [str(v) for v in value]
    return [str(value)]


class ExperimentRunner:
    """Runs the stages of one experiment preset into `out_dir` (see the module docstring).

    Args:
        preset: an `ExperimentPreset` or its name (`smoke`, `small`, `paper`).
        out_dir: where every stage writes.
        dataset_dir: reuse this simulated dataset instead of simulating one into `OUT/dataset/`.
        progress: tqdm bars and stage messages on stderr.
        command: the command line that started the run (recorded in the results).
        systems: run only these systems (names of `plan_runs`, `lstm`, `gru`, `transformer`); `None` runs all.
            A later run without the restriction resumes and adds the others.
    """

    def __init__(
        self,
        preset: ExperimentPreset | str,
        out_dir: str | Path,
        dataset_dir: str | Path | None = None,
        progress: bool = True,
        command: str | None = None,
        systems: Sequence[str] | None = None,
    ) -> None:
        self.preset = get_preset(preset) if isinstance(preset, str) else preset
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.dataset_given = dataset_dir is not None
        self.dataset_dir = Path(dataset_dir) if dataset_dir is not None else self.out / "dataset"
        self.progress = progress
        self.command = command or f"bev-connector experiments --preset {self.preset.name} --out {self.out}"
        self.commands: dict[str, Any] = {"experiments": self.command}
        self.timings: dict[str, float] = {}
        self.notes: list[str] = []
        self._priors: dict[tuple[str, ...] | None, dict[str, float]] = {}  # training label priors per weather set
        self.runs = plan_runs(self.preset)
        self.head_kinds = list(HEAD_KINDS)
        if systems is not None:
            known = [run.name for run in self.runs] + list(HEAD_KINDS)
            unknown = sorted(set(systems) - set(known))
            if unknown:
                raise ValueError(f"unknown systems {unknown}: choose among {known}")
            self.runs = [run for run in self.runs if run.name in systems]
            self.head_kinds = [kind for kind in HEAD_KINDS if kind in systems]
        # the heads and the majority reference read camera+lidar; other caches only when a run needs them
        needed = {"camera+lidar"} | {run.cache for run in self.runs}
        self.modalities = [m for m in self.preset.modalities if m in needed]
        self._backbone: tuple[Any, Any] | None = None
        self._test_ids: set[str] | None = None

    # ------------------------------------------------------------------------------------------- helpers
    def log(self, message: str) -> None:
        if self.progress:
            print(f"[experiments] {message}", file=sys.stderr, flush=True)

    def _timed(self, name: str, function: Callable[[], Any]) -> Any:
        start = time.perf_counter()
        result = function()
        self.timings[name] = round(self.timings.get(name, 0.0) + time.perf_counter() - start, 3)
        return result

    # --------------------------------------------------------------------------------------- 1. dataset
    def prepare_dataset(self) -> Path:
        """Simulate the dataset (or check the given one); the simulator itself resumes finished episodes."""
        from .steps import dataset_is_complete, dataset_matches, simulate_command, simulate_dataset

        preset = self.preset
        overrides = dict(preset.simulate_overrides)
        self.commands["simulate"] = simulate_command(
            preset.simulate_preset, self.dataset_dir, overrides, preset.simulate_workers
        )
        if self.dataset_given:
            if not dataset_is_complete(self.dataset_dir):
                raise ValueError(
                    f"--dataset {self.dataset_dir} is not a complete `bev-connector simulate` folder"
                )
            self.commands["simulate"] = f"(given dataset {self.dataset_dir})"
            self.log(f"dataset: using {self.dataset_dir}")
            return self.dataset_dir
        if dataset_matches(preset.simulate_preset, self.dataset_dir, overrides):
            self.log(f"dataset: reusing {self.dataset_dir}")
            return self.dataset_dir
        self.log(f"dataset: simulator preset {preset.simulate_preset!r} into {self.dataset_dir}")
        self._timed(
            "simulate",
            lambda: simulate_dataset(
                preset.simulate_preset, self.dataset_dir, overrides, preset.simulate_workers, self.progress
            ),
        )
        return self.dataset_dir

    # -------------------------------------------------------------------------------------- 2. encoders
    def prepare_caches(self) -> dict[str, str]:
        """One frozen encoder + feature cache per modality; returns `{modality: cache name}`."""
        from ..encoder.cache import cache_dir, encode_dataset
        from .steps import cache_is_complete, check_cache_current, pretrain_encoder, pretrain_encoder_argv

        caches = {}
        self.commands.setdefault("pretrain_encoder", {})
        self.commands.setdefault("encode", {})
        self.commands.setdefault("caches", {})
        if self.preset.features != "encoder":
            return self._prepare_visible_ground_truth()
        for modality in self.modalities:
            name = self.preset.cache_name(modality)
            folder = cache_dir(self.dataset_dir, name)
            encoder_dir = self.out / "encoders" / name
            argv = pretrain_encoder_argv(
                self.dataset_dir, encoder_dir, modality, self._repo_file(self.preset.encoder_config),
                {**self.preset.encoder, **({} if self.progress else {"disable_tqdm": True})},
                self.preset.encoder_seed,
            )  # fmt: skip
            caches[modality] = name
            if cache_is_complete(folder):
                check_cache_current(self.dataset_dir, folder)
                self.log(f"encoders: reusing cache {folder}")
            elif self._finished_without(modality):
                # a cache deleted to make room once its runs were done (each is about as large as the dataset)
                self.log(f"encoders: {folder} is gone, but every run on {modality} features is finished: not rebuilt")
                previous = self._recorded_commands()
                if modality in previous.get("encode", {}):
                    for key in ("pretrain_encoder", "encode", "caches"):
                        self.commands[key][modality] = previous[key][modality]
                elif not (encoder_dir / "config.json").is_file():  # another folder's encoder made it: unknown
                    unknown = f"(unknown: the cache {folder} was deleted and no results.json records what made it)"
                    self.commands["pretrain_encoder"][modality] = unknown
                    self.commands["encode"][modality] = unknown
                    self.commands["caches"][modality] = {"modality": modality}
                else:  # an earlier invocation on other systems left it out: the commands are this folder's own
                    self._record_own_commands(modality, argv, encoder_dir, name)
                    self.commands["caches"][modality] = {"encoder": str(encoder_dir), "modality": modality}
                continue
            else:
                self._timed(
                    f"pretrain_encoder/{modality}", lambda a=argv, d=encoder_dir: pretrain_encoder(a, d)
                )
                self.log(f"encoders: caching {modality} features into {folder}")
                self._timed(
                    f"encode/{modality}",
                    lambda d=encoder_dir, m=modality, n=name: encode_dataset(
                        self.dataset_dir, d, n, modality=m, progress=self.progress
                    ),
                )
            # which encoder made the cache (a given dataset may bring caches of its own)
            info = json.loads((folder / "cache.json").read_text())
            self.commands["caches"][modality] = {
                k: info.get(k) for k in ("encoder", "modality", "rows", "shape")
            }
            if _same_path(info.get("encoder"), encoder_dir):
                self._record_own_commands(modality, argv, encoder_dir, name)
            else:  # another run's encoder made the cache: this run's commands were not run, so none is recorded
                reused = f"(not run: the cache {folder} of encoder {info.get('encoder')} was reused)"
                self.commands["pretrain_encoder"][modality] = reused
                self.commands["encode"][modality] = reused
        return caches

    def _record_own_commands(self, modality: str, argv: list[str], encoder_dir: Path, name: str) -> None:
        """Record the commands by which this folder's own encoder made `modality`'s cache."""
        self.commands["pretrain_encoder"][modality] = command_line("python recipes/pretrain_encoder.py", argv)
        self.commands["encode"][modality] = (
            f"bev-connector encode {self.dataset_dir} --encoder {encoder_dir} --name {name} --modality {modality}"
        )

    def _finished_without(self, modality: str) -> bool:
        """Whether every planned run (and head) on `modality`'s features is trained and evaluated, so that its
        missing cache is needed by no stage of this invocation."""
        from ..training.recipe import RESULTS_FILE as TRAIN_RESULTS

        runs = [run for run in self.runs if run.cache == modality]
        heads = self.head_kinds if modality == "camera+lidar" else []
        return (
            bool(runs or heads)
            and all(
                finished_record(self.run_dir(run) / "connector", TRAIN_RESULTS) is not None
                and (self.run_dir(run) / "evaluation.json").is_file()
                for run in runs
            )
            and all((self.out / "heads" / f"{kind}.json").is_file() for kind in heads)
        )

    def _prepare_visible_ground_truth(self) -> dict[str, str]:
        """The perception oracle's cache in place of the camera+lidar encoder's (`features`)."""
        from ..encoder.cache import cache_dir
        from ..encoder.visible_ground_truth import write_visible_ground_truth_cache
        from .steps import check_cache_current, encoder_grid_config

        name = self.preset.cache_name("camera+lidar")
        folder = cache_dir(self.dataset_dir, name)
        config = encoder_grid_config(self._repo_file(self.preset.encoder_config), self.preset.encoder)
        self.log(f"encoders: none; the perception oracle's cache {folder}")
        self._timed(
            "encode/visible_ground_truth",
            lambda: write_visible_ground_truth_cache(
                self.dataset_dir, config, name, progress=self.progress,
                true_poses=self.preset.features.endswith("_true_poses"),
            ),  # fmt: skip
        )
        check_cache_current(self.dataset_dir, folder)
        info = json.loads((folder / "cache.json").read_text())
        self.commands["pretrain_encoder"]["camera+lidar"] = "(none: visible ground truth)"
        self.commands["encode"]["camera+lidar"] = info.get("encoder")
        self.commands["caches"]["camera+lidar"] = {k: info.get(k) for k in ("encoder", "modality", "rows", "shape")}
        return {"camera+lidar": name}

    # ------------------------------------------------------------------------------------------ 3. runs
    def recipe_argv(self, run: RunSpec, cache_name: str) -> list[str]:
        """The recipe's command-line flags for one run (also recorded as the command that reproduces it)."""
        preset = self.preset
        argv: list[str] = []
        if preset.recipe_config is not None:
            argv += ["--config", self._repo_file(preset.recipe_config)]
        values: dict[str, Any] = {
            "backbone": preset.backbone,
            "dataset_dir": str(self.dataset_dir),
            "cache_name": cache_name,
            "output_dir": str(self.run_dir(run) / "connector"),
            "seed": preset.seed,
            **preset.training,
            **run.training,
            **preset.connector,
            **run.connector,
            **run.data,
        }
        for key in ("backbone_dtype", "attn_implementation"):  # else the recipe config's
            if getattr(preset, key) is not None:
                values[key] = getattr(preset, key)
        if preset.system_prompt is not None:
            values["system_prompt"] = preset.system_prompt
        if not self.progress:
            values["disable_tqdm"] = True
        for key, value in values.items():
            argv += [f"--{key}", *_flag(value)]
        return argv

    def test_question_ids(self) -> set[str] | None:
        """The test questions every system is scored on (the preset's `test_questions` draw), `None`: all of them.

        The ids are written to `OUT/test_questions.json` with their count per task, for readers and rechecks."""
        if self.preset.test_questions is None:
            return None
        if self._test_ids is None:
            from ..data.dataset import load_samples
            from ..eval.test_questions import DRAW_SEED, draw_test_questions

            columns = load_samples(self.dataset_dir, "test").select_columns(["sample_id", "task"])[:]
            ids = draw_test_questions(columns["sample_id"], columns["task"], self.preset.test_questions)
            self._test_ids = set(ids)
            task_of = dict(zip(columns["sample_id"], columns["task"], strict=True))
            counts = {task: sum(task_of[i] == task for i in ids) for task in TASKS}
            _write_json(
                self.out / "test_questions.json",
                {"per_task": self.preset.test_questions, "seed": DRAW_SEED, "counts": counts, "sample_ids": ids},
            )
        return self._test_ids

    @staticmethod
    def _repo_file(name_or_path: str | None) -> str | None:
        """A recipe config (`recipes/configs/...`, or the packaged copy outside a checkout): relative to the
        working directory when it lies below it (so recorded commands hold no machine's paths), else absolute."""
        if name_or_path is None:
            return None
        path = resolve_recipe_config(name_or_path).resolve()
        try:
            return str(path.relative_to(Path.cwd()))
        except ValueError:
            return str(path)

    def run_dir(self, run: RunSpec) -> Path:
        return self.out / "runs" / run.name

    def train_runs(self, caches: dict[str, str]) -> None:
        from ..training.arguments import parse_recipe_args
        from ..training.recipe import RESULTS_FILE as TRAIN_RESULTS
        from ..training.recipe import run_training

        recorded_commands = self._recorded_train_commands()
        self.commands.setdefault("train", {})
        for run in tqdm(self.runs, desc="train connectors", disable=not self.progress):
            argv = self.recipe_argv(run, caches[run.cache])
            command = command_line("python recipes/train.py", argv)
            self.commands["train"][run.name] = command
            connector_dir = self.run_dir(run) / "connector"
            record = finished_record(connector_dir, TRAIN_RESULTS)
            if record is not None:
                recorded = record.get("command") or recorded_commands.get(run.name)
                check_trained_as_planned(run.name, connector_dir, recorded, command, self.dataset_dir)
                self.log(f"runs: {run.name} already trained")
                continue
            if any(connector_dir.glob("checkpoint-*")):
                argv += ["--resume_from_checkpoint", "last"]  # an interrupted run continues
            self.log(f"runs: training {run.name} ({run.purpose})")
            self._timed(
                f"train/{run.name}",
                lambda a=argv, c=command: run_training(*parse_recipe_args(a), command=c),
            )

    def _recorded_train_commands(self) -> dict[str, str]:
        """The training commands that the previous invocation's `results.json` recorded for each run."""
        return self._recorded_commands().get("train", {})

    def _recorded_commands(self) -> dict[str, Any]:
        """The commands that the previous invocation's `results.json` recorded, `{}` without one."""
        path = self.out / RESULTS_FILE
        if not path.is_file():
            return {}
        return json.loads(path.read_text()).get("commands", {})

    # ------------------------------------------------------------------------------------ 4. evaluation
    def backbone(self) -> tuple[Any, Any]:
        """The frozen backbone and tokenizer, loaded once for every evaluation."""
        if self._backbone is None:
            from ..backbones.loading import load_backbone

            self.log(f"evaluation: loading backbone {self.preset.backbone}")
            # the backbone, dtype and kernels the connectors were trained against
            args = self.backbone_arguments()
            self._backbone = load_backbone(
                args.backbone,
                dtype=args.backbone_dtype,
                seed=args.backbone_seed,
                attn_implementation=args.attn_implementation,
            )
        return self._backbone

    def backbone_arguments(self) -> Any:
        """The recipe's `ModelArguments` (its YAML config and the runner's flags), shared by every run."""
        from ..training.arguments import parse_recipe_args

        run = self.runs[0] if self.runs else plan_runs(self.preset)[0]
        return parse_recipe_args(self.recipe_argv(run, run.cache))[0]

    def evaluate_runs(self, caches: dict[str, str]) -> dict[str, dict[str, Any]]:
        """`{system: {"likelihood": [records], "generation": [...], "helpers": {k: [records]}}}` on the test split."""
        evaluations = {}
        for run in tqdm(self.runs, desc="evaluate connectors", disable=not self.progress):
            path = self.run_dir(run) / "evaluation.json"
            if not path.is_file():
                start = time.perf_counter()
                _write_json(path, self._evaluate_run(run, caches[run.cache]))
                self.timings[f"evaluate/{run.name}"] = round(time.perf_counter() - start, 3)
            evaluations[run.name] = _load_evaluation(path)
            self._add_prior_adjusted(run, evaluations[run.name])
        return evaluations

    def _add_prior_adjusted(self, run: RunSpec, evaluation: dict[str, Any]) -> None:
        """The likelihood verdicts re-decided at the training prior's log-odds (`eval.prior_adjustment`), derived
        from the stored margins: no LLM pass, so finished runs gain it on re-assembly."""
        from ..eval.prior_adjustment import prior_adjusted_records, training_label_priors

        if "likelihood" not in evaluation:
            return
        weathers = run.data.get("train_weathers")
        key = tuple(weathers) if weathers else None
        if key not in self._priors:
            self._priors[key] = training_label_priors(self.dataset_dir, "train", weathers=weathers)
        priors = self._priors[key]
        evaluation[PRIOR_ADJUSTED] = prior_adjusted_records(evaluation["likelihood"], priors)
        evaluation[f"helpers_{PRIOR_ADJUSTED}"] = {
            count: prior_adjusted_records(records, priors) for count, records in evaluation["helpers"].items()
        }

    def _evaluate_run(self, run: RunSpec, cache_name: str) -> dict[str, Any]:
        from ..eval.evaluate import evaluate_connector
        from .steps import recipe_value

        backbone, tokenizer = self.backbone()
        decodings = ["likelihood"] + (["generation"] if self.preset.decodes_by_generation(run.name) else [])
        connector_dir = self.run_dir(run) / "connector"
        if json.loads((connector_dir / "config.json").read_text()).get("use_readout_token"):
            decodings.append("readout")  # the connector's own verdict beside its LLM's
        common = dict(
            split="test",
            cache_name=cache_name,
            batch_size=self.preset.eval_batch_size,
            max_new_tokens=self.preset.max_new_tokens,
            system_prompt=self.preset.system_prompt,
            sample_ids=sorted(ids) if (ids := self.test_question_ids()) is not None else None,
            progress=self.progress,
        )
        self.log(f"evaluation: {run.name} on the test split ({', '.join(decodings)})")
        # A run trained with fewer helpers is tested with the same count; weathers are never filtered at test.
        result = evaluate_connector(
            connector_dir, self.dataset_dir, backbone, tokenizer, num_helpers=run.data.get("num_helpers"),
            decodings=decodings, **common,
        )  # fmt: skip
        content: dict[str, Any] = {
            decoding: {"records": records_to_dicts(r["records"]), "texts": r["texts"]}
            for decoding, r in result.items()
        }
        content["helpers"] = {}
        max_helpers = recipe_value(self.preset, "max_agents") - 1
        for count in run.eval_helpers:
            if count >= max_helpers and run.data.get("num_helpers") is None:
                # all helpers kept: the unmasked evaluation above is this point
                content["helpers"][str(count)] = content["likelihood"]["records"]
                continue
            masked = evaluate_connector(
                connector_dir, self.dataset_dir, backbone, tokenizer, num_helpers=count, decodings=["likelihood"],
                **common,
            )  # fmt: skip
            content["helpers"][str(count)] = records_to_dicts(masked["likelihood"]["records"])
        return content

    # ----------------------------------------------------------------------------------------- 5. heads
    def train_heads(self, caches: dict[str, str]) -> dict[str, dict[str, Any]]:
        """Non-LLM heads (one per task) on the camera+lidar windows, the ego's alone or beside the fused helpers'
        (`collaborative_*`): `{kind: {"records", "training"}}`."""
        from .steps import run_sequence_heads

        results = {}
        for kind in self.head_kinds:
            path = self.out / "heads" / f"{kind}.json"
            if not path.is_file():
                self.log(f"heads: training {kind} (one per task)")
                content = self._timed(
                    f"heads/{kind}",
                    lambda k=kind: run_sequence_heads(
                        k, self.dataset_dir, caches["camera+lidar"], self.preset, progress=self.progress,
                        test_ids=self.test_question_ids(),
                    ),
                )
                _write_json(path, content)
            content = json.loads(path.read_text())
            results[kind] = {
                "records": keep_questions(records_from_dicts(content["records"]), self.test_question_ids()),
                "training": content["training"],
            }
        return results

    # ---------------------------------------------------------------------------------------- 6. report
    def assemble(
        self, evaluations: dict[str, dict[str, Any]], heads: dict[str, dict[str, Any]]
    ) -> dict[str, Any]:
        """Every figure of the experiment as one JSON-ready dict (see `bev_connector.experiments.report`)."""
        from ..eval.evaluate import DECODINGS
        from ..eval.references import sample_fields
        from ..training.recipe import RESULTS_FILE as TRAIN_RESULTS
        from .steps import dataset_summary, probe_accuracies, reference_systems

        preset = self.preset
        # the questions' evidence strata and scene families, where the dataset stores them (else records keep None)
        fields = sample_fields(self.dataset_dir, "test")
        evaluate = lambda records: evaluate_records(  # noqa: E731
            with_sample_fields(records, fields), num_resamples=preset.bootstrap_resamples, seed=preset.seed
        )
        systems: dict[str, Any] = {}
        for run in self.runs:
            result = evaluations[run.name]
            systems[run.name] = {
                "kind": "llm",
                "purpose": run.purpose,
                "cache": run.cache,
                "connector_overrides": run.connector,
                "data": run.data,
                "evaluations": {d: evaluate(result[d]) for d in (*DECODINGS, PRIOR_ADJUSTED) if d in result},
            }
            probe = probe_accuracies(self.run_dir(run) / "connector" / TRAIN_RESULTS)
            if probe is not None:
                systems[run.name]["probe"] = probe
        dropped = evaluations.get("bev_injection", {}).get("helpers", {}).get("0")
        if dropped is not None:
            systems[HELPERS_DROPPED] = {
                "kind": "llm",
                "purpose": "BEV injection with every helper masked at evaluation (Fig. 3's zero-helper point)",
                "cache": "camera+lidar",
                "evaluations": {"likelihood": evaluate(dropped)},
            }
            adjusted = evaluations["bev_injection"].get(f"helpers_{PRIOR_ADJUSTED}", {}).get("0")
            if adjusted is not None:
                systems[HELPERS_DROPPED]["evaluations"][PRIOR_ADJUSTED] = evaluate(adjusted)
        for kind, head in heads.items():
            systems[kind] = {
                "kind": "head",
                "purpose": "Table I",
                "cache": "camera+lidar",
                "helpers": kind.startswith(COLLABORATIVE_PREFIX),
                "training": head["training"],
                "evaluations": {"head": evaluate(head["records"])},
            }
        references, notes = reference_systems(self.dataset_dir, "test")
        self.notes += [note for note in notes if note not in self.notes]
        for name, reference in references.items():
            systems[name] = {
                "kind": "reference",
                "purpose": reference["purpose"],
                "evaluations": {"reference": evaluate(keep_questions(reference["records"], self.test_question_ids()))},
            }
        dataset = dataset_summary(self.dataset_dir)
        return {
            "preset": preset.name,
            "decodings": ["likelihood"] + (["generation"] if any("generation" in e for e in evaluations.values()) else []),
            "setup": self._setup(),
            "systems": systems,
            "paired": self._paired(evaluations, heads, fields),
            "roc": self._roc(evaluations, heads, fields),
            "fig3": self._fig3(evaluations),
            "fig4": self._fig4(evaluations),
            "dataset": dataset,
            "seeds": {
                "experiment": preset.seed,
                "encoder": preset.encoder_seed,
                "training": preset.seed,
                "heads": preset.seed,
                "bootstrap": preset.seed,
                "simulation": dataset.get("seed"),
            },
            "commands": self.commands,
            "timings_s": self.timings,
            "stage_timings_s": self._stage_timings(),
            "notes": self.notes,
            "preset_config": _preset_dict(preset),
            "environment": {"python": platform.python_version(), "platform": platform.platform()},
        }

    def _paired(
        self,
        evaluations: dict[str, dict[str, Any]],
        heads: dict[str, dict[str, Any]],
        fields: dict[str, dict[str, str | None]],
    ) -> dict[str, Any]:
        """Paired episode-bootstrap differences of `PAIRED_COMPARISONS` (BEV injection against the ego-only LLM,
        itself with its helpers masked, the ego-only and the collaborative LSTM head, the paper's LM-loss
        recipe and Table II's ablations; the ego-only LLM against its one-modality twins (Table I); the
        collaborative head against the ego-only one; the two connectors' readout verdicts and their LLMs'
        prior-adjusted verdicts), on the same test questions (likelihood decoding unless the pair names another):
        `{"A - B": paired_bootstrap(A, B)}`, plus one per stratum when the questions carry strata."""
        records = _record_sets(evaluations, heads)
        paired: dict[str, Any] = {}
        for a, b in PAIRED_COMPARISONS:
            if a not in records or b not in records:
                continue
            first, second = (with_sample_fields(records[name], fields) for name in (a, b))
            bootstrap = lambda x, y: paired_bootstrap(  # noqa: E731
                x, y, num_resamples=self.preset.bootstrap_resamples, seed=self.preset.seed
            )
            try:
                decoding = next((d for suffix, d in DECODING_SUFFIXES.items() if a.endswith(suffix)), "likelihood")
                entry = {"a": a, "b": b, "decoding": decoding, **bootstrap(first, second)}
            except ValueError as error:  # not the same questions (e.g. a run restricted to other samples)
                self.notes.append(f"no paired difference {a} - {b}: {error}")
                continue
            strata = sorted({r.stratum for r in first if r.stratum is not None})
            if strata:
                entry["by_stratum"] = {
                    stratum: bootstrap(
                        [r for r in first if r.stratum == stratum], [r for r in second if r.stratum == stratum]
                    )
                    for stratum in strata
                }
            paired[f"{a} - {b}"] = entry
        return paired

    def _stage_timings(self) -> dict[str, float]:
        """Every stage's time, as measured by the invocation that ran it: a resumed run keeps the earlier
        invocations' figures (from the previous `results.json`) and adds or replaces the stages it ran itself."""
        stages: dict[str, float] = {}
        previous = self.out / RESULTS_FILE
        if previous.is_file():
            try:
                earlier = json.loads(previous.read_text())
            except json.JSONDecodeError:
                earlier = {}
            # a results file written before stage timings were kept holds one invocation's timings only
            stages.update(earlier.get("stage_timings_s", earlier.get("timings_s", {})))
        stages.update(self.timings)
        stages.pop("total_this_invocation", None)
        return stages

    def _setup(self) -> dict[str, Any]:
        from ..backbones.loading import resolve_dtype

        preset = self.preset
        args = self.backbone_arguments()
        return {
            "backbone (frozen)": f"{args.backbone} ({resolve_dtype(args.backbone_dtype)}, "
            f"{args.attn_implementation or 'sdpa'} attention)",
            "features": "frozen BEV encoders' features"
            if preset.features == "encoder"
            else "perception oracle: each agent's true boxes of the objects its own LiDAR hit (no encoder)"
            + ("; helpers warped with their true poses" if preset.features.endswith("_true_poses") else ""),
            "test split": "held-out test episodes; model selection on the validation split only",
            "LLM decodings": "likelihood = best-scoring candidate verdict; generation = greedy text parsed by "
            "parse_answer (unparsed = wrong)",
            "Fig. 3": "helpers masked at evaluation of the full model"
            if preset.fig3_mode == "eval_mask"
            else "one connector trained and tested per helper count",
            "Fig. 4": "trained and validated on noon episodes only; tested on every test weather",
            "bootstrap_resamples": preset.bootstrap_resamples,
            "bootstrap unit": "episode",
        }

    def _roc(
        self,
        evaluations: dict[str, dict[str, Any]],
        heads: dict[str, dict[str, Any]],
        fields: dict[str, dict[str, str | None]],
    ) -> dict[str, Any]:
        """ROC curves of `ROC_TASK` within `ROC_STRATUM` (the helper-only blockages) for every scored system: the
        LLMs' margins, the connectors' readout logits, the helpers-dropped connector and the heads, each with the
        operating point of its own verdicts (and, for the LLMs, of the prior-adjusted ones). Empty without strata
        or without both classes there."""
        sets = _record_sets(evaluations, heads)
        adjusted_suffix = f"_{PRIOR_ADJUSTED}"
        curves = {}
        for name, records in sets.items():
            if name.endswith(adjusted_suffix):  # the same margins as `name` without it: a point on that curve
                continue
            adjusted = sets.get(f"{name}{adjusted_suffix}")
            chosen = [r for r in with_sample_fields(records, fields) if r.task == ROC_TASK and r.stratum == ROC_STRATUM]
            labels = [r.label for r in chosen]
            if not chosen or any(r.score is None for r in chosen) or len(set(labels)) < 2:
                continue
            curve = roc_curve(labels, [r.score for r in chosen])
            curves[name] = {**curve, "auc": roc_auc(labels, [r.score for r in chosen]), "point": _operating_point(chosen)}
            if adjusted is not None:
                kept = {r.sample_id for r in chosen}
                curves[name]["prior_adjusted_point"] = _operating_point([r for r in adjusted if r.sample_id in kept])
        return {"task": ROC_TASK, "stratum": ROC_STRATUM, "curves": curves}

    def _fig3(self, evaluations: dict[str, dict[str, Any]]) -> dict[str, Any]:
        preset = self.preset
        points = []
        for count in preset.helper_counts:
            if preset.fig3_mode == "eval_mask":
                if "bev_injection" not in evaluations:
                    break
                records = evaluations["bev_injection"]["helpers"].get(str(count))
            else:
                if f"helpers_{count}" not in evaluations:
                    continue
                records = evaluations[f"helpers_{count}"]["likelihood"]
            if not records:
                continue
            points.append(_macro_point(records, preset, num_helpers=count))
        mode = (
            "helpers masked at evaluation" if preset.fig3_mode == "eval_mask" else "trained per helper count"
        )
        return {"mode": mode, "decoding": "likelihood", "points": points}

    def _fig4(self, evaluations: dict[str, dict[str, Any]]) -> dict[str, Any]:
        systems = {}
        for name, run_name in (
            ("bev_injection", "fig4_bev_injection"),
            ("ego_llm_img_lidar", "fig4_ego_llm_img_lidar"),
        ):
            if run_name not in evaluations:
                continue
            records = evaluations[run_name]["likelihood"]
            by_weather = {}
            for weather in sorted({r.weather for r in records}):
                subset = [r for r in records if r.weather == weather]
                point = _macro_point(subset, self.preset)
                point["num_episodes"] = len({r.episode_id for r in subset})
                by_weather[weather] = point
            systems[name] = by_weather
        return {"decoding": "likelihood", "trained_on": ["noon"], "systems": systems}

    # -------------------------------------------------------------------------------------------- all
    def run(self) -> dict[str, Any]:
        """Run (or resume) every stage and write `results.json`, `report.md` and the plots."""
        if self.progress:
            return self._run()
        # the libraries' own bars too (loading and saving weights, dataset maps), restored afterwards
        import datasets
        import transformers

        bars_on = transformers.utils.logging.is_progress_bar_enabled(), datasets.is_progress_bar_enabled()
        transformers.utils.logging.disable_progress_bar()
        datasets.disable_progress_bars()
        try:
            return self._run()
        finally:
            if bars_on[0]:
                transformers.utils.logging.enable_progress_bar()
            if bars_on[1]:
                datasets.enable_progress_bars()

    def _run(self) -> dict[str, Any]:
        start = time.perf_counter()
        self.prepare_dataset()
        self._check_same_dataset()
        caches = self.prepare_caches()
        self._check_splits()
        self.train_runs(caches)
        evaluations = self.evaluate_runs(caches)
        heads = self.train_heads(caches)
        self.timings["total_this_invocation"] = round(time.perf_counter() - start, 3)
        results = self.assemble(evaluations, heads)
        _write_json(self.out / RESULTS_FILE, results)
        paths = write_report(results, self.out)
        self.log(f"wrote {self.out / RESULTS_FILE}, " + ", ".join(str(p) for p in paths.values()))
        return results

    def _check_same_dataset(self) -> None:
        """Every stage under OUT/ must come from one dataset: refuse to resume on a different one."""
        from .steps import dataset_fingerprint

        path = self.out / "experiment.json"
        current = {
            "dataset_dir": str(self.dataset_dir),
            "dataset_fingerprint": dataset_fingerprint(self.dataset_dir),
        }
        if path.is_file():
            recorded = json.loads(path.read_text())
            if recorded.get("dataset_fingerprint") != current["dataset_fingerprint"]:
                raise ValueError(
                    f"{self.out} holds results of another dataset ({recorded}), not of {current}: "
                    "use a new --out folder (or delete this one)"
                )
        else:
            _write_json(path, {**current, "preset": self.preset.name})

    def _check_splits(self) -> None:
        from .steps import split_episodes

        episodes = split_episodes(self.dataset_dir)
        for split in ("train", "validation", "test"):
            if not episodes.get(split):
                raise ValueError(
                    f"the dataset {self.dataset_dir} has no {split} episodes ({episodes}): the experiments need "
                    "held-out validation and test episodes; simulate more episodes"
                )
        if len(episodes["test"]) < 5:
            self.notes.append(
                f"only {len(episodes['test'])} test episodes: the episode-bootstrap intervals are coarse and a "
                "single episode can swing every figure"
            )
        weathers = split_episodes(self.dataset_dir, by="weather")
        missing = sorted({"noon", "night", "rain"} - set(weathers.get("test", {})))
        if missing and any(run.purpose == "Fig. 4" for run in self.runs):
            self.notes.append(f"the test split has no {', '.join(missing)} episodes: Fig. 4 lacks those bars")
        self.runs = [self._adapt_to_splits(run, weathers) for run in self.runs]
        self.runs = [run for run in self.runs if run is not None]

    def _adapt_to_splits(self, run: RunSpec, weathers: dict[str, Any]) -> RunSpec | None:
        """Drop a weather-restricted run whose training weathers are absent; widen its validation if needed."""
        import dataclasses

        wanted = run.data.get("train_weathers")
        if wanted and not set(wanted) & set(weathers.get("train", {})):
            self.notes.append(f"{run.name} skipped: the train split has no {wanted} episodes")
            return None
        validation = run.data.get("eval_weathers")
        if validation and not set(validation) & set(weathers.get("validation", {})):
            self.notes.append(
                f"{run.name}: the validation split has no {validation} episodes, so its validation (checkpoint "
                "selection) uses every weather: the weather shift is then not strictly zero-shot"
            )
            data = {k: v for k, v in run.data.items() if k != "eval_weathers"}
            return dataclasses.replace(run, data=data)
        return run


def _record_sets(evaluations: dict[str, dict[str, Any]], heads: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Every scored record set by system name: each LLM run's likelihood records under its own name and its other
    decodings under `DECODING_SUFFIXES`, the heads' records, and BEV injection with its helpers masked
    (`HELPERS_DROPPED`, likelihood and prior-adjusted)."""
    records = {name: result["likelihood"] for name, result in evaluations.items() if "likelihood" in result}
    records.update({kind: head["records"] for kind, head in heads.items()})
    for suffix, decoding in DECODING_SUFFIXES.items():
        records.update({f"{name}{suffix}": r[decoding] for name, r in evaluations.items() if decoding in r})
    for key, suffix in (("helpers", ""), (f"helpers_{PRIOR_ADJUSTED}", f"_{PRIOR_ADJUSTED}")):
        dropped = evaluations.get("bev_injection", {}).get(key, {}).get("0")
        if dropped is not None:
            records[f"{HELPERS_DROPPED}{suffix}"] = dropped
    return records


def _operating_point(records: Sequence[EvalRecord]) -> list[float]:
    """`[false-positive rate, true-positive rate]` of the records' verdicts (an undecoded answer counts as wrong)."""
    positives = [r for r in records if r.label == 1]
    negatives = [r for r in records if r.label == 0]
    return [sum(r.prediction == 1 for r in negatives) / len(negatives), sum(r.prediction == 1 for r in positives) / len(positives)]


def _macro_point(records: Sequence[EvalRecord], preset: ExperimentPreset, **extra: Any) -> dict[str, Any]:
    report = evaluate_records(records, num_resamples=preset.bootstrap_resamples, seed=preset.seed)
    metrics = report["metrics"]
    interval = report["intervals"].get("overall", {}).get("macro_accuracy", [math.nan, math.nan])
    return {
        **extra,
        "macro_accuracy": metrics["overall"]["macro_accuracy"],
        "interval": list(interval),
        "accuracy": {task: metrics[task]["accuracy"] for task in TASKS if task in metrics},
        "num_samples": len(records),
    }


def _load_evaluation(path: Path) -> dict[str, Any]:
    content = json.loads(path.read_text())
    loaded: dict[str, Any] = {
        "helpers": {k: records_from_dicts(v) for k, v in content.get("helpers", {}).items()}
    }
    for decoding in ("likelihood", "generation", "readout"):  # evaluate.DECODINGS, without importing torch
        if decoding in content:
            loaded[decoding] = records_from_dicts(content[decoding]["records"])
    return loaded


def _preset_dict(preset: ExperimentPreset) -> dict[str, Any]:
    import dataclasses

    return json.loads(json.dumps(dataclasses.asdict(preset), default=_json_default))


def _same_path(recorded: str | None, path: Path) -> bool:
    """Whether a path recorded in a cache's metadata names `path` (relative paths are taken from the cwd)."""
    return recorded is not None and Path(recorded).resolve() == Path(path).resolve()


def _command_fingerprint(command: str, dataset_dir: Path) -> str | None:
    """A digest of what a `python recipes/train.py ...` command trains: its recipe arguments read against
    `dataset_dir` (a moved experiment folder keeps its connectors: the runner checks the dataset's content
    itself), with the connector flags resolved into the `BevConnectorConfig` they build (so a flag spelled out
    at the config's default is the same connector). None if the command no longer parses."""
    import shlex
    from types import SimpleNamespace

    from ..configuration_bev_connector import BevConnectorConfig
    from ..training.arguments import parse_recipe_args

    argv = shlex.split(command)[2:]
    if "--dataset_dir" in argv[:-1]:
        argv[argv.index("--dataset_dir") + 1] = str(dataset_dir)
    try:
        model_args, data_args, connector_args, training_args = parse_recipe_args(argv)
        connector = SimpleNamespace(**BevConnectorConfig(**connector_args.overrides()).to_dict())
    except (SystemExit, ValueError):
        return None
    return run_fingerprint((model_args, data_args, connector, training_args))


def check_trained_as_planned(
    name: str, connector_dir: Path, recorded_command: str | None, command: str, dataset_dir: Path
) -> None:
    """Refuse to reuse a finished connector that was trained with other flags than this invocation plans.

    The two training commands are compared by their recipe fingerprints (`bev_connector.output_guard`), so a flag
    spelled out at its default value, the progress bars or the folders do not count. `recorded_command` is the
    one in the connector's `all_results.json`, or for a connector trained before it was recorded there, the one in
    the experiment folder's previous `results.json`; without either the connector is reused unchecked.

    Raises:
        ValueError: the recorded command trains another configuration (or no longer parses).
    """
    if recorded_command is None:
        return
    if _command_fingerprint(recorded_command, dataset_dir) == _command_fingerprint(command, dataset_dir):
        return
    raise ValueError(
        f"runs: {name}: {connector_dir} holds a connector trained with other flags than this invocation's "
        f"(trained by: {recorded_command}; this invocation would train it by: {command}). Rerun with the flags "
        "that trained it (the folder's results.json records its experiments command), or use a new --out folder"
    )


def run_experiments(
    preset: ExperimentPreset | str,
    out_dir: str | Path,
    dataset_dir: str | Path | None = None,
    progress: bool = True,
    command: str | None = None,
    systems: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Run (or resume) the paper's experiments at one preset; see the module docstring. Returns the results."""
    return ExperimentRunner(preset, out_dir, dataset_dir, progress, command, systems).run()


def summary_line(results: dict[str, Any], decoding: str = "likelihood") -> str:
    """One line: macro-average accuracy of BEV injection vs the ego-only LLM, with intervals."""
    parts = []
    for name in ("bev_injection", "ego_llm_img_lidar", "transformer", "majority"):
        entry = results["systems"].get(name)
        if entry is None:
            continue
        evaluation = entry["evaluations"].get(decoding) or next(iter(entry["evaluations"].values()))
        value = evaluation["metrics"]["overall"]["macro_accuracy"]
        low, high = evaluation["intervals"].get("overall", {}).get("macro_accuracy", [math.nan, math.nan])
        parts.append(f"{name} {100 * value:.1f} [{100 * low:.1f}, {100 * high:.1f}]")
    return "macro-avg accuracy (test, 95% CI): " + "; ".join(parts)


__all__ = ["ExperimentRunner", "run_experiments", "summary_line", "metrics_by_task"]
