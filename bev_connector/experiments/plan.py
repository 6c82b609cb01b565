"""What the experiment runner trains and evaluates: presets and the connector runs behind each table and figure.

A *run* is one connector trained with the training recipe (`bev_connector.training.recipe.run_training`) and
evaluated on the test split. Table I's ego-only LLM baselines, the BEV-injection model, Table II's ablations and
Fig. 4's noon-trained pair are runs; Fig. 3 re-evaluates the BEV-injection run with helpers masked; the non-LLM
heads (`bev_connector.eval.baselines`) and the majority-class reference are trained apart.

Presets:

- `smoke`: seconds to a minute, the tests' preset: a few short simulated episodes, tiny random LLM (`tiny:llama`),
  tiny encoders and connectors, a handful of optimizer steps. Its numbers mean nothing; it proves the pipeline.
- `small`: the CPU preset (the demo's scale): SmolLM2-135M-Instruct (embedded GGUF), the simulator's `small`
  preset, a few hundred connector steps per run. Its numbers are a real, small measurement.
- `paper`: the paper's protocol (docs/design.md): 50 episodes x 200 frames, 15 epochs, batch 16, AdamW with weight
  decay 0.05, cosine from 1e-4 with 5 % warm-up. Meant for a GPU; the backbone can be switched to
  Llama-3.2-11B-Vision with `--backbone`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from ..eval.baselines import EGO_LLM_BASELINES
from ..eval.test_questions import check_per_task

MODALITY_OF_CACHE = {"camera+lidar": "camera+lidar", "camera": "camera", "lidar": "lidar"}
# The non-LLM sequence heads: the paper's three on the ego's windows, and an LSTM on the ego's windows beside the
# fused helpers' ("collaborative_"), which shows what the LLM adds beyond fusion itself.
HEAD_KINDS = ("lstm", "gru", "transformer", "collaborative_lstm")
COLLABORATIVE_PREFIX = "collaborative_"
FIG3_MODES = ("eval_mask", "train_per_count")
# `helpers_<n>`: Fig. 3's connector trained and tested with n helpers (the `train_per_count` mode)
TRAINED_HELPERS_PREFIX = "helpers_"
# What the connectors and heads read: the frozen encoders' features, or the perception oracle of
# `bev_connector.encoder.visible_ground_truth` (each agent's true class map of the objects its LiDAR hit), which
# takes the encoder out of the comparison
FEATURES = ("encoder", "visible_ground_truth", "visible_ground_truth_true_poses")


@dataclass(frozen=True)
class RunSpec:
    """One connector run.

    Attributes:
        name: the system's name in the results (e.g. `bev_injection`, `no_qformer`).
        cache: feature cache (= encoder modality) it reads: `camera+lidar`, `camera` or `lidar`.
        connector: `BevConnectorConfig` overrides of this run (on top of the preset's).
        data: recipe data flags of this run (e.g. `{"train_weathers": ["noon"]}`).
        training: recipe training flags of this run, over the preset's (e.g. the paper's recipe's).
        eval_helpers: helper counts to evaluate at, besides all helpers (Fig. 3, eval-time masking).
        purpose: which table or figure it serves.
    """

    name: str
    cache: str
    connector: dict[str, Any] = field(default_factory=dict)
    data: dict[str, Any] = field(default_factory=dict)
    training: dict[str, Any] = field(default_factory=dict)
    eval_helpers: tuple[int, ...] = ()
    purpose: str = ""


@dataclass
class ExperimentPreset:
    """Everything the runner needs to know about one scale of the experiments.

    Attributes:
        name: preset name.
        simulate_preset: the simulator preset generating the dataset.
        simulate_overrides: simulator settings changed for this experiment preset (e.g. more, shorter episodes).
        simulate_workers: parallel simulator processes.
        backbone: frozen LLM (`load_backbone` name: `tiny:<family>`, `smollm2`, a Hub id or folder).
        backbone_dtype: its weights' dtype (`load_backbone`'s `dtype`), overriding the recipe config's; `None`: the
            recipe config's. The evaluation loads the backbone as the recipe trains it.
        attn_implementation: the backbone's attention kernels (`"eager"`, `"sdpa"`), overriding the recipe
            config's; `None`: the recipe config's.
        recipe_config: YAML of the training recipe (under `recipes/configs/`), or `None` for its defaults.
        training: recipe flags shared by every run (steps, batch size, evaluation cadence, ...).
        connector: `BevConnectorConfig` overrides shared by every run (sizes of the connector).
        encoder_config: YAML of the encoder pre-training recipe (under `recipes/configs/`).
        encoder: flags of the encoder pre-training recipe overriding that YAML (one encoder per modality).
        modalities: encoders / caches to build; the ego-only LLM baselines need all three.
        head: `SequenceHeadConfig` fields of the non-LLM heads.
        head_training: `HeadTrainingArguments` fields.
        head_frame_stride: the heads train and early-stop on the questions of every k-th frame of the train and
            validation splits (their windows are held in memory); they are tested on every test question.
        test_questions: `{task: n}`: every system is tested on a seeded draw of `n` test questions of `task`
            (`bev_connector.eval.test_questions`) and on all questions of the tasks not named; `None`: on all.
        helper_counts: Fig. 3's x axis.
        fig3_mode: `eval_mask` (mask helpers of the full model at evaluation) or `train_per_count` (also train one
            connector per helper count, with the same count at training and evaluation).
        generation_systems: systems also decoded by free generation (all others: likelihood only), `("*",)` = all.
        max_new_tokens: generation budget.
        eval_batch_size: sequences per forward pass at evaluation.
        bootstrap_resamples: bootstrap replicates of every confidence interval.
        seed: seed of the connectors' training, the heads and the bootstrap.
        encoder_seed: seed of the frozen encoders' pre-training, varied apart from `seed`: the two sources of
            spread (the features, the connector trained on them) are measured separately. The cache of
            encoder seed 0 is `DATASET/bev_cache/<modality>`, of seed `s > 0` `<modality>-encoder-seed<s>`.
        system_prompt: system message for chat templates (the same at training and evaluation).
        features: `encoder` (each modality's frozen encoder) or `visible_ground_truth` (the perception oracle:
            no encoder is trained, every system reads the cache `DATASET/bev_cache/visible-ground-truth`; only
            the camera+lidar systems run, since the oracle has no per-sensor variants), or
            `visible_ground_truth_true_poses` (the same, warped with the agents' true poses:
            `DATASET/bev_cache/visible-ground-truth-true-poses`).
    """

    name: str
    simulate_preset: str
    simulate_overrides: dict[str, Any] = field(default_factory=dict)
    simulate_workers: int = 1
    backbone: str = "smollm2"
    backbone_dtype: str | None = None
    attn_implementation: str | None = None
    recipe_config: str | None = None
    training: dict[str, Any] = field(default_factory=dict)
    connector: dict[str, Any] = field(default_factory=dict)
    encoder_config: str | None = None
    encoder: dict[str, Any] = field(default_factory=dict)
    modalities: tuple[str, ...] = ("camera+lidar", "camera", "lidar")
    head: dict[str, Any] = field(default_factory=dict)
    head_training: dict[str, Any] = field(default_factory=dict)
    head_frame_stride: int = 1
    test_questions: dict[str, int] | None = None
    helper_counts: tuple[int, ...] = (0, 1, 2, 3, 4, 5)
    fig3_mode: str = "eval_mask"
    generation_systems: tuple[str, ...] = ("bev_injection", "ego_llm_img_lidar")
    max_new_tokens: int = 24
    eval_batch_size: int = 16
    bootstrap_resamples: int = 1000
    seed: int = 0
    encoder_seed: int = 0
    system_prompt: str | None = None
    features: str = "encoder"

    def __post_init__(self) -> None:
        if self.features not in FEATURES:
            raise ValueError(f"features must be one of {FEATURES}, got {self.features!r}")
        if self.features != "encoder" and tuple(self.modalities) != ("camera+lidar",):
            raise ValueError(
                f"features={self.features!r} replaces the camera+lidar encoder only: set "
                f"modalities=('camera+lidar',), got {self.modalities}"
            )
        if self.fig3_mode not in FIG3_MODES:
            raise ValueError(f"fig3_mode must be one of {FIG3_MODES}, got {self.fig3_mode!r}")
        unknown = [m for m in self.modalities if m not in MODALITY_OF_CACHE]
        if unknown or "camera+lidar" not in self.modalities:
            raise ValueError(
                f"modalities must be a subset of {tuple(MODALITY_OF_CACHE)} holding 'camera+lidar', got {self.modalities}"
            )
        if any(not 0 <= k <= 5 for k in self.helper_counts):
            raise ValueError(f"helper_counts must lie in 0..5, got {self.helper_counts}")
        if not (isinstance(self.encoder_seed, int) and self.encoder_seed >= 0):
            raise ValueError(f"encoder_seed must be an integer >= 0, got {self.encoder_seed!r}")
        if not (isinstance(self.head_frame_stride, int) and self.head_frame_stride >= 1):
            raise ValueError(f"head_frame_stride must be an integer >= 1, got {self.head_frame_stride!r}")
        if self.test_questions is not None:
            check_per_task(self.test_questions, "test_questions")

    def cache_name(self, modality: str) -> str:
        """The feature cache of `modality` under this preset's features and encoder seed (see `encoder_seed`)."""
        if self.features != "encoder":
            from ..encoder.visible_ground_truth import DEFAULT_NAME, TRUE_POSES_NAME

            return TRUE_POSES_NAME if self.features.endswith("_true_poses") else DEFAULT_NAME
        return modality if self.encoder_seed == 0 else f"{modality}-encoder-seed{self.encoder_seed}"

    def replace(self, **changes: Any) -> ExperimentPreset:
        return dataclasses.replace(self, **changes)

    def decodes_by_generation(self, system: str) -> bool:
        return "*" in self.generation_systems or system in self.generation_systems


