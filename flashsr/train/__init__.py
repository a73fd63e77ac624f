"""Training: typed configs, the loop (alone or under torchrun), schedules, checkpoints of the training state (weights: ``flashsr.models.load_model``)."""
