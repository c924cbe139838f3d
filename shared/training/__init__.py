"""Offline work on the model: training, fitting the heads after the network, evaluation,
weight averaging and the recipe. The runtime never imports this package: it loads checkpoints
through shared/checkpoint.py and runs them through shared/pipeline/."""
