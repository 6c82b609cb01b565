# Pre-train the frozen BEV encoder on the `small` preset (8 episodes x 60 frames x 6 agents) on a CPU.
#   python recipes/pretrain_encoder.py --config recipes/configs/encoder_small.yaml --dataset_dir DIR
# The encoder is the default BevEncoderConfig (C = 32 on the 64 x 64, 2 m grid). Brief on purpose (about 90
# steps, every 3rd frame: 10 Hz neighbours are near-duplicates); evaluation on every 2nd held-out frame.
modality: camera+lidar
train_splits: [train]
eval_splits: [validation, test]
frame_stride: 3
eval_frame_stride: 2
output_dir: runs/encoder_small
num_train_epochs: 2
per_device_train_batch_size: 16
learning_rate: 2.0e-3
weight_decay: 1.0e-4
warmup_steps: 0.05  # a float < 1 is a share of the steps
lr_scheduler_type: cosine
logging_steps: 10
seed: 0
