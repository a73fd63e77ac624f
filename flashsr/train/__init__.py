"""Training: typed configs, the loop (alone or under torchrun), schedules, checkpoints (``checkpoint.load_model``)."""
