"""The `flexflip` process: stop signals are handled from its first line, before the heavy imports.

This module imports nothing heavy (stop_control.py neither): it runs before typer, numpy or the
command modules load, and what a signal does from then on is stop_control.ProcessSignals'.
"""

from __future__ import annotations

import sys

from flexflip_cli.stop_control import ProcessSignals, exit_now, run_command


def main() -> None:
    """The console script and `python -m flexflip_cli`."""
    signals = ProcessSignals.installed()

    def command() -> int:
        from flexflip_cli.cli import run_cli

        return run_cli(sys.argv[1:])

    exit_now(run_command(command, signals), signals)
