# Two CPU processes (gloo): the multi-process code path on a laptop, as the tests run it.
#   accelerate launch --config_file recipes/accelerate/cpu_ddp.yaml recipes/train.py \
#       --config recipes/configs/tiny.yaml --use_cpu true ...
# accelerate's MULTI_CPU type starts one process per machine unless MPI is set up, so this uses the
# torchrun-based MULTI_GPU launcher; the recipe's `use_cpu: true` then makes the processes join a gloo group
# on the CPU. (`torchrun --nproc_per_node 2 recipes/train.py ...` is equivalent.)
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 1
num_processes: 2
machine_rank: 0
mixed_precision: 'no'
use_cpu: false
rdzv_backend: static
same_network: true
main_training_function: main
