# Slurm through hydra-submitit-launcher: one job per sweep point, e.g.
#   python -m pipeline.gt -m hydra/launcher=slurm experiment=paper \
#     scenes.num_shards=50 'scenes.shard=range(0,50)'
# Adjust partition/account to your cluster (or override on the command line).
defaults:
  - submitit_slurm

timeout_min: 240
cpus_per_task: 8
gpus_per_node: 1
tasks_per_node: 1
mem_gb: 64
nodes: 1
partition: null
account: null
array_parallelism: 64
