"""Output: files (VTU, CSV, checkpoints), frames, progress."""
