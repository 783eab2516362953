"""What every command shares: logging set-up and the error convention.

Every GroupmatchError becomes one line on stderr and its exit code (2 for bad input); no traceback.
"""

from __future__ import annotations

import functools
import logging
import sys

import click

from groupmatch.errors import GroupmatchError

logger = logging.getLogger("groupmatch")


def setup_logging(verbose: bool = False, quiet: bool = False) -> None:
    """Messages to stderr as ``groupmatch: ...``; --quiet keeps warnings and errors only."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("groupmatch: %(message)s"))
    handler.setLevel(logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO)
    logger.handlers[:] = [
        h
        for h in logger.handlers
        if not isinstance(h, logging.StreamHandler) or isinstance(h, logging.FileHandler)
    ] + [handler]
    logger.setLevel(logging.DEBUG)
    logger.propagate = False


def friendly_errors(func):
    """Turn the library's errors into one-line messages and exit codes."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        setup_logging()
        try:
            return func(*args, **kwargs)
        except GroupmatchError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(exc.exit_code)
        except KeyboardInterrupt:
            click.echo("interrupted: rerun the same command to resume", err=True)
            sys.exit(130)

    return wrapper
