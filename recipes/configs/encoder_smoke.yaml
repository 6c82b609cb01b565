# A narrow encoder trained for a few steps on the `smoke` preset: checks the pipeline in about a minute.
#   python recipes/pretrain_encoder.py --config recipes/configs/encoder_smoke.yaml --dataset_dir DIR
# smoke has only train episodes: it is evaluated on its training split (the numbers prove nothing).
modality: camera+lidar
bev_channels: 32
camera_backbone_channels: [8, 16, 16]
camera_channels: 16
num_depth_bins: 16
lidar_point_channels: 16
lidar_channels: 16
bev_backbone_layers: 1
head_channels: 16
train_splits: [train]
eval_splits: [train]
frame_stride: 2
eval_frame_stride: 4
output_dir: runs/encoder_smoke
max_steps: 20
per_device_train_batch_size: 8
learning_rate: 3.0e-3
logging_steps: 5
seed: 0
