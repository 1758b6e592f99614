"""SIGTERM handled as Ctrl-C: a command stopped by ``kill`` (a job scheduler, ``timeout``, a container
stop) goes through the clean-up and the one line of an interrupted one, and exits with status 143.

No interrupt is lost: Python drops an exception raised inside a finalizer (``__del__``, printed as "Exception
ignored"), so a Ctrl-C or SIGTERM that lands while one runs (an HDF5 handle, a progress bar being freed) would let
the command run on to the end and commit its outputs. Within :func:`sigterm_as_interrupt` both signals are
recorded as well as raised, and :func:`raise_if_interrupted`, called between units of work and before outputs are
committed, raises one that was swallowed; Python's "Exception ignored" report of it is not printed (the command's
one line says it), while any other exception a finalizer drops is reported as before.

Native libraries install their own SIGTERM handlers: pycolmap (glog's failure handlers, which print a
native stack dump) when it is imported, and ``ray.init`` (``sys.exit``), whose ``ray.shutdown`` then leaves
the default (a silent death). :func:`sigterm_as_interrupt` imports pycolmap before installing ours, so
that a later import cannot replace it; :func:`keeping_sigterm_handler` puts it back around Ray's calls.
:func:`report_interrupt` ends a command on it: one line, and what the interrupted call held freed without the
tracebacks of half-built objects (:func:`release_interrupted`).
"""

from __future__ import annotations

import gc
import signal
import sys
import threading
import traceback
from collections.abc import Iterator
from contextlib import contextmanager


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread where Ctrl-C raises ``KeyboardInterrupt``."""

    exit_status = 128 + signal.SIGTERM


class _Received:
    """The signals received in the running :func:`sigterm_as_interrupt` block (numbers, in order)."""

    def __init__(self) -> None:
        self.signals: list[int] = []


_RECEIVED = _Received()


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`Terminated` and Ctrl-C ``KeyboardInterrupt`` in the main thread (a
    CLI's ``main`` runs its command in it), each also recorded for :func:`raise_if_interrupted`; the handlers
    before them are put back after. A native library's blocking call that checks for signals (Ray's ``ray.wait``)
    may catch the :class:`Terminated` raised inside it and raise a plain ``KeyboardInterrupt`` of its own: after a
    SIGTERM, that leaves the block as :class:`Terminated` too."""
    from oetr.utils.colmap import pycolmap  # noqa: F401  (installs glog's handlers: now, so that ours replaces them)

    def raise_interrupt(signum: int, frame) -> None:
        _RECEIVED.signals.append(signum)
        raise Terminated if signum == signal.SIGTERM else KeyboardInterrupt

    previous_hook = sys.unraisablehook

    def report_unraisable(unraisable) -> None:
        # An interrupt a finalizer (or a weakref callback, as the import system's) dropped: recorded, raised later.
        if not (isinstance(unraisable.exc_value, KeyboardInterrupt) and _RECEIVED.signals):
            previous_hook(unraisable)

    main_thread = threading.current_thread() is threading.main_thread()
    previous_int = signal.getsignal(signal.SIGINT)
    _RECEIVED.signals.clear()
    with keeping_sigterm_handler():
        if main_thread:
            signal.signal(signal.SIGTERM, raise_interrupt)
            signal.signal(signal.SIGINT, raise_interrupt)
        sys.unraisablehook = report_unraisable
        try:
            yield
        except KeyboardInterrupt as e:
            if signal.SIGTERM in _RECEIVED.signals and not isinstance(e, Terminated):
                raise Terminated from e
            raise
        finally:
            sys.unraisablehook = previous_hook
            _RECEIVED.signals.clear()
            if main_thread and previous_int is not None:
                signal.signal(signal.SIGINT, previous_int)


def raise_if_interrupted() -> None:
    """Raise the interrupt of a signal received in the running :func:`sigterm_as_interrupt` block (:class:`Terminated`
    after a SIGTERM, else ``KeyboardInterrupt``): one whose exception a finalizer swallowed. Nothing outside such a
    block, nor before any signal; call it between units of work and before committing outputs."""
    if signal.SIGTERM in _RECEIVED.signals:
        raise Terminated
    if _RECEIVED.signals:
        raise KeyboardInterrupt


def exit_status(interrupt: KeyboardInterrupt) -> int:
    """The exit status of a command ended by ``interrupt``: 143 for SIGTERM, 130 for Ctrl-C."""
    return getattr(interrupt, "exit_status", 128 + signal.SIGINT)


def release_interrupted(interrupt: KeyboardInterrupt) -> None:
    """Free the objects that the frames of the call ended by ``interrupt`` hold, the errors of their ``__del__``
    not printed. A signal can land inside a library's constructor and leave its object half-built; tqdm's bar
    (4.60-4.70 at least) then fails in ``__del__`` on an attribute it never set, which Python prints as an
    "Exception ignored" traceback under the command's one line when the frames are freed. Call it in the
    ``except`` block, where the command's one line is printed; the chained exceptions' frames are freed too."""
    previous = sys.unraisablehook
    sys.unraisablehook = lambda unraisable: None
    try:
        seen: set[int] = set()
        error: BaseException | None = interrupt
        while error is not None and id(error) not in seen:
            seen.add(id(error))
            traceback.clear_frames(error.__traceback__)  # the running frames (the caller's) are left as they are
            error.__traceback__ = None
            error = error.__cause__ or error.__context__
        gc.collect()  # objects in reference cycles, freed now rather than at exit
    finally:
        sys.unraisablehook = previous


def report_interrupt(interrupt: KeyboardInterrupt, line: str) -> int:
    """What a command does when ``interrupt`` (Ctrl-C or SIGTERM) ends it: print its one ``line`` to stderr,
    free what the interrupted call held with nothing printed after the line (:func:`release_interrupted`), and
    return the exit status (:func:`exit_status`). Call it in the ``except`` block."""
    print(line, file=sys.stderr)
    release_interrupted(interrupt)
    return exit_status(interrupt)


@contextmanager
def keeping_sigterm_handler() -> Iterator[None]:
    """Run the block, then put back the SIGTERM handler it may have replaced (``ray.init``, ``ray.shutdown``).

    Outside the main thread (where no handler can be set) the block just runs.
    """
    previous = signal.getsignal(signal.SIGTERM)
    try:
        yield
    finally:
        # None: a handler installed natively, which Python cannot put back.
        if previous is not None and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, previous)
