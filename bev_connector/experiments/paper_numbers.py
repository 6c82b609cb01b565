"""The seed paper's reported figures (percent), printed beside ours in the experiment report.

Source: "Vehicle-to-Infrastructure Collaborative Spatial Perception via Multimodal Large Language Models",
Table I, Table II, Fig. 4 and its text (docs/design.md, "The paper's numbers"). The paper gives Fig. 3 (accuracy
against the number of helpers) only as a plot, with no numbers in the text, so there is nothing to print beside
ours for it.
Their data came from CARLA + MATLAB ray tracing on Town10 and their LLM was Llama-3.2-11B-Vision; ours come from
our own simulator, so only the comparisons carry over, not the values.
"""

from __future__ import annotations

# System names of the experiment runner, in Table I's column order.
TABLE1_SYSTEMS = (
    "ego_llm_img_lidar",
    "ego_llm_lidar",
    "ego_llm_image",
    "lstm",
    "gru",
    "transformer",
    "bev_injection",
)
SYSTEM_TITLES = {
    "ego_llm_img_lidar": "ego LLM Img+LiDAR",
    "ego_llm_lidar": "ego LLM LiDAR",
    "ego_llm_image": "ego LLM Image",
    "lstm": "LSTM",
    "gru": "GRU",
    "transformer": "Transformer",
    "bev_injection": "BEV injection",
    "no_temporal_fusion": "w/o temporal fusion",
    "no_qformer": "w/o Q-Former",
    "no_warp": "w/o multi-agent warp",
    "majority": "majority class",
}

# Table I: {system: {task: {metric: percent}}}; "overall" holds the macro-average accuracy.
TABLE1: dict[str, dict[str, dict[str, float]]] = {
    "ego_llm_img_lidar": {
        "los": {"accuracy": 67.2, "macro_f1": 65.5},
        "availability": {"accuracy": 78.3, "f1": 76.2},
        "blockage": {"accuracy": 74.5, "precision": 75.0, "recall": 72.5},
        "overall": {"macro_accuracy": 73.3},
    },
    "ego_llm_lidar": {
        "los": {"accuracy": 61.0, "macro_f1": 59.2},
        "availability": {"accuracy": 72.1, "f1": 69.5},
        "blockage": {"accuracy": 68.8, "precision": 73.2, "recall": 71.3},
        "overall": {"macro_accuracy": 67.3},
    },
    "ego_llm_image": {
        "los": {"accuracy": 54.5, "macro_f1": 52.3},
        "availability": {"accuracy": 65.8, "f1": 62.7},
        "blockage": {"accuracy": 62.0, "precision": 66.4, "recall": 64.8},
        "overall": {"macro_accuracy": 60.8},
    },
    "lstm": {
        "los": {"accuracy": 72.1, "macro_f1": 70.3},
        "availability": {"accuracy": 79.5, "f1": 77.8},
        "blockage": {"accuracy": 76.2, "precision": 77.1, "recall": 74.8},
        "overall": {"macro_accuracy": 76.0},
    },
    "gru": {
        "los": {"accuracy": 71.8, "macro_f1": 70.0},
        "availability": {"accuracy": 79.1, "f1": 77.4},
        "blockage": {"accuracy": 75.8, "precision": 76.7, "recall": 74.3},
        "overall": {"macro_accuracy": 75.6},
    },
    "transformer": {
        "los": {"accuracy": 74.2, "macro_f1": 72.1},
        "availability": {"accuracy": 81.2, "f1": 79.5},
        "blockage": {"accuracy": 77.5, "precision": 78.9, "recall": 76.2},
        "overall": {"macro_accuracy": 77.6},
    },
    "bev_injection": {
        "los": {"accuracy": 83.1, "macro_f1": 81.3},
        "availability": {"accuracy": 90.1, "f1": 88.9},
        "blockage": {"accuracy": 88.5, "precision": 92.4, "recall": 89.2},
        "overall": {"macro_accuracy": 87.2},
    },
}

# Table II columns: LoS accuracy, availability F1, blockage accuracy, macro-average accuracy.
TABLE2_COLUMNS = (
    ("los", "accuracy"),
    ("availability", "f1"),
    ("blockage", "accuracy"),
    ("overall", "macro_accuracy"),
)
TABLE2_SYSTEMS = ("ego_llm_img_lidar", "no_temporal_fusion", "no_qformer", "no_warp", "bev_injection")
TABLE2: dict[str, tuple[float, float, float, float]] = {
    "ego_llm_img_lidar": (67.2, 76.2, 74.5, 73.3),
    "no_temporal_fusion": (78.0, 86.0, 83.0, 82.3),
    "no_qformer": (80.0, 87.0, 85.0, 84.0),
    "no_warp": (76.0, 84.0, 82.0, 80.7),
    "bev_injection": (83.1, 88.9, 88.5, 87.2),
}

# Fig. 4: macro-average accuracy, trained on noon (day) only, tested zero-shot on rain and night (the values the
# paper's text gives; its day bars are not stated in numbers, so none are printed for noon).
FIG4: dict[str, dict[str, float]] = {
    "bev_injection": {"rain": 80.0, "night": 77.7},
    "ego_llm_img_lidar": {"rain": 50.0, "night": 45.0},
}
