"""The pose cache: estimates keyed on the matched pixels, the cameras, the estimators and the thresholds,
read back without running an estimator, and refused (counted, made again) when damaged."""

from __future__ import annotations

import numpy as np
import pytest

from oetr.eval.cache import MatchCache
from oetr.eval.pose_cache import PoseCache, pose_errors, pose_identity
from oetr.geometry.cameras import Camera, PairGeometry, Pose
from oetr.geometry.estimators import make_estimator
from oetr.geometry.pinhole import project, transform
from oetr.matchers import Matches

THRESHOLDS = {0.5: 0.5 / 500, 1.0: 1 / 500, 2.0: 2 / 500}  # px -> normalised, for a 500 px focal length


def _geometry(focal: float = 500.0) -> PairGeometry:
    K = np.array([[focal, 0, 320], [0, focal, 240], [0, 0, 1]])
    camera = Camera(K, 640, 480)
    return PairGeometry(camera, camera, Pose.from_rt(np.eye(3), np.array([1.0, 0.1, 0.0])))


def _matches(geometry: PairGeometry, n: int = 60, seed: int = 0) -> Matches:
    """``n`` exact correspondences of random points 4-8 units in front of camera 0."""
    rng = np.random.default_rng(seed)
    points = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(4, 8, n)])
    k0, _ = project(points, geometry.camera0.K)
    k1, _ = project(transform(geometry.T_0to1.matrix, points), geometry.camera1.K)
    return Matches(k0, k1, np.repeat(np.arange(n)[:, None], 2, 1), np.ones(n))


class _Counting:
    """An estimator that counts its calls (its repr, part of the key, is the wrapped one's)."""

    def __init__(self, name: str):
        self.estimator, self.calls = make_estimator(name), 0

    def __call__(self, x0, x1, threshold):
        self.calls += 1
        return self.estimator(x0, x1, threshold)

    def __repr__(self) -> str:
        return repr(self.estimator)


def _errors(cache, matches=None, geometry=None, estimators=None, thresholds=THRESHOLDS):
    geometry = geometry or _geometry()
    matches = _matches(geometry) if matches is None else matches
    estimators = estimators or {"ransac": _Counting("ransac"), "poselib": _Counting("poselib")}
    return pose_errors("a b", geometry, matches, estimators, thresholds, cache), estimators


def test_a_second_lookup_runs_no_estimator_and_gives_the_same_errors(tmp_path):
    uncached, _ = _errors(None)
    first, _ = _errors(PoseCache(tmp_path))
    cache = PoseCache(tmp_path)
    second, estimators = _errors(cache)
    assert first == second == uncached
    assert (cache.hits, cache.misses) == (1, 0) and all(e.calls == 0 for e in estimators.values())
    assert second["ransac"][1.0].error_pose < 1e-3 and second["poselib"][1.0].num_inliers == 60
    assert list(second) == ["ransac", "poselib"] and list(second["ransac"]) == [0.5, 1.0, 2.0]


class _Nothing:
    """An estimator that never finds a pose."""

    def __call__(self, x0, x1, threshold):
        return None

    def __repr__(self) -> str:
        return "_Nothing()"


def test_estimators_in_another_order_get_their_own_estimates(tmp_path):
    forward = {"ransac": make_estimator("ransac"), "nothing": _Nothing()}
    first, _ = _errors(PoseCache(tmp_path), estimators=forward)
    second, _ = _errors(PoseCache(tmp_path), estimators=dict(reversed(forward.items())))
    assert second == first
    assert first["ransac"][1.0].error_pose < 1e-3 and first["nothing"][1.0].error_pose == np.inf


def test_no_estimate_is_cached_as_none(tmp_path):
    geometry = _geometry()
    few = _matches(geometry, n=4)  # below the five-point minimum
    first, _ = _errors(PoseCache(tmp_path), matches=few)
    cache = PoseCache(tmp_path)
    second, _ = _errors(cache, matches=few)
    assert cache.hits == 1 and second == first
    assert second["ransac"][1.0].error_pose == np.inf and second["ransac"][1.0].num_inliers == 0


