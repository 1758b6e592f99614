"""``features.h5`` and ``matches.h5`` as untrusted input: every dataset checked from its metadata before it is
read (no allocation of what a file merely declares), names outside the images folder refused, and a fuzz test
over mutated files: whatever a file holds, ``oetr reconstruct``'s reader returns consistent arrays or raises
one of the documented errors naming the file."""

from __future__ import annotations

import cv2  # noqa: F401  (before pycolmap)
import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from oetr.cli.common import CommandError
from oetr.cli.reconstruct import read_match_files
from oetr.hloc.h5_checks import MAX_KEYPOINTS
from oetr.hloc.io import ImageFeatures, PairIndices, read_features, read_matches, write_features, write_matches

NAMES = ("a.png", "b.png", "c.png")
FUZZ = settings(
    max_examples=120, deadline=None, derandomize=True, database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)  # fmt: skip


def write_match_files(folder) -> None:
    """Three images of 5, 6 and 7 keypoints, the three pairs matched (indices in range)."""
    rng = np.random.default_rng(0)
    features = {
        name: ImageFeatures(rng.uniform(0, 60, (n, 2)), rng.random((n, 8), np.float32), rng.random(n, np.float32),
                            (64, 48))
        for name, n in zip(NAMES, (5, 6, 7), strict=True)
    }  # fmt: skip
    pairs = [
        PairIndices(a, b, np.array([[0, 1], [2, 3], [4, 0]]), np.ones(3)) for a, b in [NAMES[:2], NAMES[1:], NAMES[::2]]
    ]
    write_features(folder / "features.h5", features)
    write_matches(folder / "matches.h5", pairs, {name: len(f.keypoints) for name, f in features.items()})


@pytest.fixture
def files(tmp_path):
    write_match_files(tmp_path)
    return tmp_path


def replace(path, group: str, key: str, **dataset) -> None:
    with h5py.File(path, "r+") as f:
        del f[group][key]
        f[group].create_dataset(key, **dataset)


@pytest.mark.parametrize(
    "file, group, key, dataset, message",
    [
        # Declared, never written: the file stays a few KB; reading it would take 8 GB.
        ("features.h5", "a.png", "keypoints", dict(shape=(10**9, 2), dtype=np.float32, chunks=(1024, 2)),
         f"features.h5: image a.png: keypoints: shape (1000000000, 2), not (N <= {MAX_KEYPOINTS:,}, 2)"),
        ("matches.h5", "a.png/b.png", "matches0", dict(shape=(2 * 10**9,), dtype=np.int32, chunks=(4096,)),
         "matches.h5: pair a.png/b.png: matches0: shape (2000000000,), not (5)"),
        ("features.h5", "a.png", "keypoints", dict(data=np.zeros(5, [("x", "<f4"), ("y", "<f4")])),
         "features.h5: image a.png: keypoints: dtype [('x', '<f4'), ('y', '<f4')], not floats"),
        ("features.h5", "a.png", "keypoints", dict(data=np.array([[b"1", b"2"]] * 5)),
         "features.h5: image a.png: keypoints: dtype |S1, not floats"),
        ("features.h5", "a.png", "keypoints", dict(data=np.full((5, 2), np.nan, np.float32)),
         "features.h5: image a.png: keypoints: non-finite values"),
        ("matches.h5", "a.png/b.png", "matches0", dict(data=np.array([0, 1, 6, -1, -1], np.int16)),
         "matches.h5: pair a.png/b.png: matches0 indices beyond the 6 keypoints of its second image"),
        ("matches.h5", "a.png/b.png", "matches0", dict(data=np.zeros(5, np.float32)),
         "matches.h5: pair a.png/b.png: matches0: dtype float32, not integers"),
    ],
)  # fmt: skip
def test_a_dataset_is_checked_before_it_is_read(files, file, group, key, dataset, message):
    replace(files / file, group, key, **dataset)
    assert (files / file).stat().st_size < 100_000
    with pytest.raises(ValueError) as e:
        read_match_files(files)
    assert str(e.value) == f"{files}/{message}"


