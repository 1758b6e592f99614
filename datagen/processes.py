"""Worker processes that never outlive the command that started them."""

from __future__ import annotations


def set_parent_death_signal() -> None:
    """Make this (worker) process die with its parent (Linux; elsewhere a no-op): a killed build or
    render must not leave writers behind. Used as a process pool's ``initializer``."""
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
