"""What a run reports: metrics.csv and timing.csv (logs, records), run names, TensorBoard
events and trackers (W&B, callbacks)."""
