# DeepSpeed ZeRO stage 2 on the GPUs of one machine (needs `pip install deepspeed`, not a dependency of the
# package). ZeRO-2 partitions gradients and optimizer state; the Trainer hands DeepSpeed an optimizer over the
# parameters that require grad (the connector's), so the frozen backbone gets no optimizer state. Checkpoints
# are written with save_checkpoint(exclude_frozen_parameters=True), so they hold no backbone weights.
# Not exercised by the CPU test-suite (DeepSpeed is not installed there); resuming from a checkpoint goes through
# transformers' DeepSpeed loader, which loads module weights strictly and may refuse the excluded frozen ones.
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
num_machines: 1
num_processes: 8
machine_rank: 0
mixed_precision: bf16
deepspeed_config:
  zero_stage: 2
  offload_optimizer_device: none
  offload_param_device: none
  gradient_accumulation_steps: 1
  gradient_clipping: 1.0
  zero3_init_flag: false
