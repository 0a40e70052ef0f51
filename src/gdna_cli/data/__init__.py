"""Training data: the dataset folder contract, synthetic scans, and scan preparation."""
