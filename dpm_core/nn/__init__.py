"""Learning side of DPM: the network input (``features``), the training-shard stream (``data``);
the models and checkpoints follow (issue 15). Torch throughout, CPU and CUDA."""
