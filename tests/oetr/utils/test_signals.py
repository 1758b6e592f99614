"""SIGTERM as Ctrl-C within a command, no interrupt lost in a finalizer, the handlers before it put back after."""

from __future__ import annotations

import os
import signal
import sys
import time

import pytest

from oetr.utils.output_set import OutputSet
from oetr.utils.signals import (
    Terminated,
    exit_status,
    keeping_sigterm_handler,
    raise_if_interrupted,
    release_interrupted,
    report_interrupt,
    sigterm_as_interrupt,
)


def test_sigterm_raises_an_interrupt_within_the_block_only():
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt) as interrupt, sigterm_as_interrupt():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # the handler interrupts it
    assert isinstance(interrupt.value, Terminated) and exit_status(interrupt.value) == 143
    assert signal.getsignal(signal.SIGTERM) is before
    assert exit_status(KeyboardInterrupt()) == 130


def test_sigterm_turned_into_a_plain_interrupt_by_a_library_still_leaves_as_terminated():
    def blocking_call():  # as Ray's ray.wait: the signal checked inside, a KeyboardInterrupt of its own raised
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler interrupts it
        except KeyboardInterrupt:
            raise KeyboardInterrupt from None

    with pytest.raises(KeyboardInterrupt) as interrupt, sigterm_as_interrupt():
        blocking_call()
    assert isinstance(interrupt.value, Terminated) and exit_status(interrupt.value) == 143
    with pytest.raises(KeyboardInterrupt) as interrupt, sigterm_as_interrupt():
        raise KeyboardInterrupt  # Ctrl-C, no SIGTERM
    assert not isinstance(interrupt.value, Terminated) and exit_status(interrupt.value) == 130


class SignalledWhileFreed:
    """An object whose ``__del__`` receives ``signum``: Python drops the exception its handler raises there."""

    def __init__(self, signum: int):
        self.signum = signum

    def __del__(self):
        os.kill(os.getpid(), self.signum)
        time.sleep(0.05)  # the handler runs (and raises) here


@pytest.mark.parametrize(("signum", "status"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["INT", "TERM"])
def test_an_interrupt_a_finalizer_swallowed_is_raised_at_the_next_check(monkeypatch, signum, status):
    monkeypatch.setattr(sys, "unraisablehook", lambda unraisable: None)
    before = signal.getsignal(signal.SIGINT)
    raise_if_interrupted()  # outside a block, nothing
    with pytest.raises(KeyboardInterrupt) as interrupt, sigterm_as_interrupt():
        raise_if_interrupted()  # no signal yet
        SignalledWhileFreed(signum)  # freed at once: the interrupt is raised in its __del__ and dropped
        raise_if_interrupted()
        pytest.fail("the interrupt was lost")
    assert exit_status(interrupt.value) == status
    assert signal.getsignal(signal.SIGINT) is before
    raise_if_interrupted()  # the block's signals end with it


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["INT", "TERM"])
def test_a_swallowed_interrupt_is_not_reported_but_other_dropped_errors_are(monkeypatch, signum):
    """Python's "Exception ignored" report of the interrupt a finalizer dropped is not printed (the command's one
    line says it); another error a finalizer drops is still reported, and the hook of before is back after."""
    reported = []
    monkeypatch.setattr(sys, "unraisablehook", reported.append)
    hook = sys.unraisablehook
    with pytest.raises(KeyboardInterrupt), sigterm_as_interrupt():
        FailsWhenFreed()
        SignalledWhileFreed(signum)
        raise_if_interrupted()
    assert [type(r.exc_value) for r in reported] == [ValueError]
    assert sys.unraisablehook is hook


class FailsWhenFreed:
    def __del__(self):
        raise ValueError("a finalizer's own error")


def test_outputs_are_not_committed_after_a_swallowed_interrupt(tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "unraisablehook", lambda unraisable: None)
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt), sigterm_as_interrupt(), OutputSet(out) as outputs:
        outputs.write("report.json", lambda path: path.write_text("{}"))
        SignalledWhileFreed(signal.SIGINT)
        outputs.commit(["report.json"])
    assert not (out / "report.json").exists()


def test_a_handler_replaced_within_the_block_is_put_back():
    with sigterm_as_interrupt():
        ours = signal.getsignal(signal.SIGTERM)
        with keeping_sigterm_handler():
            signal.signal(signal.SIGTERM, signal.SIG_DFL)  # as ray.init and ray.shutdown do
        assert signal.getsignal(signal.SIGTERM) is ours


class HalfBuilt:
    """An object whose constructor a signal interrupts before it sets what its ``__del__`` reads (as tqdm's bar)."""

    deleted = 0

    def __init__(self):
        raise KeyboardInterrupt

    def __del__(self):
        HalfBuilt.deleted += 1
        self.position  # noqa: B018  (never set: AttributeError)


def interrupted_construction(release: bool) -> None:
    try:
        HalfBuilt()
    except KeyboardInterrupt as e:
        if release:
            release_interrupted(e)


@pytest.mark.parametrize("release", [False, True])
def test_released_frames_free_a_half_built_object_without_its_traceback(monkeypatch, release):
    printed = []
    monkeypatch.setattr(sys, "unraisablehook", printed.append)
    deleted = HalfBuilt.deleted
    interrupted_construction(release)
    assert HalfBuilt.deleted == deleted + 1
    # Without the release its __del__ fails as the except block ends, and Python prints it ("Exception ignored")
    assert [type(u.exc_value) for u in printed] == ([] if release else [AttributeError])
    assert sys.unraisablehook == printed.append  # the hook put back


class TerminatedHalfBuilt(HalfBuilt):
    def __init__(self):
        raise Terminated


@pytest.mark.parametrize(("half_built", "status"), [(HalfBuilt, 130), (TerminatedHalfBuilt, 143)])
def test_a_reported_interrupt_is_its_line_and_its_status_only(monkeypatch, capsys, half_built, status):
    printed = []
    monkeypatch.setattr(sys, "unraisablehook", printed.append)
    try:
        half_built()
    except KeyboardInterrupt as e:
        assert report_interrupt(e, "error: interrupted") == status
    assert capsys.readouterr().err == "error: interrupted\n" and printed == []
