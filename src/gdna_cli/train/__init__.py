"""Training: the loop with checkpoints, resume and DDP, stage one's losses and warm-ups, weight averaging, plots."""
