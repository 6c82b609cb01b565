# Pre-train the frozen BEV encoder on the `benchmark` preset (240 episodes x 50 frames x 6 agents) on a CPU.
#   python recipes/pretrain_encoder.py --config recipes/configs/encoder_benchmark.yaml --dataset_dir DIR
# The benchmark puts the ego up to about 130 m from the RSU, and the `beyond_range` blockers near the RSU, so the
# grid spans +-144 m; 72 x 72 cells of 4 m keep the encoder, the cache (about 24 GB in float16) and every
# connector forward near the 64 x 64 default's cost. One epoch over every 5th frame (10 Hz neighbours are
# near-duplicates); IoU on every 5th validation frame.
modality: camera+lidar
bev_range_m: 144.0
bev_height: 72
bev_width: 72
train_splits: [train]
eval_splits: [validation]
frame_stride: 5
eval_frame_stride: 5
output_dir: runs/encoder_benchmark
num_train_epochs: 1
per_device_train_batch_size: 16
learning_rate: 2.0e-3
weight_decay: 1.0e-4
warmup_steps: 0.05  # a float < 1 is a share of the steps
lr_scheduler_type: cosine
logging_steps: 10
seed: 0
