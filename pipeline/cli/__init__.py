"""The `cathtrack` command line. Each command is a thin wrapper around a library function.

Exit codes, the same for every command: 0 done; 2 bad input (a missing or unreadable file, bad
data, a bad option), with one line ``error: <message>`` on stderr; 1 the command ran but its
result failed (a run that tracked no frame, a batch with a failed recording, a rig check over
its thresholds). One module per group of commands; :mod:`pipeline.cli.app` holds the app and
its error handling.
"""

# isort: off
# the commands register on import, in this order in `cathtrack --help`
from pipeline.cli.app import app
from pipeline.cli import run, data, live, calibrate, validate  # noqa: F401
# isort: on


def main() -> None:  # pragma: no cover
    app()


__all__ = ["app", "main"]
