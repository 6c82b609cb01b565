# Two CPU processes (gloo): the multi-process code path on a laptop, as the tests run it.
#   accelerate launch --config_file recipes/accelerate/cpu_ddp.yaml recipes/train.py --config recipes/configs/tiny.yaml ...
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_CPU
num_machines: 1
num_processes: 2
machine_rank: 0
mixed_precision: 'no'
use_cpu: true
main_training_function: main
