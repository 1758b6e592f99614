"""Small BLAS calls on one thread: every loaded BLAS (numpy's, OpenCV's) is on one thread inside the block only,
and blocks of several threads at once put back the counts of before the first."""

from __future__ import annotations

import pytest

from oetr.utils.blas import blas_on_one_thread, blas_threads


@pytest.fixture
def counts_before() -> dict[str, int]:
    before = blas_threads()
    if not before:
        pytest.skip("no BLAS library that threadpoolctl knows is loaded")
    return before


def test_every_blas_runs_on_one_thread_inside_the_block_only(counts_before):
    with blas_on_one_thread():
        assert set(blas_threads().values()) == {1}
    assert blas_threads() == counts_before


def test_overlapping_blocks_put_back_the_thread_counts_of_before_the_first(counts_before):
    """Two threads' blocks, the first out before the second: neither leaves the other's one thread behind."""
    first, second = blas_on_one_thread(), blas_on_one_thread()
    first.__enter__()
    second.__enter__()
    first.__exit__(None, None, None)
    assert set(blas_threads().values()) == {1}  # the second block is still running
    second.__exit__(None, None, None)
    assert blas_threads() == counts_before


def test_the_counts_come_back_when_the_block_raises(counts_before):
    with pytest.raises(RuntimeError), blas_on_one_thread():
        raise RuntimeError("inside the block")
    assert blas_threads() == counts_before
