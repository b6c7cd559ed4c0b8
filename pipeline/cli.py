"""`lada <stage>`: the entry points that DVC and Prefect both call.

Stage modules live in ``pipeline/stages/``; each exposes ``COMMANDS``. They are discovered here so
that adding a stage never means editing this file.
"""

from __future__ import annotations

import importlib
import pkgutil
import sys

import typer

import pipeline.stages as _stages

class _App(typer.Typer):
    """The ``lada`` command: a checkpoint that does not load is one line on stderr and exit 2
    (``lada.train.checkpoint.CheckpointError`` names the file), not a traceback."""

    def __call__(self, *args, **kwargs):
        from lada.train.checkpoint import CheckpointError
        try:
            return super().__call__(*args, **kwargs)
        except CheckpointError as e:
            print(f"lada: {e}", file=sys.stderr)
            sys.exit(2)


app = _App(
    name="lada",
    help="LaDA pipeline stages. Each reads params.yaml and writes the outputs declared in dvc.yaml.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _register() -> None:
    for info in sorted(pkgutil.iter_modules(_stages.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"pipeline.stages.{info.name}")
        for name, fn in getattr(module, "COMMANDS", {}).items():
            app.command(name)(fn)


_register()

if __name__ == "__main__":
    app()
