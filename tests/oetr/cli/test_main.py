"""The ``oetr`` command line as a process: Ctrl-C and SIGTERM end a command in one line."""

from __future__ import annotations

import itertools
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
from matching_pairs import texture


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    """Eight overlapping 640x480 windows of one texture and the file of their 28 pairs: seconds of matching."""
    folder = tmp_path_factory.mktemp("views")
    tex = texture(np.random.default_rng(0), 1024)
    names = [f"view{i}.png" for i in range(8)]
    for i, name in enumerate(names):
        cv2.imwrite(str(folder / name), tex[30 * i : 30 * i + 480, 40 * i : 40 * i + 640])
    pairs = folder / "pairs.txt"
    pairs.write_text("".join(f"{a} {b}\n" for a, b in itertools.combinations(names, 2)))
    return folder, pairs


@pytest.mark.parametrize(("signum", "status"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["INT", "TERM"])
def test_a_signal_during_match_is_one_line_and_leaves_no_file(views, tmp_path, signum, status):
    folder, pairs = views
    out = tmp_path / "out"
    command = [sys.executable, "-m", "oetr.cli.main", "match", "--images", str(folder), "--pairs", str(pairs)]
    command += ["--out", str(out), "--overlap", "none", "--matcher", "sift", "-q"]
    match = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    while not out.exists() and match.poll() is None:  # made once the images are checked, before matching
        time.sleep(0.01)
    match.send_signal(signum)
    _, err = match.communicate(timeout=60)
    if match.returncode == 0:
        pytest.skip("matching finished before the signal reached it")
    assert match.returncode == status, err
    assert err.strip().splitlines() == ["error: interrupted"]
    assert [p.name for p in out.iterdir()] in ([], [".lock"])  # the outputs are one commit, at the end


# `oetr match` with the interrupt landing inside the construction of its tqdm bar, where the signal above lands now
# and then: the bar is left half-built (no `pos`), and its __del__ fails when the frames are freed (tqdm 4.70; 4.60
# fails so on a hidden bar too).
INTERRUPTED_BAR = """
import sys
import tqdm.std
def interrupt(bar):
    raise KeyboardInterrupt
tqdm.std.tqdm._get_free_pos = staticmethod(interrupt)
from oetr.cli.main import main
sys.exit(main(sys.argv[1:]))
"""


def test_an_interrupt_inside_a_progress_bar_constructor_is_one_line(views, tmp_path):
    folder, pairs = views
    out = tmp_path / "out"
    command = [sys.executable, "-c", INTERRUPTED_BAR, "match", "--images", str(folder), "--pairs", str(pairs)]
    command += ["--out", str(out), "--overlap", "none", "--matcher", "sift"]  # a bar shown: a bar that fails
    match = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert match.returncode == 130, match.stderr
    assert match.stderr.strip().splitlines() == ["error: interrupted"]
