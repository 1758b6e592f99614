"""A pool of worker processes that never outlive the build that started them.

Each worker is a fresh interpreter (``datagen.workers.worker``, see there) that sets its parent-death
signal before it imports anything heavy, and talks to the parent over one socket pair: jobs go out,
progress messages and results come back. There is no multiprocessing manager, queue or lock, so no
server process and no resource tracker exists to be left behind by a killed build.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import subprocess
import sys
from collections.abc import Callable, Iterable, Iterator
from multiprocessing.connection import Connection, Pipe, wait

# A worker's first lines: this process's import path (as multiprocessing gives its spawned children, so
# that a worker imports the same ``datagen``), then ``datagen.workers.worker.main``, which imports nothing heavy.
BOOT = (
    "import json, sys; sys.path[:] = json.loads(sys.argv.pop()); "
    "from datagen.workers.worker import main; main(sys.argv[1:])"
)


# (waiting jobs, idle workers' numbers) -> (index of the job to start, the worker to start it on, what is sent
# for it: the job, or the job with what that worker lacks), or None to leave the idle workers waiting
Pick = Callable[[list[tuple], list[int]], tuple[int, int, tuple] | None]


def first_job(waiting: list[tuple], idle: list[int]) -> tuple[int, int, tuple]:
    """The oldest waiting job, on the worker that became idle last."""
    return 0, idle[-1], waiting[0]


class WorkerTraceback(Exception):  # noqa: N818 (not an error of its own: the cause of one)
    """The traceback of an exception raised in a worker, attached as its ``__cause__``."""

    def __str__(self) -> str:
        return self.args[0]


class WorkerPool:
    """``workers`` processes running ``target`` (``"module:function"``, called as
    ``function(*job, report=callback)``), one job at a time each; worker ``n`` is always the same process.

    ``keep_fds`` are file descriptors the workers inherit (the build's lock: the output folder stays
    locked until the last worker is gone). Use as a context manager: leaving it normally lets the
    workers finish; leaving it by an exception (a failed job, Ctrl-C) kills them.
    """

    def __init__(self, workers: int, target: str, keep_fds: tuple[int, ...] = ()):
        self.processes: list[subprocess.Popen] = []
        self.connections: list[Connection] = []  # worker n's is connections[n]
        self.waiting: list[tuple] = []
        level = str(logging.getLogger().getEffectiveLevel())
        path = json.dumps(sys.path)
        try:
            for _ in range(workers):
                ours, theirs = Pipe(duplex=True)
                self.connections.append(ours)
                fd = str(theirs.fileno())
                command = [sys.executable, "-c", BOOT, str(os.getpid()), fd, target, level, path]
                with theirs:  # the worker's end lives in the worker only: its death is an end of file here
                    self.processes.append(
                        subprocess.Popen(command, pass_fds=(theirs.fileno(), *keep_fds), stdin=subprocess.DEVNULL)
                    )
        except BaseException:
            self.kill()
            raise

    def submit(self, job: tuple) -> None:
        """Add a job while :meth:`run` is iterating (one that follows from a result)."""
        self.waiting.append(job)

    def run(
        self, jobs: Iterable[tuple], on_progress: Callable[..., None], pick: Pick = first_job
    ) -> Iterator[tuple[tuple, object]]:
        """Yield ``(job, result)`` as jobs finish (the job as sent), calling ``on_progress(*args)`` for each
        progress message. Jobs given to :meth:`submit` meanwhile are run too; ``pick`` decides which waiting
        job which idle worker takes (it must start one when every worker is idle).

        An exception raised by a job is raised here (with the worker's traceback as its cause); a worker
        that dies is a ``RuntimeError``.
        """
        self.waiting.extend(jobs)
        idle = list(range(len(self.connections)))
        busy: dict[Connection, tuple] = {}
        while self.waiting or busy:
            while self.waiting and idle and (choice := pick(self.waiting, idle)) is not None:
                index, worker, job = choice
                del self.waiting[index]
                idle.remove(worker)
                busy[self.connections[worker]] = job
                self.connections[worker].send(job)
            for connection in wait(list(busy)):
                try:
                    message = connection.recv()
                except EOFError:
                    code = self.processes[self.connections.index(connection)].wait()
                    raise RuntimeError(f"a worker died (exit status {code}) during job {busy[connection]}") from None
                if message[0] == "progress":
                    on_progress(*message[1])
                elif message[0] == "result":
                    yield busy.pop(connection), message[1]
                    idle.append(self.connections.index(connection))
                else:
                    _, error, detail = message
                    raise error from WorkerTraceback(detail)

    def close(self) -> None:
        """Let the workers exit, and wait for them."""
        for connection in self.connections:
            with contextlib.suppress(OSError):  # a worker that is gone already needs no goodbye
                connection.send(None)
            connection.close()
        for process in self.processes:
            process.wait()

    def kill(self) -> None:
        """Stop the workers now, and wait for them (a job in flight leaves only its work folder)."""
        for process in self.processes:
            process.kill()
        for process in self.processes:
            process.wait()
        for connection in self.connections:
            connection.close()

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.kill()
