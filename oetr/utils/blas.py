"""Small BLAS calls on one thread: :func:`blas_on_one_thread`.

OpenBLAS (numpy's, and the one opencv-python ships for its LAPACK and ``cv2.gemm``) runs a call on every core and
then keeps its worker threads spinning for a while, in case another call follows: after a 2048 x 2048 descriptor
product, 40-80 ms of a core's time (measured on 2 cores), stolen from whatever runs next (the next image's
detection, the network's backbone). The products of matching one pair are small (a few ms on one core), so on
one thread they cost little more than on all of them and leave nothing spinning behind. The thread counts are
set through threadpoolctl, which knows every BLAS build numpy and OpenCV ship.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Iterator
from contextlib import contextmanager

from threadpoolctl import ThreadpoolController


@functools.cache
def _controller() -> ThreadpoolController:
    """The BLAS libraries loaded (numpy's and OpenCV's are, by the time anything here runs: both are imported)."""
    import cv2  # noqa: F401 (loads OpenCV's OpenBLAS, so that the controller finds it)
    import numpy  # noqa: F401

    return ThreadpoolController()


class _BlasState:
    """How many :func:`blas_on_one_thread` blocks are running, and the limiter that restores the counts of
    before the first."""

    def __init__(self) -> None:
        self.lock, self.inside, self.limiter = threading.Lock(), 0, None


_STATE = _BlasState()


@contextmanager
def blas_on_one_thread() -> Iterator[None]:
    """Run the block with every loaded BLAS on one thread. The setting is the process's: blocks running at once
    in several threads share it, the first one in sets it and the last one out puts back what was there before."""
    with _STATE.lock:
        if _STATE.inside == 0:
            _STATE.limiter = _controller().limit(limits=1, user_api="blas")
        _STATE.inside += 1
    try:
        yield
    finally:
        with _STATE.lock:
            _STATE.inside -= 1
            if _STATE.inside == 0:
                _STATE.limiter.restore_original_limits()
                _STATE.limiter = None


def blas_threads() -> dict[str, int]:
    """``{library file name: threads}`` of every loaded BLAS (for tests and diagnostics)."""
    return {info["filepath"].rsplit("/", 1)[-1]: info["num_threads"] for info in _controller().info()
            if info["user_api"] == "blas"}  # fmt: skip
