"""The lite network's parts: correspondence evidence, padding invariance, photo split, planar worlds,
homography ground truth and the matches baseline."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
from matching_pairs import render_scale_pair, zoom_pair

from datagen.synth.cameras import planar_cameras
from datagen.synth.photos import HELDOUT_MODULUS, is_heldout, photo_files
from datagen.synth.render import Renderer
from datagen.synth.textures import TextureBank
from datagen.synth.world import planar_world
from oetr.cli.main import main
from oetr.geometry.boxes import box_iou
from oetr.geometry.cameras import PairGeometry, Pose
from oetr.geometry.homography import from_centre_convention, homography_boxes, to_centre_convention
from oetr.geometry.visibility import depth_overlap
from oetr.guidance.first_pass import MatchesOverlap
from oetr.model import OETR, PRESETS
from oetr.model.evidence import CELL, MatchEvidence
from oetr.model.inference import normalize_image, pad_batch, prepare_image


def iou(a, b) -> float:
    return float(box_iou(np.asarray(a, float)[None], np.asarray(b, float)[None])[0])


def test_evidence_holds_the_true_partner_position_and_zoom():
    """Image 0 is a texture shrunk 2x, image 1 a window of it: each inlier cell of image 1 names where
    its match lies in image 0 (x0 = (x1 + offset) / 2) and a scale ratio of 1/2."""
    image0, image1, offset = zoom_pair(factor=2)
    ev0, ev1 = MatchEvidence()(image0, image1)
    assert ev0.shape == (6, 40, 40) and ev1.shape == (6, 30, 40)
    cells = torch.nonzero(ev1[0] > 0)
    assert len(cells) > 30
    centre1 = (cells.flip(1).numpy() + 0.5) * CELL  # (x, y) of the inlier cells of image 1
    partner = ev1[1:3, cells[:, 0], cells[:, 1]].T.numpy() * image0.shape[1::-1]
    assert np.median(np.linalg.norm(partner - (centre1 + offset) / 2, axis=1)) < CELL / 2 + 1
    assert np.median(ev1[3, cells[:, 0], cells[:, 1]].numpy()) == pytest.approx(np.log(0.5), abs=0.15)
    assert np.median(ev1[4, cells[:, 0], cells[:, 1]].numpy()) > 0.95  # no rotation: cos 1
    assert (ev0[0] > 0).sum() > 30


def test_evidence_of_unrelated_images_is_empty():
    rng = np.random.default_rng(0)
    noise0, noise1 = (rng.integers(0, 256, (160, 200, 3), dtype=np.uint8) for _ in range(2))
    ev0, ev1 = MatchEvidence()(noise0, noise1)
    assert ev0[0].sum() < 10 and ev1[0].sum() < 10  # MAGSAC may keep a handful of chance matches


@pytest.fixture(scope="module")
def lite() -> OETR:
    torch.manual_seed(0)
    model = OETR("lite")
    model.load_backbone_weights()
    return model.eval()


def test_lite_padded_images_give_the_unpadded_boxes(lite):
    """A rendered pair (real correspondences, so real evidence) padded into a batch beside a larger
    image gives the boxes of the pair alone."""
    pair = render_scale_pair(seed=2, distance_ratio=2.0, size=(224, 160))
    x0, x1 = normalize_image(pair.image0), normalize_image(pair.image1)
    other = torch.randn(3, 256, 192)
    batch0, mask0 = pad_batch([x0, other])
    batch1, mask1 = pad_batch([x1, other])
    with torch.no_grad():
        alone = lite(x0[None], x1[None])
        padded = lite(batch0, batch1, mask0, mask1)
        evidence = lite._evidence_maps(x0[None], None, x1[None], None, (20, 28), (20, 28))
    assert evidence[0][0, 0].sum() >= 8  # cells holding inliers: the evidence path is exercised
    for k in "01":
        torch.testing.assert_close(padded[f"box{k}"][0], alone[f"box{k}"][0], atol=1e-3, rtol=1e-4)


def test_lite_uses_evidence_given_by_the_loader(lite):
    pair = render_scale_pair(seed=3, distance_ratio=2.0, size=(192, 160))
    x0, x1 = normalize_image(pair.image0)[None], normalize_image(pair.image1)[None]
    with torch.no_grad():
        computed = lite(x0, x1)
        ev0, ev1 = lite._evidence_maps(x0, None, x1, None, (20, 24), (20, 24))
        given = lite(x0, x1, evidence0=ev0, evidence1=ev1)
        with pytest.raises(ValueError, match="evidence0 must be"):
            lite(x0, x1, evidence0=ev0[..., :-1], evidence1=ev1)
    torch.testing.assert_close(given["box0"], computed["box0"])


def test_predict_takes_the_evidence_of_the_pixels_it_gives_the_network(lite):
    """``predict`` computes the evidence from its resized uint8 pixels, beside the normalisation; ``forward``
    recovers them from the normalised tensors: the same pixels, so the same boxes."""
    pair = render_scale_pair(seed=4, distance_ratio=2.0, size=(480, 360))
    boxes = lite.predict(pair.image0, pair.image1, long_side=256)
    p0, p1 = (prepare_image(im, 256, lite.stride, pad=False) for im in (pair.image0, pair.image1))
    with torch.inference_mode():
        out = lite(p0.tensor[None], p1.tensor[None], swapped=False)
        evidence = lite._evidence_maps(p0.tensor[None], None, p1.tensor[None], None, (24, 32), (24, 32))
    assert evidence[0][0, 0].sum() >= 8  # cells holding inliers: the evidence is not empty
    np.testing.assert_allclose(boxes["box0"], p0.to_original(out["box0"][0].numpy()), atol=1e-3)
    np.testing.assert_allclose(boxes["box1"], p1.to_original(out["box1"][0].numpy()), atol=1e-3)


def test_photo_split_is_stable_and_about_a_fifth(tmp_path):
    names = [f"{i:06d}.jpg" for i in range(2000)]
    share = np.mean([is_heldout(n) for n in names])
    assert abs(share - 1 / HELDOUT_MODULUS) < 0.03
    # Pinned: a change of the split would move held-out photos into training without anyone noticing.
    assert [n for n in names[:20] if is_heldout(n)] == [f"0000{i:02d}.jpg" for i in (1, 6, 8, 13, 15, 17, 19)]
    for n in names[:20]:
        (tmp_path / n).write_bytes(b"")
    train, heldout = photo_files(tmp_path, "train"), photo_files(tmp_path, "heldout")
    assert not set(train) & set(heldout) and len(train) + len(heldout) == 20
    with pytest.raises(ValueError, match="unknown photo split"):
        photo_files(tmp_path, "test")


def plane_homography(K0, T0, K1, T1) -> np.ndarray:
    """Homography of the plane ``y = 0`` (world) from view 0 to view 1: ``K1 (R + t n^T / d) K0^-1``."""
    n0 = T0[:3, :3] @ np.array([0.0, -1.0, 0.0])  # plane normal in camera 0
    d = n0 @ T0[:3, 3]  # the plane is n0 . X = d in camera 0
    T = (Pose(T1) @ Pose(T0).inv()).matrix
    return K1 @ (T[:3, :3] + np.outer(T[:3, 3], n0) / d) @ np.linalg.inv(K0)


def test_planar_world_views_are_related_by_the_plane_homography():
    """Rendered depth -> the package's ground-truth boxes = the boxes of the exact plane homography."""
    rng = np.random.default_rng(4)
    textures = TextureBank.procedural(1, rng, size=256)
    world = planar_world(256)
    renderer = Renderer(world, textures)
    ious, checked = [], 0
    while checked < 3:
        (cam0, pose0), (cam1, pose1) = planar_cameras(rng, world, 2, long_side=160)
        _, depth0 = renderer.render(cam0, pose0, rng=rng)
        _, depth1 = renderer.render(cam1, pose1, rng=rng)
        if (depth0 == 0).any() or (depth1 == 0).any():
            continue  # a view that sees past the plane: the homography would claim its sky too
        _, _, box0, box1 = depth_overlap(depth0, depth1, PairGeometry.from_views(cam0, pose0, cam1, pose1), 0.02)
        H = plane_homography(cam0.K, pose0.matrix, cam1.K, pose1.matrix)
        h0, h1 = homography_boxes(H, cam0.size, cam1.size)
        if box0 is None or h0 is None:
            assert box0 is None and h0 is None
            continue
        ious += [iou(box0, h0), iou(box1, h1)]
        checked += 1
    assert min(ious) > 0.97


