"""The estimator worker: per-vessel twins behind Zenoh (DESIGN 1, 2)."""
