"""Errors the user can act on: the CLI prints them as one line and exits with their code."""

from __future__ import annotations


class GroupmatchError(Exception):
    """A problem with the user's input or environment, with a message that says what to do.

    ``exit_code`` 2 is bad input (usage, files, values); 1 is a failure while running.
    """

    exit_code = 2

    def __init__(self, message: str, exit_code: int | None = None):
        super().__init__(message)
        if exit_code is not None:
            self.exit_code = exit_code


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C's KeyboardInterrupt so that every stage cleans up the same way
    (temporaries removed, finished work committed) and the run resumes."""
