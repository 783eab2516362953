"""Where the heavy loops of the stages run: in this process (the default) or as Ray tasks.

A stage hands its loop to :meth:`map` as ``fn(state, item)`` over ``items``, where ``state`` is
built once by ``setup()`` (a model, a feature extractor, the features a check needs) in each
process that runs items. Results come back in the order of ``items``, and the stage writes
them to its files itself, so the files are the same whatever runs the loop. Items are produced
lazily: at most ``max_in_flight`` are out at once, which bounds the memory of the driver.

With Ray, every node needs the same environment as the driver (``pip install groupmatch[ray]``
there, or a Ray ``runtime_env``); items carry their data (image bytes, features), so no shared
file system is needed. ``fn`` and ``setup`` must be picklable: module-level functions and
``functools.partial`` of them.
"""

from __future__ import annotations

import logging
import uuid
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from .errors import GroupmatchError
from .text import plural

logger = logging.getLogger("groupmatch")

EXECUTORS = ("local", "ray")


def identity(value):
    """``setup`` for a state that is already built: ``partial(identity, state)``."""
    return value


class _Executor:
    """A context manager that closes the executor on exit."""

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class LocalExecutor(_Executor):
    """Runs every item in this process, one after the other."""

    name = "local"

    def map(self, fn: Callable, items: Iterable, setup: Callable[[], Any]) -> Iterator:
        state, built = None, False
        for item in items:
            if not built:
                state, built = setup(), True
            yield fn(state, item)


# Per worker process: the state of the map call it last served (Ray reuses worker processes).
_worker_state: dict[str, Any] = {}


def _run_on_worker(key: str, setup_box: list, fn: Callable, item):
    if key not in _worker_state:
        import ray

        _worker_state.clear()  # one map call at a time per worker: free the previous state
        _worker_state[key] = ray.get(setup_box[0])()
    return fn(_worker_state[key], item)


class RayExecutor(_Executor):
    """Runs items as Ray tasks (one CPU each) on a running cluster (``address``, e.g.
    ``ray://head:10001`` or ``auto``) or on a local instance started for the duration."""

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None):
        try:
            import ray
        except ImportError:
            raise GroupmatchError(
                "--executor ray needs Ray, which is not installed: pip install 'groupmatch[ray]'"
            ) from None
        self.ray = ray
        self.owns_instance = not ray.is_initialized()
        if self.owns_instance:
            try:
                ray.init(
                    address=address,
                    num_cpus=None if address else num_cpus,
                    include_dashboard=False,
                    logging_level=logging.WARNING,
                    log_to_driver=False,
                )
            except (ConnectionError, RuntimeError, ValueError) as exc:
                first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else repr(exc)
                raise GroupmatchError(
                    f"cannot start or reach Ray at {address or 'a new local instance'}: "
                    f"{first_line}; check --ray-address"
                ) from None
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.max_in_flight = 2 * max(cpus, 1)
        self._task = ray.remote(num_cpus=1)(_run_on_worker)
        logger.info("ray: %s", plural(cpus, "CPU"))

    def map(self, fn: Callable, items: Iterable, setup: Callable[[], Any]) -> Iterator:
        key = uuid.uuid4().hex
        setup_box = [self.ray.put(setup)]  # in a list, so that tasks resolve it once each
        pending: deque = deque()
        for item in items:
            pending.append(self._task.remote(key, setup_box, fn, item))
            if len(pending) >= self.max_in_flight:
                yield self._get(pending.popleft())
        while pending:
            yield self._get(pending.popleft())

    def _get(self, ref):
        try:
            return self.ray.get(ref)
        except self.ray.exceptions.RayTaskError as exc:
            cause = getattr(exc, "cause", None)
            if isinstance(cause, GroupmatchError):  # the user's error, not the worker's trace
                raise GroupmatchError(str(cause), cause.exit_code) from None
            raise

    def close(self) -> None:
        if self.owns_instance and self.ray.is_initialized():
            self.ray.shutdown()


def make_executor(kind: str = "local", address: str | None = None, num_cpus: int | None = None):
    """The executor named by ``kind`` (``local`` or ``ray``)."""
    if kind == "local":
        return LocalExecutor()
    if kind == "ray":
        return RayExecutor(address, num_cpus)
    raise GroupmatchError(f"unknown executor {kind!r}: use one of {', '.join(EXECUTORS)}")
