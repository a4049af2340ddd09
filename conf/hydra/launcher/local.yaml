# Fan a sweep out as local subprocesses through submitit (same interface as Slurm,
# so a sweep can be tried on one machine before it goes to the cluster).
defaults:
  - submitit_local

timeout_min: 120
cpus_per_task: 1
gpus_per_node: 0
tasks_per_node: 1
nodes: 1