# The `small` preset's connector options (the comment at that preset says why), shared with `smoke` so that the
# tests run the same connector path.
_SMALL_CONNECTOR_RECIPE = {"helper_fusion": "max", "use_readout_token": True, "readout_asked_task": True}

# The `small` preset's training budget and recipe (the comment at that preset says why).
_SMALL_TRAINING = {
    "max_steps": 160,
    "learning_rate": 1e-3,
    "per_device_train_batch_size": 8,
    "eval_steps": 40,
    "save_steps": 40,
    "max_eval_samples": 96,
    "logging_steps": 10,
    "alignment_steps": 400,
    "probe_loss_weight": 5.0,
    "verdict_loss_weight": 10.0,
}

PRESETS: dict[str, ExperimentPreset] = {
    "smoke": ExperimentPreset(
        name="smoke",
        simulate_preset="smoke",
        # three 8-frame episodes with tiny sensors; simulator seed 1 splits them into train (noon), validation
        # (noon) and test (rain), so Fig. 4's zero-shot path runs too
        simulate_overrides={
            "seed": 1,
            "num_episodes": 3,
            "num_frames": 8,
            "weather_counts": {"noon": 2, "rain": 1},
            "lidar": {"beams": 8, "azimuths": 128},
            "cameras": {"width": 32, "height": 24, "spp": 2},
            "radio": {"samples_per_src": 10_000},
        },
        backbone="tiny:llama",
        attn_implementation="eager",  # as the SmolLM2 recipe config, so the tests run its path
        recipe_config="recipes/configs/tiny.yaml",
        training={
            "max_steps": 4,
            "per_device_train_batch_size": 4,
            "per_device_eval_batch_size": 8,
            "eval_strategy": "no",
            "save_strategy": "no",
            "load_best_model_at_end": False,
            "logging_steps": 1,
            "learning_rate": 1e-3,
            # the `small` preset's training path: alignment, joint probe loss, weighted verdict
            "alignment_steps": 2,
            "probe_loss_weight": 5.0,
            "verdict_loss_weight": 10.0,
        },
        connector={
            "num_query_tokens": 4,
            "ego_token_grid": 2,
            "qformer_hidden_size": 32,
            "qformer_num_hidden_layers": 1,
            "qformer_num_attention_heads": 2,
            "qformer_intermediate_size": 64,
            "aggregator_channels": 16,
            **_SMALL_CONNECTOR_RECIPE,
            "readout_from_answers": True,  # the benchmark preset's start, so the tests run its path too
        },
        encoder_config="recipes/configs/encoder_smoke.yaml",
        # a coarse 32 x 32 grid (4 m cells) keeps every connector forward cheap
        encoder={
            "max_steps": 3,
            "train_splits": ["train"],
            "eval_splits": ["validation"],
            "bev_height": 32,
            "bev_width": 32,
            "bev_channels": 16,
        },
        helper_counts=(0, 2, 5),
        head={"stem_channels": 8, "hidden_size": 16, "compute_dtype": "bfloat16_if_native"},
        head_training={"max_epochs": 3, "patience": 2, "batch_size": 16},
        generation_systems=("*",),
        max_new_tokens=6,
        eval_batch_size=16,
        bootstrap_resamples=50,
    ),
    "small": ExperimentPreset(
        name="small",
        simulate_preset="small",
        # 20 episodes of 4 s (16 train / 2 validation / 2 test by episode) instead of the simulator's 8 x 60
        # frames, whose single test episode would leave no honest interval; 4 s hold the first crossers' blockages;
        # the weathers keep its 2:1:1 ratio
        simulate_overrides={"num_episodes": 20, "num_frames": 40},
        simulate_workers=2,
        backbone="smollm2",
        # its dtype (bfloat16 where native) and attention kernels (eager) are the SmolLM2 recipe config's
        recipe_config="recipes/configs/smollm2.yaml",
        # a CPU budget: 160 optimizer steps of batch 8 per connector (about one epoch; the recipe's SmolLM2 config
        # takes 300), so the learning rate is 1e-3 instead of 1e-4 (40 steps at 5e-4 left every answer "Yes" on
        # the validation split); checkpoint chosen on the validation loss. With the LM loss alone those steps
        # went to the reasons' wording and the verdicts stayed near the prior (LoS 0.40 on validation), so the
        # connector is first aligned to the labels without the LLM (200 steps at about 1 s), the label probe's
        # loss stays on, and the verdict token weighs 10 answer tokens: on the whole validation split LoS 0.88
        # (majority 0.51) and availability 0.81 (0.66), blockage still 0.26 (0.79)
        # (results/archive/recipe_flags_check/README.md). With the helpers concatenated slot by slot (199 ConvFuser input
        # channels against 34 for the ego alone) the probe then fitted the training towns (LoS 0.95 against 0.65 on
        # validation after 200 steps), so the helpers are max-pooled into one slot and aligned for 400 steps
        # (validation probe 0.96 / 0.89 / 0.90 against majorities 0.51 / 0.66 / 0.79; docs/experiments.md).
        # The LLM still did not read blockage on the validation towns (0.56 against the majority 0.79) until a
        # readout token handed it the asked task's probe verdict along one direction, with the probe's loss
        # weighted 5x so that verdict keeps its threshold over the LM stage: 0.95 / 0.91 / 0.82 on the whole
        # validation split at seed 0, 0.94 / 0.93 / 0.87 at seed 1 (results/archive/blockage_readout_variants/README.md)
        training=dict(_SMALL_TRAINING),
        connector=dict(_SMALL_CONNECTOR_RECIPE),
        encoder_config="recipes/configs/encoder_small.yaml",
        encoder={"num_train_epochs": 1, "frame_stride": 3},
        # the heads' convolutions in bfloat16 where the CPU has it: about half the time (bench_head_step.py)
        head={"compute_dtype": "bfloat16_if_native"},
        head_training={"max_epochs": 40, "patience": 6},
        max_new_tokens=8,  # the verdict is the answer's first word
        eval_batch_size=16,
        bootstrap_resamples=1000,
    ),
    "paper": ExperimentPreset(
        name="paper",
        simulate_preset="paper",
        backbone="smollm2",
        recipe_config="recipes/configs/smollm2.yaml",
        training={"num_train_epochs": 15, "per_device_train_batch_size": 16},
        encoder_config="recipes/configs/encoder_small.yaml",
        encoder={},
        head={"compute_dtype": "bfloat16_if_native"},
        head_training={"max_epochs": 60, "patience": 8},
        generation_systems=("*",),
        max_new_tokens=32,
        eval_batch_size=16,
        bootstrap_resamples=2000,
    ),
}

