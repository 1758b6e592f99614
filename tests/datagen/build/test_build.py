"""``datagen build`` on synthetic scenes with analytic truth: labels, splits, determinism, resume, shards."""

from __future__ import annotations

import io
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import webdataset as wds
from exact_overlap import exact_overlap

from datagen.build.run import BuildSettings, run_build
from datagen.cli.main import main
from datagen.errors import BadInputError
from datagen.io import write_depth_h5
from datagen.scene import View
from datagen.sources import open_source
from datagen.synth.cameras import intrinsics, look_at
from datagen.synth.generate import SynthSettings, write_synthetic
from datagen.synth.render import Renderer
from datagen.synth.textures import TextureBank
from datagen.synth.world import Primitive, World
from datagen.training_pairs.overlap import dense_overlap
from oetr.geometry.boxes import box_iou
from oetr.geometry.cameras import Camera, Pose
from oetr.geometry.visibility import sample_depth


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("build_src")
    write_synthetic(root, SynthSettings(scenes=3, views=8, seed=11, long_side=320, points_per_view=300), progress=False)
    return root


def _config(root, **kw):
    return BuildSettings(source="synthetic", root=str(root), **{"pairs_per_scene": 12, **kw})


@pytest.fixture(scope="module")
def built(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("build_out")
    manifest = run_build(_config(dataset), out, progress=False)
    return out, manifest


def _records(out):
    return [json.loads(line) for line in (out / "pairs.jsonl").read_text().splitlines()]


def test_boxes_and_overlaps_match_exact_covisibility(dataset, built):
    out, manifest = built
    records = _records(out)
    assert len(records) == manifest["pairs"] > 20
    source = open_source("synthetic", dataset)
    ious, errors, mixed = [], [], 0
    for scene_id in sorted({r["scene"] for r in records}):
        scene = source.load_scene(scene_id)
        world = World.from_json(json.loads((dataset / "Undistorted_SfM" / scene_id / "world.json").read_text()))
        renderer = Renderer(world, TextureBank.procedural(1, np.random.default_rng(0), size=16))
        for r in (r for r in records if r["scene"] == scene_id):
            _, i, j = r["key"].split("__")
            v0, v1 = scene.views[int(i)], scene.views[int(j)]
            mixed += (v0.camera.width > v0.camera.height) != (v1.camera.width > v1.camera.height)
            for view, other, box, overlap in ((v0, v1, r["box0"], r["overlap0"]), (v1, v0, r["box1"], r["overlap1"])):
                truth = exact_overlap(renderer, view, other)
                ious.append(float(box_iou(np.array(box), truth.box)))
                # Outside the band the edge-on surfaces leave undecided (strict..loose), by at most 0.05.
                errors.append(max(truth.strict - overlap, overlap - truth.loose, 0.0))
    assert np.mean(ious) >= 0.98, f"mean IoU {np.mean(ious):.4f}"
    assert max(errors) <= 0.05, f"max overlap error {max(errors):.4f}"
    assert mixed > 0, "no pair mixes a portrait and a landscape image"


def test_occluded_pixels_are_not_covisible():
    """A wall between camera 1 and part of the ground: the hidden ground is not in box0."""
    ground = Primitive("plane", (60.0, 60.0, 0.0), (0.0, 0.0, 0.0))
    wall = Primitive("box", (3.0, 0.3, 3.0), (1.5, -2.0, 1.5))
    T0 = look_at(np.array([0.0, -0.5, 12.0]), np.array([0.0, 0.0, 0.0]), up=(0.0, 1.0, 0.0))
    T1 = look_at(np.array([2.0, -7.0, 2.0]), np.array([0.0, 0.0, 0.0]))
    v0 = View("a", None, Camera(intrinsics(200, 150, 60.0), 200, 150), T0)
    v1 = View("b", None, Camera(intrinsics(120, 160, 60.0), 120, 160), T1)
    results = {}
    for name, prims in (("open", [ground]), ("occluded", [ground, wall])):
        renderer = Renderer(World(prims), TextureBank.procedural(1, np.random.default_rng(0), size=16))
        d0, d1 = renderer.depth(v0.camera, v0.cam_from_world), renderer.depth(v1.camera, v1.cam_from_world)
        samples0, samples1 = sample_depth(d0, v0.camera, 1), sample_depth(d1, v1.camera, 1)
        ours = dense_overlap(v0, v1, samples0, samples1, d0, d1, 0.02)
        truth = exact_overlap(renderer, v0, v1)
        results[name] = ours
        assert truth.strict - 0.02 < ours.overlap0 < truth.loose + 0.02
        assert float(box_iou(ours.box0, truth.box)) > 0.97
    assert results["occluded"].overlap0 < results["open"].overlap0 - 0.02


def test_every_shard_sample_decodes_and_matches_its_record(built):
    out, manifest = built
    records = {r["key"]: r for r in _records(out)}
    seen = set()
    shards = [str(out / s) for info in manifest["splits"].values() for s in info["shards"]]
    for sample in wds.WebDataset(shards, shardshuffle=False, empty_check=False):
        meta = json.loads(sample["meta.json"])
        assert meta == records[sample["__key__"]] and meta["key"] == sample["__key__"]
        for k in "01":
            image = cv2.imdecode(np.frombuffer(sample[f"image{k}.jpg"], np.uint8), cv2.IMREAD_COLOR)
            assert [image.shape[1], image.shape[0]] == meta[f"size{k}"]
            depth = np.load(io.BytesIO(sample[f"depth{k}.npy"]))
            assert depth.dtype == np.float16 and [depth.shape[1], depth.shape[0]] == meta[f"depth_size{k}"]
            x0, y0, x1, y1 = meta[f"box{k}"]
            assert 0 <= x0 < x1 <= meta[f"size{k}"][0] and 0 <= y0 < y1 <= meta[f"size{k}"][1]
        assert 0.1 <= meta["overlap"] <= 0.7 and meta["scale_ratio"] >= 1
        seen.add(sample["__key__"])
    assert seen == set(records)


def test_validation_split_and_summary(built):
    _, manifest = built
    assert manifest["splits"]["val"]["scenes"] == ["synth002"]
    assert manifest["splits"]["train"]["scenes"] == ["synth000", "synth001"]
    assert sum(manifest["strata"].values()) == manifest["pairs"]
    for stats in manifest["scenes"].values():
        assert stats["pairs"] <= 12 and {"read_depth", "score", "write_shards"} <= set(stats["seconds"])


def test_same_seed_byte_identical_and_parallel_equal(dataset, built, tmp_path):
    out, _ = built
    run_build(_config(dataset), tmp_path / "again", workers=2, progress=False)
    assert (tmp_path / "again" / "pairs.jsonl").read_bytes() == (out / "pairs.jsonl").read_bytes()
    for shard in (out / "train").glob("*.tar"):
        assert (tmp_path / "again" / "train" / shard.name).read_bytes() == shard.read_bytes()
    run_build(_config(dataset, seed=1), tmp_path / "other", progress=False)
    assert (tmp_path / "other" / "pairs.jsonl").read_bytes() != (out / "pairs.jsonl").read_bytes()


def test_rerun_is_a_noop_and_other_config_is_refused(dataset, built, tmp_path):
    out = tmp_path / "b"
    shutil.copytree(built[0], out)
    shard = next((out / "train").glob("*.tar"))
    before = shard.stat().st_mtime_ns
    run_build(_config(dataset), out, progress=False)
    assert shard.stat().st_mtime_ns == before
    with pytest.raises(BadInputError, match=r"another configuration.*pairs_per_scene.*--overwrite"):
        run_build(_config(dataset, pairs_per_scene=3), out, progress=False)
    manifest = run_build(_config(dataset, pairs_per_scene=3), out, overwrite=True, progress=False)
    assert all(s["pairs"] <= 3 for s in manifest["scenes"].values())


def test_resume_by_another_version_warns(dataset, built, tmp_path, caplog):
    out = tmp_path / "b"
    shutil.copytree(built[0], out)
    fingerprint = json.loads((out / "build.json").read_text())
    (out / "build.json").write_text(json.dumps({**fingerprint, "version": "0.0.1"}))
    with caplog.at_level(logging.WARNING, logger="datagen"):
        manifest = run_build(_config(dataset), out, progress=False)
    assert "started by datagen 0.0.1" in caplog.text and "--overwrite" in caplog.text
    assert all(stats["version"] == fingerprint["version"] for stats in manifest["scenes"].values())
    assert json.loads((out / "build.json").read_text())["version"] == fingerprint["version"]


def _build_args(dataset, out, pairs_per_scene: int) -> list[str]:
    """``datagen -q build`` of the synthetic test dataset into ``out``."""
    source = ["--source", "synthetic", "--root", str(dataset)]
    return ["-q", "build", *source, "--out", str(out), "--pairs-per-scene", str(pairs_per_scene)]


def test_sigkill_mid_build_then_resume_equals_uninterrupted(dataset, built, tmp_path):
    out = tmp_path / "killed"
    command = [sys.executable, "-m", "datagen.cli.main", *_build_args(dataset, out, 12)]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not list((out / "scenes").glob("*.json")) and time.time() < deadline and process.poll() is None:
        time.sleep(0.02)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert process.returncode == -signal.SIGKILL
    assert not (out / "manifest.json").exists(), "the build finished before it could be killed"
    run_build(_config(dataset), out, progress=False)
    assert (out / "pairs.jsonl").read_bytes() == (built[0] / "pairs.jsonl").read_bytes()
    for split in ("train", "val"):
        names = sorted(p.name for p in (out / split).iterdir())
        assert names == sorted(p.name for p in (built[0] / split).iterdir())
        for name in names:
            assert (out / split / name).read_bytes() == (built[0] / split / name).read_bytes()
    assert not (out / ".work").exists() or not any((out / ".work").iterdir())


def _as_megadepth(dataset, dest, names):
    """The synthetic dataset with its scenes renamed (e.g. to MegaDepth ids) and read as MegaDepth."""
    for old, new in names.items():
        for parent in ("Undistorted_SfM", "phoenix/S6/zl548/MegaDepth_v1"):
            shutil.copytree(dataset / parent / old, dest / parent / new)
    return dest


def test_imc2021_scenes_never_reach_train(dataset, tmp_path):
    root = _as_megadepth(dataset, tmp_path / "md", {"synth000": "0008", "synth001": "0015", "synth002": "0100"})
    manifest = run_build(
        BuildSettings(source="megadepth", root=str(root), pairs_per_scene=5), tmp_path / "out", progress=False
    )
    assert manifest["excluded_scenes"] == ["0008"]
    assert manifest["splits"]["train"]["scenes"] == ["0100"] and manifest["splits"]["val"]["scenes"] == ["0015"]
    assert not any(r["scene"] == "0008" for r in _records(tmp_path / "out"))
    assert not list((tmp_path / "out").rglob("0008*.tar"))
    assert manifest["config"]["exclude"] == "imc2021"


def test_bad_views_are_skipped_and_counted_not_the_scene(dataset, tmp_path):
    root = _as_megadepth(dataset, tmp_path / "md", {"synth000": "0100"})
    images = sorted((root / "Undistorted_SfM" / "0100" / "images").iterdir())
    data = images[0].read_bytes()
    images[0].write_bytes(data[: len(data) // 2])
    depths = sorted((root / "phoenix/S6/zl548/MegaDepth_v1/0100/dense0/depths").iterdir())
    write_depth_h5(depths[1], np.ones((10, 10), np.float32))  # an ordinal mask of the wrong size
    manifest = run_build(
        BuildSettings(source="megadepth", root=str(root), pairs_per_scene=0), tmp_path / "out", progress=False
    )
    stats = manifest["scenes"]["0100"]
    assert stats["pairs"] > 0 and stats["bad_views"] == 2
    assert stats["pairs_skipped"].get("truncated-jpeg", 0) >= 1
    assert stats["pairs_skipped"].get("depth-size-mismatch", 0) >= 1
    used = {r["image0"] for r in _records(tmp_path / "out")} | {r["image1"] for r in _records(tmp_path / "out")}
    assert not any(images[0].name in u or depths[1].stem in u for u in used)


def test_stored_depth_recomputes_the_labels(dataset, tmp_path):
    """What training does after a resize: boxes from the stored (reduced) depth and K agree with the record."""
    run_build(_config(dataset, max_size=200, depth_size=120, scenes=["synth000"]), tmp_path / "out", progress=False)
    ious = []
    for sample in wds.WebDataset(str(next((tmp_path / "out" / "train").glob("*.tar"))), shardshuffle=False):
        meta = json.loads(sample["meta.json"])
        assert max(meta["size0"]) <= 200 and max(meta["size1"]) <= 200
        views, depths, samples = [], [], []
        for k in "01":
            depth = np.load(io.BytesIO(sample[f"depth{k}.npy"])).astype(np.float32) * meta[f"depth_unit{k}"]
            (w, h), (wd, hd) = meta[f"size{k}"], meta[f"depth_size{k}"]
            K = np.diag([wd / w, hd / h, 1.0]) @ np.array(meta[f"K{k}"])
            T = np.eye(4) if k == "0" else np.array(meta["T_0to1"])
            views.append(View(k, None, Camera(K, wd, hd), Pose(T)))
            depths.append(depth)
            samples.append(sample_depth(depth, views[-1].camera, 1))
        o = dense_overlap(views[0], views[1], samples[0], samples[1], depths[0], depths[1], meta["depth_tolerance"])
        for k, box in (("0", o.box0), ("1", o.box1)):
            (w, h), (wd, hd) = meta[f"size{k}"], meta[f"depth_size{k}"]
            ious.append(float(box_iou(box * np.array([w / wd, h / hd] * 2), np.array(meta[f"box{k}"]))))
    assert np.mean(ious) > 0.95


def test_sparse_ground_truth_without_depth(dataset, tmp_path):
    """A COLMAP workspace without dense depth: boxes and overlaps from covisible sparse points."""
    ws = tmp_path / "ws"
    (ws / "sparse").mkdir(parents=True)
    pycolmap.Reconstruction(dataset / "Undistorted_SfM/synth000/sparse").write_text(ws / "sparse")
    shutil.copytree(dataset / "Undistorted_SfM/synth000/images", ws / "images")
    manifest = run_build(
        BuildSettings(source="colmap", root=str(ws), pairs_per_scene=0), tmp_path / "out", progress=False
    )
    records = _records(tmp_path / "out")
    assert manifest["scenes"]["ws"]["gt"] == "sparse" and records
    assert all(r["gt"] == "sparse" and r["depth_size0"] is None for r in records)
    dense = {
        (r["image0"].split("/")[-1], r["image1"].split("/")[-1]): r
        for r in _records(_dense_all(dataset, tmp_path / "dense"))
    }
    pairs = [(r, dense.get((r["image0"].split("/")[-1], r["image1"].split("/")[-1]))) for r in records]
    ious = [float(box_iou(np.array(s["box0"]), np.array(d["box0"]))) for s, d in pairs if d]
    assert ious and np.median(ious) > 0.6  # sparse points underestimate, but land on the same region


def _dense_all(dataset, out):
    run_build(
        BuildSettings(
            source="megadepth",
            root=str(dataset),
            scenes=["synth000"],
            pairs_per_scene=0,
            min_overlap=0.0,
            max_overlap=1.0,
            exclude="none",
        ),
        out,
        progress=False,
    )
    return out


def test_frustum_fallback_without_sparse_points(dataset, tmp_path):
    """A scene_info file without observations (LoFTR style): candidates from the frustum test."""
    scene = open_source("megadepth", dataset).load_scene("synth000")
    root = tmp_path / "md"
    shutil.copytree(dataset / "Undistorted_SfM/synth000/images", root / "Undistorted_SfM/s/images")
    shutil.copytree(dataset / "phoenix/S6/zl548/MegaDepth_v1/synth000/dense0/depths", root / "depth_undistorted/s")
    (root / "scene_info").mkdir()
    fields = {
        "image_paths": [f"Undistorted_SfM/s/images/{v.name}" for v in scene.views],
        "depth_paths": [f"depth_undistorted/s/{v.name[:-4]}.h5" for v in scene.views],
        "intrinsics": [v.camera.K for v in scene.views],
        "poses": [v.cam_from_world.matrix for v in scene.views],
    }
    np.savez(root / "scene_info/s.npz", **{k: np.array([*v, 0], dtype=object)[:-1] for k, v in fields.items()})
    config = BuildSettings(
        source="megadepth", root=str(root), source_options={"trust_pickle": True}, pairs_per_scene=0, val_scenes=[]
    )
    manifest = run_build(config, tmp_path / "out", progress=False)
    assert manifest["scenes"]["s"]["candidate_method"] == "frustum" and manifest["pairs"] > 5
    # The labels do not depend on how candidates were found: every pair the covisible points also find has the
    # same overlaps and boxes (both from the depth maps).
    reference = replace(config, root=str(dataset), scenes=["synth000"], source_options={})
    run_build(reference, tmp_path / "covisible", progress=False)

    def labels(out: Path) -> dict:
        records = [json.loads(line) for line in (out / "pairs.jsonl").read_text().splitlines()]
        fields = ("overlap0", "overlap1", "box0", "box1")
        return {(Path(r["image0"]).name, Path(r["image1"]).name): [r[f] for f in fields] for r in records}

    frustum, covisible = labels(tmp_path / "out"), labels(tmp_path / "covisible")
    common = sorted(set(frustum) & set(covisible))
    assert len(common) >= len(covisible) // 2, (len(common), len(covisible))
    for pair in common:
        np.testing.assert_allclose(np.hstack(frustum[pair]), np.hstack(covisible[pair]), rtol=1e-5, err_msg=str(pair))


def test_cli_build_show_stats(dataset, tmp_path, capsys):
    out = tmp_path / "out"
    assert main([*_build_args(dataset, out, 6), "--workers", "2"]) == 0
    printed = capsys.readouterr().out
    assert "pairs per scale-ratio stratum" in printed and "synth001" in printed
    assert main(["show", str(out), "--n", "3"]) == 0 and (out / "show.png").stat().st_size > 1000
    assert capsys.readouterr().out.strip() == f"3 pairs drawn to {out / 'show.png'}"
    pairs = json.loads((out / "manifest.json").read_text())["pairs"]
    assert main(["show", str(out), "--n", str(pairs + 10)]) == 0  # what there is, and says so
    assert capsys.readouterr().out.strip() == f"{pairs} pairs drawn to {out / 'show.png'}"
    assert main(["show", str(out), "--n", "0"]) == 2 and "--n must be at least 1" in capsys.readouterr().err
    assert main(["stats", str(out)]) == 0 and (out / "stats.png").is_file()
    assert "overlap scale ratio" in capsys.readouterr().out
    assert main(["stats", str(tmp_path / "nothing")]) == 2


def test_bad_overlap_range_is_one_clear_error_before_any_scene_is_read(tmp_path):
    config = BuildSettings(source="synthetic", root=str(tmp_path / "never_rendered"), min_overlap=0.8, max_overlap=0.5)
    with pytest.raises(BadInputError, match="min_overlap < max_overlap") as err:
        run_build(config, tmp_path / "out", progress=False)
    assert err.value.reason == "bad-config" and not (tmp_path / "never_rendered").exists()


def test_scene_ids_that_would_share_sample_keys_are_refused(dataset, tmp_path):
    for name in ("s.1", "s_1"):
        (tmp_path / "many" / name / "sparse").mkdir(parents=True)
        pycolmap.Reconstruction(dataset / "Undistorted_SfM/synth000/sparse").write_binary(
            tmp_path / "many" / name / "sparse"
        )
    with pytest.raises(BadInputError, match=r"s\.1 and s_1 would share sample keys.*--scenes") as err:
        run_build(BuildSettings(source="colmap", root=str(tmp_path / "many")), tmp_path / "out", progress=False)
    assert err.value.reason == "key-clash" and not (tmp_path / "out").exists()


def test_records_of_a_folder_of_workspaces_name_the_workspace(dataset, tmp_path):
    ws = tmp_path / "many" / "ws"
    (ws / "sparse").mkdir(parents=True)
    pycolmap.Reconstruction(dataset / "Undistorted_SfM/synth000/sparse").write_binary(ws / "sparse")
    shutil.copytree(dataset / "Undistorted_SfM/synth000/images", ws / "images")
    run_build(
        BuildSettings(source="colmap", root=str(tmp_path / "many"), pairs_per_scene=4), tmp_path / "out", progress=False
    )
    records = _records(tmp_path / "out")
    assert records and all(r["image0"].startswith("ws/images/") for r in records)
    assert all((tmp_path / "many" / r["image1"]).is_file() for r in records)


def test_a_truncated_images_bin_fails_its_scene_only(dataset, tmp_path):
    """pycolmap reads a truncated images.bin past its end (an IndexError, a huge allocation, or a loop
    without end): the binary layout is checked first, so the scene is one counted failure naming the file,
    and the other scene is built."""
    for name in ("bad", "good"):
        ws = tmp_path / "many" / name
        (ws / "sparse").mkdir(parents=True)
        pycolmap.Reconstruction(dataset / "Undistorted_SfM/synth000/sparse").write_binary(ws / "sparse")
        shutil.copytree(dataset / "Undistorted_SfM/synth000/images", ws / "images")
    images_bin = tmp_path / "many" / "bad" / "sparse" / "images.bin"
    images_bin.write_bytes(images_bin.read_bytes()[: images_bin.stat().st_size // 2])
    with pytest.raises(BadInputError, match=r"bad/sparse/images\.bin: truncated or corrupt COLMAP model file") as err:
        open_source("colmap", tmp_path / "many").load_scene("bad")
    assert err.value.reason == "bad-model"
    config = BuildSettings(source="colmap", root=str(tmp_path / "many"), pairs_per_scene=4, val_scenes=[])
    manifest = run_build(config, tmp_path / "out", progress=False)
    assert manifest["skipped_scenes"] == {"bad": "bad-model"} and list(manifest["scenes"]) == ["good"]
    assert manifest["pairs"] > 0


def test_images_outside_the_workspace(synthetic_root, tmp_path):
    """``--image-dir /absolute/folder`` (documented): records name such images by absolute path."""
    ws = tmp_path / "ws"
    (ws / "sparse").mkdir(parents=True)
    pycolmap.Reconstruction(synthetic_root / "Undistorted_SfM/synth000/sparse").write_binary(ws / "sparse")
    images = shutil.copytree(synthetic_root / "Undistorted_SfM/synth000/images", tmp_path / "elsewhere")
    config = BuildSettings(
        source="colmap", root=str(ws), source_options={"image_dir": str(images)}, min_overlap=0.0, max_overlap=1.0
    )
    manifest = run_build(config, tmp_path / "out", progress=False)
    records = _records(tmp_path / "out")
    assert manifest["pairs"] == len(records) > 0
    assert all((images / r["image0"]).is_file() and r["image0"].startswith(str(images)) for r in records)
