# One GPU (or the CPU): accelerate launch --config_file recipes/accelerate/single_device.yaml recipes/train.py ...
compute_environment: LOCAL_MACHINE
distributed_type: 'NO'
num_machines: 1
num_processes: 1
machine_rank: 0
mixed_precision: 'no'  # the recipe's YAML sets bf16 through TrainingArguments
use_cpu: false
