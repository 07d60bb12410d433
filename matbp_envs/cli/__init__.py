"""The ``matbp`` command line."""

from matbp_envs.cli.main import main

__all__ = ["main"]