def test_homography_boxes_of_a_zoom():
    """Image 1 = 2x zoom on the window [40, 30, 140, 105] of a 200 x 150 image 0."""
    H = np.array([[2.0, 0, -80], [0, 2, -60], [0, 0, 1]])
    box0, box1 = homography_boxes(H, (200, 150), (200, 150))
    np.testing.assert_array_equal(box0, [40, 30, 140, 105])
    np.testing.assert_array_equal(box1, [0, 0, 200, 150])
    assert homography_boxes(np.array([[1.0, 0, 500], [0, 1, 0], [0, 0, 1]]), (200, 150), (200, 150)) == (None, None)


def test_homography_pixel_conventions():
    """A 2x zoom about the origin: OpenCV's centre (0, 0) is COLMAP's (0.5, 0.5), and maps to OpenCV's
    (0, 0) again, COLMAP's (0.5, 0.5); so in corner coordinates x' = 2x - 0.5."""
    H = from_centre_convention(np.diag([2.0, 2.0, 1.0]))
    np.testing.assert_allclose(H, [[2, 0, -0.5], [0, 2, -0.5], [0, 0, 1]])
    np.testing.assert_allclose(to_centre_convention(H), np.diag([2.0, 2.0, 1.0]))


def test_matches_baseline_finds_the_zoomed_window():
    image0, image1, offset = zoom_pair(factor=2)
    box0, box1 = MatchesOverlap(long_side=320)(image0, image1)
    truth0 = np.r_[offset, offset + image1.shape[1::-1]] / 2
    assert iou(box0, truth0) > 0.75 and iou(box1, [0, 0, *image1.shape[1::-1]]) > 0.75
    rng = np.random.default_rng(1)
    noise = [rng.integers(0, 256, (120, 160, 3), dtype=np.uint8) for _ in range(2)]
    whole0, _ = MatchesOverlap(min_inliers=30)(*noise)
    np.testing.assert_array_equal(whole0, [0, 0, 160, 120])  # nothing matched: the whole images


