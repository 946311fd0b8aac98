"""A training run: one step, the loop, checkpoints and the run record."""