# `benchmark`: the `small` preset's backbone and connector recipe (alignment, joint probe loss, weighted verdict,
# readout token) with two changes measured on this data (results/benchmark/README.md). Stage 1 runs four times as
# long (1 600 steps, scored on 600 validation questions every 400 and the best connector kept): at 400 steps
# neither connector learned blockage at four seeds. The readout token starts at the frozen LLM's own "Yes" / "No"
# embeddings: from a random start the LLM passed the connector's helper-only blockage verdict on at one of two
# seeds (+0.7 and +6.2 points over the ego-only LLM), from the answers at both (+22.6 and +17.5, the ego-only LLM
# under the same start).
_BENCHMARK_TRAINING = {
    **_SMALL_TRAINING,
    "alignment_steps": 1600,
    "alignment_eval_steps": 400,
    "max_eval_samples": 600,
    "eval_steps": 80,
    "save_steps": 80,
}
_BENCHMARK_CONNECTOR_RECIPE = {**_SMALL_CONNECTOR_RECIPE, "readout_from_answers": True}
PRESETS["benchmark"] = PRESETS["small"].replace(
    name="benchmark",
    training=_BENCHMARK_TRAINING,
    connector=_BENCHMARK_CONNECTOR_RECIPE,
    simulate_preset="benchmark",
    simulate_overrides={},
    # +-144 m in 4 m cells: the RSU and the `beyond_range` blockers lie up to about 131 m from the ego
    encoder_config="recipes/configs/encoder_benchmark.yaml",
    encoder={},
    head_training={"max_epochs": 15, "patience": 4},
    # the heads' windows of every train / validation frame would not fit in 24 GB with the fused helpers
    head_frame_stride=4,
    helper_counts=(0, 1, 3, 5),
    generation_systems=(),  # likelihood only: free generation of 3 800 questions per system is hours here
    # every blockage question (the helper-only positives are the benchmark's point), a seeded draw of the two
    # frequent tasks: per-task figures stay unbiased, and a CPU evaluates a system in minutes
    test_questions={"los": 800, "availability": 800},
)