def test_matches_baseline_on_a_rendered_pair_is_close_to_the_depth_truth():
    """A 3D scene (parallax: a fundamental matrix) seen from twice the distance; observed IoU 0.83 and
    0.76, against 1.0 and 0.42 for the whole images."""
    pair = render_scale_pair(seed=6, distance_ratio=2.0, size=(480, 360))
    box0, box1 = MatchesOverlap()(pair.image0, pair.image1)
    assert iou(box0, pair.box0) > 0.7 and iou(box1, pair.box1) > 0.6


def test_shipped_model_loads_offline_and_predicts_on_a_synthetic_pair(monkeypatch):
    """The weights inside the package, no wheel and no network: loading must not look anywhere else."""
    import socket

    def no_network(*args, **kwargs):
        raise AssertionError("the shipped model must not touch the network")

    def no_wheels(name):
        raise AssertionError(f"the shipped model must not need the {name} wheel")

    monkeypatch.setattr(socket.socket, "connect", no_network)
    monkeypatch.setattr("oetr.utils.wheels.importlib.metadata.distribution", no_wheels)
    model = OETR.pretrained()
    assert model.conf == PRESETS["lite"] and not model.training
    pair = render_scale_pair(seed=6, distance_ratio=2.5, size=(480, 360))
    boxes = model.predict(pair.image0, pair.image1)
    for k, image in enumerate((pair.image0, pair.image1)):
        box = boxes[f"box{k}"]
        assert 0 <= box[0] < box[2] <= image.shape[1] and 0 <= box[1] < box[3] <= image.shape[0]
    # Observed: IoU 0.8 / 0.9 with the depth truth; far better than the whole image for the far view.
    assert iou(boxes["box0"], pair.box0) > 0.5 and iou(boxes["box1"], pair.box1) > 0.5


def test_predict_without_a_checkpoint_uses_the_shipped_model(tmp_path, capsys):
    pair = render_scale_pair(seed=6, distance_ratio=2.5, size=(480, 360))
    paths = [tmp_path / "a.png", tmp_path / "b.png"]
    for path, image in zip(paths, (pair.image0, pair.image1), strict=True):
        cv2.imwrite(str(path), image[..., ::-1])
    assert main(["predict", *map(str, paths)]) == 0
    printed = json.loads(capsys.readouterr().out)
    expected = OETR.pretrained().predict(pair.image0, pair.image1)
    for k in "01":
        np.testing.assert_allclose(printed[f"box{k}"], expected[f"box{k}"], atol=0.01)


def test_shipped_weights_are_a_plain_state_dict_under_25_mb():
    from oetr.model.oetr import SHIPPED_WEIGHTS

    assert SHIPPED_WEIGHTS.stat().st_size < 25e6
    checkpoint = torch.load(SHIPPED_WEIGHTS, map_location="cpu", weights_only=True)
    assert set(checkpoint) == {"format", "oetr_config", "state_dict"}
    assert all(isinstance(v, torch.Tensor) for v in checkpoint["state_dict"].values())
