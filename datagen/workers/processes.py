"""Worker processes that never outlive the command that started them.

Imports nothing heavy: a build's worker calls :func:`die_with_parent` before it imports the build
code, so that a build killed while its workers start up takes them with it.
"""

from __future__ import annotations

import os
import signal

PR_SET_PDEATHSIG = 1


def set_parent_death_signal() -> None:
    """Make this (worker) process die with its parent (Linux; elsewhere a no-op): a killed build or
    render must not leave writers behind. Used as a process pool's ``initializer``."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        pass


def die_with_parent(parent_pid: int) -> None:
    """Be killed when the process ``parent_pid`` dies, or exit now if it already has.

    The death signal is tied to whoever is the parent when it is set: a parent that died before
    (the worker was still starting) has left this process to init, which never dies, so the parent
    is checked after setting it.
    """
    set_parent_death_signal()
    if os.getppid() != parent_pid:
        os._exit(1)  # the build is gone: write nothing, run no clean-up of its state