# `make demo` (examples/demo.py): the benchmark preset at a slice of its size, for the helper-only story in minutes
# on two cores. The same scene families, weathers, town, link budget and grid range;
# 30 episodes (17 train / 3 validation / 10 test), cameras of 64 x 64 instead of 128 x 128 (12.4 simulated
# frames/s against the full benchmark's 8.0 on one 2-core machine), 48 x 48 cells of 6 m instead of 72 x 72 of
# 4 m (the feature cache encodes 2x faster per frame, an LM step takes 1.08 s against 1.30 s;
# docs/performance.md), one encoder, heads on every frame, every test question, and one masked evaluation (no
# helpers) beside the full one. Too few test episodes to separate systems: `benchmark` does.
PRESETS["demo"] = PRESETS["benchmark"].replace(
    name="demo",
    # the `small` preset's recipe: the benchmark's longer stage 1 and readout_from_answers took 21.9-22.4 min here
    # and did not show a helper-only gain at this size either (docs/performance.md)
    training=dict(_SMALL_TRAINING),
    connector=dict(_SMALL_CONNECTOR_RECIPE),
    simulate_overrides={"num_episodes": 30, "cameras": {"width": 64, "height": 64}},
    encoder={"bev_height": 48, "bev_width": 48, "frame_stride": 2},
    modalities=("camera+lidar",),
    head_frame_stride=1,
    test_questions=None,
    helper_counts=(0,),
)


