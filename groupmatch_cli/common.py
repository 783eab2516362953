"""What every command shares: logging set-up and the error convention.

Every GroupmatchError becomes one line on stderr and its exit code (2 for bad input); no traceback.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import signal
import sys
import threading

import click

from groupmatch.errors import GroupmatchError, Terminated
from groupmatch.io import WRITE_ERRNOS, os_errno, write_error

logger = logging.getLogger("groupmatch")


class _Formatter(logging.Formatter):
    """``groupmatch: ...``, and ``groupmatch: warning: ...`` (or ``error:``) above INFO."""

    def format(self, record: logging.LogRecord) -> str:
        level = "error: " if record.levelno >= logging.ERROR else "warning: "
        prefix = level if record.levelno >= logging.WARNING else ""
        return f"groupmatch: {prefix}{super().format(record)}"


def setup_logging(verbose: bool = False, quiet: bool = False) -> None:
    """Messages to stderr as ``groupmatch: ...`` (warnings ``groupmatch: warning: ...``); --quiet
    keeps warnings and errors only."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_Formatter("%(message)s"))
    handler.setLevel(logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO)
    logger.handlers[:] = [
        h
        for h in logger.handlers
        if not isinstance(h, logging.StreamHandler) or isinstance(h, logging.FileHandler)
    ] + [handler]
    logger.setLevel(logging.DEBUG)
    logger.propagate = False


def config_value(dotted: str):
    """The default of a key of :class:`~groupmatch.config.Config`, e.g. ``features.type``."""
    from groupmatch.config import Config

    value = Config()
    for part in dotted.split("."):
        value = getattr(value, part)
    return value


def config_default(dotted: str) -> str:
    """``[default: VALUE]`` of a Config key, for the help of a flag that defaults to None so that
    a preset (``--config``) can set it: only a flag given overrides the preset, and the help still
    shows the value a run takes without either."""
    return f"[default: {config_value(dotted)}]"


def max_keypoints_default() -> str:
    """``[default: DISK 2048, SIFT 8192]``: the extractor's own, as ``features.max_keypoints``
    None means."""
    from groupmatch.config import DEFAULT_MAX_KEYPOINTS

    each = ", ".join(f"{kind.upper()} {n}" for kind, n in DEFAULT_MAX_KEYPOINTS.items())
    return f"[default: {each}]"


def _raise_terminated(signum, frame):
    raise Terminated()


@contextlib.contextmanager
def sigterm_as_interrupt():
    """SIGTERM raises :class:`Terminated` (a KeyboardInterrupt) for the duration.

    pycolmap is loaded first: its glog installs a SIGTERM handler that dumps a stack trace, which
    this one replaces. An interrupt that lands where Python cannot raise it (a weakref callback,
    a ``__del__``: "Exception ignored in ...") is not lost: it is raised again 10 ms later."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    # numpy before pycolmap: loaded first, pycolmap makes OpenCV's PNG writer crash (free())
    import numpy  # noqa: F401
    import pycolmap  # noqa: F401

    swallowed: list[KeyboardInterrupt] = []
    previous_hook = sys.unraisablehook

    def raise_again(signum, frame):
        if swallowed:
            raise swallowed.pop()

    def rearm(unraisable):
        if isinstance(unraisable.exc_value, KeyboardInterrupt):
            swallowed.append(unraisable.exc_value)
            signal.setitimer(signal.ITIMER_REAL, 0.01)
        else:
            previous_hook(unraisable)

    previous = {
        signal.SIGTERM: signal.signal(signal.SIGTERM, _raise_terminated),
        signal.SIGALRM: signal.signal(signal.SIGALRM, raise_again),
    }
    sys.unraisablehook = rearm
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        sys.unraisablehook = previous_hook
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def friendly_errors(func):
    """Turn the library's errors into one-line messages and exit codes; Ctrl-C and SIGTERM stop
    cleanly (130 and 143) and leave a run that resumes."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        setup_logging()
        try:
            with sigterm_as_interrupt():
                return func(*args, **kwargs)
        except GroupmatchError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(exc.exit_code)
        except OSError as exc:  # a full disk where no writer of the library caught it
            if os_errno(exc) not in WRITE_ERRNOS:
                raise
            click.echo(f"error: {write_error(exc.filename or 'a file', exc)}", err=True)
            sys.exit(1)
        except KeyboardInterrupt as exc:
            stopped = "terminated" if isinstance(exc, Terminated) else "interrupted"
            click.echo(f"{stopped}: rerun the same command to resume", err=True)
            sys.exit(128 + (signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT))

    return wrapper
