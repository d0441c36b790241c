"""`pact train pretrain|finetune|joint|dagger|bench|curves` and `pact eval|compare|probe`: the
model package's subcommands (`train`: model/cli/train.py, its options model/cli/options.py;
the others: model/cli/evaluate.py).

Torch and the training stack are imported inside the commands so `pact --help` stays fast.
"""

from __future__ import annotations

import typer

from model.cli import evaluate, train


def register(app: typer.Typer) -> None:
    """Add `pact train …`, `pact compare`, `pact eval` and `pact probe` to the root app."""
    train.register(app)
    evaluate.register(app)