def get_preset(name: str) -> ExperimentPreset:
    if name not in PRESETS:
        raise ValueError(f"unknown experiment preset {name!r}: choose one of {sorted(PRESETS)}")
    return PRESETS[name]


def plan_runs(preset: ExperimentPreset) -> list[RunSpec]:
    """The connector runs of a preset, in the order they are trained."""
    full_eval = tuple(preset.helper_counts) if preset.fig3_mode == "eval_mask" else ()
    runs = [
        RunSpec("bev_injection", "camera+lidar", eval_helpers=full_eval, purpose="Table I, Table II, Fig. 3")
    ]
    for name, overrides in EGO_LLM_BASELINES.items():
        modality = overrides["modality"]
        if modality not in preset.modalities:
            continue
        connector = {k: v for k, v in overrides.items() if k != "modality"}
        runs.append(
            RunSpec(
                name,
                modality,
                connector=connector,
                purpose="Table I" + (", Table II" if modality == "camera+lidar" else ""),
            )
        )
    # The paper's recipe: the LM loss alone, no alignment, probe or readout token, no weight on the verdict, for
    # twice the preset's LM steps (about the wall time of the alignment and LM stages of the other runs)
    lm_steps = preset.training.get("max_steps")
    runs.append(
        RunSpec(
            "lm_loss_only",
            "camera+lidar",
            connector={"use_readout_token": False, "readout_asked_task": False, "readout_from_answers": False},
            training={
                "alignment_steps": 0,
                "probe_loss_weight": 0.0,
                "verdict_loss_weight": 1.0,
                **({"max_steps": 2 * lm_steps} if lm_steps else {}),
            },
            purpose="Table I (the paper's recipe)",
        )
    )
    ablations = {
        "no_temporal_fusion": {"use_temporal_fusion": False},
        "no_qformer": {"use_qformer": False},
        "no_warp": {"use_multi_agent_warp": False},
    }
    runs += [RunSpec(name, "camera+lidar", connector=c, purpose="Table II") for name, c in ablations.items()]
    noon = {"train_weathers": ["noon"], "eval_weathers": ["noon"]}
    runs.append(RunSpec("fig4_bev_injection", "camera+lidar", data=noon, purpose="Fig. 4"))
    runs.append(
        RunSpec(
            "fig4_ego_llm_img_lidar",
            "camera+lidar",
            connector={"use_helpers": False},
            data=noon,
            purpose="Fig. 4",
        )
    )
    if preset.fig3_mode == "train_per_count":
        runs += [
            RunSpec(
                f"{TRAINED_HELPERS_PREFIX}{k}", "camera+lidar", data={"num_helpers": k}, purpose="Fig. 3 (trained per count)"
            )
            for k in preset.helper_counts
        ]
    return runs
