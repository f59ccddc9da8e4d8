"""The ``fleet`` command line: typer apps only, which wire options to the launch and process
packages. Nothing in the project imports this package; ``python -m fleet.cli`` runs it."""

from fleet.cli.app import app, main

__all__ = ["app", "main"]
