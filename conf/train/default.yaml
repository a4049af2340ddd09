# Stage `train`: Adam on the mu-law tone-mapped radiance loss (paper Sec. 4.3).
name: null              # model folder under <out>/models/; null = <arch>_k<K> (e.g. dpm_k50)
lr: 1.0e-4
batch_size: 2000        # shading points per step, global (split over DDP ranks)
epochs: 100             # paper: 6000 (on 500 scenes x 512^2 points)
max_steps: null         # stop earlier after this many steps (null = run all epochs)
loss: l1                # l1 | l2 on mu-law tone-mapped radiance
mu: 5000.0
grad_clip: null         # max gradient norm (null = off)
amp: auto               # bfloat16 autocast of the network: auto = on CUDA only
compile: false          # torch.compile the network: true | false | auto (CUDA only)
on_bad_batch: error     # NaN/inf in a batch: error (stop, naming the batch) | skip (count it)
checkpoint_every: 1000  # steps between checkpoints (also one at every epoch end)
log_every: 50           # steps per CSV row (mean train loss over them)
num_workers: 0          # DataLoader worker processes per rank
progress: true          # tqdm bar on a terminal
