# FSDP (PyTorch FSDP2) on the GPUs of one machine: shards the frozen backbone's weights across GPUs when one
# copy per GPU does not fit. The connector sits in the root unit; only its parameters require grad, so only
# they get gradients and optimizer state. Checkpoints: the recipe saves the connector from the gathered
# FULL_STATE_DICT and loads it back with torch.distributed.checkpoint's set_model_state_dict.
# GPUs only. Tried on the CPU (2 processes, gloo, tiny recipe): accelerate 1.16 makes CPU processes MULTI_CPU
# and drops the FSDP settings silently (its state enables FSDP only for GPU/NPU/XPU-like devices), so the run
# trained as DDP; torch's fully_shard itself runs on CPU/gloo, but not through accelerate. The recipe
# refuses that launch with a ValueError (tests/test_train_fsdp.py); on a CPU use cpu_ddp.yaml. The FSDP path
# (sharding, FULL_STATE_DICT saving, resuming) is therefore not exercised by the CPU test-suite.
# Prefer multi_gpu_ddp.yaml when the backbone fits on one GPU.
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
num_machines: 1
num_processes: 8
machine_rank: 0
mixed_precision: 'no'
fsdp_config:
  fsdp_version: 2
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP
  # Llama-3.2-Vision's blocks; for other backbones name their decoder layer class(es).
  fsdp_transformer_layer_cls_to_wrap: MllamaSelfAttentionDecoderLayer,MllamaCrossAttentionDecoderLayer,MllamaVisionEncoderLayer
  fsdp_state_dict_type: FULL_STATE_DICT
  fsdp_offload_params: false
  fsdp_reshard_after_forward: true
  fsdp_cpu_ram_efficient_loading: false
  fsdp_activation_checkpointing: false  # the recipe's activation_checkpointing flag checkpoints the backbone
