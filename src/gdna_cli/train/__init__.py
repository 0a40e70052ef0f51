"""Training (no heavy imports here): loop (the loop), coarse (stage one's losses, warm-ups, schedule),
checkpoints, ddp, averaging, plots.
"""
