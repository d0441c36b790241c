"""PACT in PyTorch: the config dataclasses and presets, the tokenizers (PointNet, ResNet-18,
action MLP/embedding), the causal transformer trunk, the heads (policy, odometry, mapping),
and pretraining, finetuning and evaluation.

May import: torch, numpy, and sim (to read datasets and drive closed-loop evaluation).
Never imports export, server or clients.
"""
