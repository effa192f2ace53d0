"""Training: the loss, optimizer, pure train step, devices, checkpoints and the loop."""