def test_names_outside_the_images_folder_are_refused(files):
    with h5py.File(files / "features.h5", "r+") as f:
        f.move("c.png", "../other/x.png")
    with pytest.raises(CommandError, match=r"features.h5: image \.\./other/x\.png: not a relative path inside"):
        read_match_files(files)


def test_descriptors_scores_and_sizes_are_checked(files):
    path = files / "features.h5"
    replace(path, "b.png", "descriptors", data=np.zeros((8, 5), np.float32))  # 5 columns for 6 keypoints
    with pytest.raises(ValueError, match=r"image b.png: descriptors: shape \(8, 5\), not \(N <= 4,096, 6\)"):
        read_features(path, "b.png")
    replace(path, "a.png", "image_size", data=np.array([64, 0]))
    with pytest.raises(ValueError, match=r"image a.png: image_size \[64, 0\], not a size in pixels"):
        read_features(path, "a.png")
    with h5py.File(path, "r+") as f:
        f["c.png/keypoints"].attrs["uncertainty"] = "noisy"
    with pytest.raises(ValueError, match=r"image c\.png: keypoints uncertainty 'noisy', not a finite number"):
        read_features(path, "c.png")


def test_matches_stored_the_other_way_round_are_checked_against_the_right_image(files):
    # (b, a) is stored as a/b: matches0 has a's 5 entries and indexes b's 6 keypoints.
    matches, _ = read_matches(files / "matches.h5", "b.png", "a.png", (6, 5))
    assert matches.tolist() == [[1, 0], [3, 2], [0, 4]]
    with pytest.raises(ValueError, match="shape"):
        read_matches(files / "matches.h5", "b.png", "a.png", (5, 6))


# What a mutation puts in place of a dataset: other dtypes, shapes and values, small enough to read.
replacements = st.one_of(
    st.just(None),  # deleted
    st.tuples(
        st.sampled_from([np.float16, np.float32, np.float64, np.int8, np.int16, np.int32, np.int64, np.uint8, "S3"]),
        st.lists(st.integers(0, 9), min_size=0, max_size=3),
        st.sampled_from([0.0, -1.0, 1e9, np.nan, np.inf, 3.0, 70000.0]),
    ),
)


@FUZZ
@given(
    target=st.sampled_from(
        [("features.h5", f"{n}/{k}") for n in NAMES for k in ("keypoints", "descriptors", "scores", "image_size")]
        + [("matches.h5", f"{p}/{k}") for p in ("a.png/b.png", "b.png/c.png", "a.png/c.png")
           for k in ("matches0", "matching_scores0")]
    ),
    replacement=replacements,
)  # fmt: skip
def test_fuzz_mutated_match_files(tmp_path_factory, target, replacement):
    folder = tmp_path_factory.mktemp("fuzz")
    write_match_files(folder)
    file, key = target
    with h5py.File(folder / file, "r+") as f:
        del f[key]
        if replacement is not None:
            dtype, shape, value = replacement
            fill = value if np.dtype(dtype).kind == "f" else (b"x" if np.dtype(dtype).kind == "S" else 3)
            with np.errstate(over="ignore", invalid="ignore"):  # 1e9 as float16 or int8: inf, garbage
                f.create_dataset(key, data=np.full(shape, fill, dtype))
    try:
        keypoints, matches = read_match_files(folder)
    except (CommandError, ValueError) as e:
        assert str(folder) in str(e), f"the message names no file: {e}"
        return
    for kp in keypoints.values():
        assert kp.dtype == np.float64 and kp.ndim == 2 and kp.shape[1] == 2 and np.isfinite(kp).all()
    for (a, b), m in matches.items():
        assert m.ndim == 2 and m.shape[1] == 2
        assert ((m >= 0) & (m < [len(keypoints[a]), len(keypoints[b])])).all()