@pytest.mark.parametrize("change", ["points", "cameras", "estimators", "thresholds", "estimator settings"])
def test_every_input_of_an_estimate_is_in_its_key(tmp_path, change):
    geometry = _geometry()
    base = {"matches": _matches(geometry), "geometry": geometry, "estimators": {"ransac": make_estimator("ransac")}}
    base["thresholds"] = THRESHOLDS
    other = dict(base)
    if change == "points":
        other["matches"] = _matches(geometry, seed=1)
    elif change == "cameras":
        other["geometry"] = _geometry(focal=501.0)
    elif change == "estimators":
        other["estimators"] = {"poselib": make_estimator("poselib")}
    elif change == "thresholds":
        other["thresholds"] = {1.0: 1 / 500}
    else:
        from oetr.geometry.estimators import OpenCVEstimator

        other["estimators"] = {"ransac": OpenCVEstimator(confidence=0.999)}

    def identity(a):
        m = a["matches"]
        return pose_identity("a b", m.mkpts0, m.mkpts1, a["geometry"], a["estimators"], a["thresholds"].values())

    assert identity(base) != identity(other)
    cache = PoseCache(tmp_path)
    assert cache.entry_path("a b", identity(base)) != cache.entry_path("a b", identity(other))
    assert "opencv" in dict(identity(base)["estimators"])["ransac"]  # the library's version is part of it


@pytest.mark.parametrize(
    "damage, reason",
    [
        (lambda a: a.update(R=np.full_like(a["R"], np.nan)), "not finite"),
        (lambda a: a.update(inliers=a["inliers"] + 1000), "inliers: outside"),
        (lambda a: a.update(t=a["t"][:, :1]), "t: float64"),
        (lambda a: a.pop("found"), "no 'found' array"),
        # Forged: a valid file of the right identity whose estimates are not poses (their errors would be wrong).
        pytest.param(lambda a: a.update(R=-a["R"]), "R: not a rotation", id="reflection"),  # orthonormal, det -1
        pytest.param(lambda a: a.update(R=a["R"][..., [1, 0, 2], :]), "R: not a rotation", id="rows swapped"),
        pytest.param(lambda a: a.update(R=a["R"] * 1.01), "R: not a rotation", id="scaled R"),
        pytest.param(lambda a: a.update(t=a["t"] * 2), "t: not a unit translation", id="long t"),
        pytest.param(lambda a: a.update(found=~a["found"]), "found no pose have some", id="inliers of none"),
        pytest.param(lambda a: a.update(R=a["R"].astype(np.float32)), "R: float32", id="float32 R"),
        pytest.param(lambda a: a.update(t=np.full(a["t"].shape, "x")), "t: <U1", id="text t"),  # dtype first
    ],
)
def test_a_damaged_entry_is_counted_logged_and_made_again(tmp_path, caplog, damage, reason):
    first, _ = _errors(PoseCache(tmp_path))
    (path,) = tmp_path.glob("*.npz")
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    damage(arrays)
    np.savez(path, **arrays)
    cache = PoseCache(tmp_path)
    second, estimators = _errors(cache)
    assert (cache.invalid, cache.misses, cache.hits) == (1, 1, 0) and second == first
    assert all(e.calls == 3 for e in estimators.values())
    assert f"{path}: unusable pose cache entry" in caplog.text and reason in caplog.text
    cache = PoseCache(tmp_path)  # rewritten whole
    assert _errors(cache)[0] == first and (cache.hits, cache.invalid) == (1, 0)


def test_a_truncated_entry_and_one_made_from_other_inputs_are_refused(tmp_path, caplog):
    _errors(PoseCache(tmp_path))
    (path,) = tmp_path.glob("*.npz")
    path.write_bytes(path.read_bytes()[:100])
    cache = PoseCache(tmp_path)
    _errors(cache)
    assert cache.invalid == 1 and "unreadable" in caplog.text
    other = tmp_path / "other"
    _errors(PoseCache(other), matches=_matches(_geometry(), seed=1))
    (forged,) = other.glob("*.npz")
    forged.replace(path)  # another identity under this entry's name
    cache = PoseCache(tmp_path)
    _errors(cache)
    assert cache.invalid == 1 and "made from other inputs" in caplog.text


def test_the_match_cache_keeps_its_poses_beside_its_matches(tmp_path):
    cache = MatchCache(tmp_path / "cache")
    assert cache.poses.folder == tmp_path / "cache" / "poses" and cache.poses.warned is cache.warned
    assert MatchCache(tmp_path / "cache", overwrite=True).poses.overwrite
