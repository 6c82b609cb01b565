# The paper's setup (docs/design.md) for GPUs: Llama-3.2-11B-Vision-Instruct frozen (language model and vision
# encoder), only the connector trained; AdamW, weight decay 0.05, cosine from 1e-4 with linear warm-up over the
# first 5 % of steps, batch 16, 15 epochs, bf16 and activation checkpointing of the frozen backbone.
#   accelerate launch --config_file recipes/accelerate/single_device.yaml recipes/train.py \
#       --config recipes/configs/llama32-11b-vision.yaml --dataset_dir DIR
# With N GPUs (multi_gpu_ddp.yaml / fsdp.yaml / deepspeed_zero2.yaml) keep the global batch at 16:
#   --per_device_train_batch_size $((16 / N))
# The checkpoint is gated on the Hub: accept its licence and `huggingface-cli login` first.

# model
backbone: meta-llama/Llama-3.2-11B-Vision-Instruct
backbone_dtype: bfloat16
attn_implementation: sdpa

# data
train_split: train
eval_split: validation
test_split: test

# connector: the package defaults (Q-Former 256 wide, 2 layers, 16 queries, 4x4 ego tokens, 3 frames);
# BEV channels / grid / range / modality come from the feature cache.
use_link_geometry: true   # the ego -> RSU segment drawn on the ego grid (the RSU knows where it stands)

# training
output_dir: runs/llama32-11b-vision
seed: 0
bf16: true
activation_checkpointing: true
optim: adamw_torch
learning_rate: 1.0e-4
weight_decay: 0.05
lr_scheduler_type: cosine
warmup_steps: 0.05
num_train_epochs: 15
per_device_train_batch_size: 16
per_device_eval_batch_size: 16
gradient_accumulation_steps: 1
eval_strategy: epoch
save_strategy: epoch
load_best_model_at_end: true
metric_for_best_model: eval_loss
save_total_limit: 2
logging_steps: 10
dataloader_num_workers: 4
ddp_find_unused_parameters: false
