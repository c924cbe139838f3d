"""Offline work on the model: training, checkpoints and evaluation."""
