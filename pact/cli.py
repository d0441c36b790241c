"""Root of the `pact` CLI.

Each owning package exposes ``register(app: typer.Typer)`` in its ``cli`` module and adds its
own subcommands there. Those modules import heavy libraries (torch, onnxruntime, zenoh) inside
the command functions, so ``pact --help`` stays fast.
"""

import importlib

import typer

# The packages that own subcommands, in the order `pact --help` lists them.
COMMAND_OWNERS = ("sim", "model", "export", "server", "clients", "pact.reproduce")

app = typer.Typer(
    name="pact",
    help="PACT: simulate and record robot data, train, export to ONNX, and serve a shared backbone over Zenoh.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_show_locals=False,
)


@app.callback()
def root() -> None:
    """PACT: simulate and record robot data, train, export to ONNX, and serve a shared backbone over Zenoh."""


@app.command()
def info() -> None:
    """Print the versions of the stack this install runs on (for bug reports)."""
    from importlib.metadata import PackageNotFoundError, version

    for dist in ("pact-serving", "torch", "onnxruntime", "onnx", "eclipse-zenoh", "fastapi", "numpy"):
        try:
            print(f"{dist:14s} {version(dist)}")
        except PackageNotFoundError:
            print(f"{dist:14s} not installed")


for owner in COMMAND_OWNERS:
    importlib.import_module(f"{owner}.cli").register(app)


def main() -> None:
    app()
