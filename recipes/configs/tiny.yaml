# Tiny random LLM + small connector on a simulated dataset: exercises the whole recipe in seconds on a CPU.
#   python recipes/train.py --config recipes/configs/tiny.yaml --dataset_dir DIR
# A random tiny LLM cannot learn the tasks; this config checks plumbing (saving, resuming, multi-process).

# model
backbone: tiny:llama
backbone_dtype: float32
backbone_seed: 0

# data (dataset_dir: a `bev-connector simulate` output with a `bev-connector encode` cache)
train_split: train
eval_split: validation

# connector (BEV channels / grid / range / modality come from the feature cache)
use_link_geometry: true   # the ego -> RSU segment drawn on the ego grid (the RSU knows where it stands)
num_frames: 2
temporal_num_heads: 1
aggregator_channels: 8
num_query_tokens: 4
ego_token_grid: 2
qformer_hidden_size: 32
qformer_num_hidden_layers: 1
qformer_num_attention_heads: 2
qformer_intermediate_size: 64
max_instruction_tokens: 96

# training (the paper's optimizer and schedule are the recipe's defaults; only the scale is cut)
output_dir: runs/tiny
use_cpu: true
seed: 0
learning_rate: 1.0e-3
max_steps: 6
per_device_train_batch_size: 4
per_device_eval_batch_size: 8
eval_strategy: steps
eval_steps: 3
save_strategy: steps
save_steps: 3
logging_steps: 1
save_total_limit: 2
dataloader_num_workers: 0
disable_tqdm: true
