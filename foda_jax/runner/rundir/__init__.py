"""A run directory's files: checkpoints (and their integrity seal, leaves, repair), the writer
lock, atomic writes, machine failures, run_info.json, the policy exports, and a suite task
folder's identity and ownership."""
