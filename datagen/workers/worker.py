"""A worker process of :class:`datagen.workers.pool.WorkerPool`: ``main([PARENT, FD, TARGET, LEVEL])``.

Its first act, before the heavy import of ``TARGET``, is to tie its life to the parent's (``PARENT``,
a pid): a build killed while its workers start up must not leave them running and writing. Then it
imports ``TARGET`` (``module:function``) and runs the jobs the parent sends over the connection on
file descriptor ``FD``, one at a time, until the parent sends ``None`` or goes away. ``LEVEL`` is
the parent's logging level.

Messages to the parent: ``("progress", args)`` for each call of the job's ``report``, then
``("result", value)`` or ``("error", exception, traceback text)``.
"""

from __future__ import annotations

import importlib
import logging
import pickle
import signal
import traceback
from multiprocessing.connection import Connection

from datagen.workers.processes import die_with_parent


def portable(error: Exception) -> Exception:
    """``error`` if it survives pickling (``OSError``, ``BadInputError``), else a ``RuntimeError`` saying
    what it was."""
    try:
        pickle.loads(pickle.dumps(error))
    except Exception:
        return RuntimeError(f"{type(error).__name__}: {error}")
    return error


def serve(connection: Connection, task) -> None:
    """Run ``task(*job, report=...)`` for each job received, until ``None`` or the end of the connection."""
    while True:
        try:
            job = connection.recv()
        except EOFError:
            return
        if job is None:
            return
        try:
            result = task(*job, report=lambda *progress: connection.send(("progress", progress)))
        except Exception as e:
            connection.send(("error", portable(e), "".join(traceback.format_exception(e))))
        else:
            connection.send(("result", result))


def main(argv: list[str]) -> None:
    parent, fd, target, level = argv
    die_with_parent(int(parent))
    # Ctrl-C, and a SIGTERM sent to the process group, reach every worker: the parent decides, and
    # stops its workers itself. SIGTERM is blocked, not ignored: pycolmap's glog, imported later,
    # installs a handler over an ignored one (a native stack dump), never over a blocked signal.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
    logging.basicConfig(level=int(level), format="%(levelname)s %(name)s: %(message)s")
    module, name = target.split(":")
    serve(Connection(int(fd)), getattr(importlib.import_module(module), name))
