# Data-parallel training on the GPUs of one machine (DDP). The frozen backbone is replicated on every GPU
# (Llama-3.2-11B-Vision in bf16: ~21 GB each); gradients and optimizer state exist for the connector only,
# because the Trainer builds its optimizer from the parameters that require grad.
# Keep the global batch at 16: --per_device_train_batch_size $((16 / num_processes)).
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 1
num_processes: 8
machine_rank: 0
gpu_ids: all
mixed_precision: 'no'
rdzv_backend: static
same_network: true
main_training_function: main
