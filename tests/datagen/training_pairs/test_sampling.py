"""Pair sampling and splits against hand-worked cases."""

from __future__ import annotations

import numpy as np
import pytest

from datagen.sources import SOURCES
from datagen.training_pairs.sampling import balanced_sample, overlap_edges, scene_rng
from datagen.training_pairs.splits import assign_splits

# glue-factory's clean lists, as the design notes give them.
GLUE_FACTORY_TEST = "0008 0019 0021 0024 0025 0032 0063 1589"
GLUE_FACTORY_DROPPED = (
    "0000 0002 0011 0020 0033 0050 0092 0103 0105 0121 0133 0143 0168 0176 0177 0178 0209 0229 0265 "
    "0349 0366 0412 0430 0443 0474 0494 0860 1001 4541 5014 5015 5016"
)


def test_balanced_sample_water_fills_sparse_bins():
    edges = np.array([0.0, 0.5, 1.0])
    values = np.array([0.1] * 2 + [0.9] * 10 + [1.5])  # 1.5 is out of range
    picked = balanced_sample(values, 6, edges, np.random.default_rng(0))
    # Quota 3 + 3, but the low bin has only 2: it gives its spare one to the high bin.
    assert len(picked) == 6
    assert (values[picked] == 0.1).sum() == 2 and (values[picked] == 0.9).sum() == 4
    assert 12 not in picked


def test_balanced_sample_takes_everything_when_short():
    values = np.array([0.2, 0.3, 0.8])
    assert balanced_sample(values, 10, np.array([0.0, 0.5, 1.0]), np.random.default_rng(0)).tolist() == [0, 1, 2]


def test_balanced_sample_edges_inclusive_at_both_ends():
    values = np.array([0.1, 0.7, 0.0999, 0.7001])
    picked = balanced_sample(values, 10, overlap_edges(0.1, 0.7, 6), np.random.default_rng(0))
    assert picked.tolist() == [0, 1]


def test_scene_rng_is_stable_and_distinct():
    a = scene_rng(0, "0015", "sample").integers(1 << 30, size=4)
    b = scene_rng(0, "0015", "sample").integers(1 << 30, size=4)
    c = scene_rng(0, "0022", "sample").integers(1 << 30, size=4)
    assert (a == b).all() and not (a == c).all()


def test_overlap_edges_validation():
    with pytest.raises(ValueError):
        overlap_edges(0.7, 0.1, 6)
    with pytest.raises(ValueError, match="bin"):
        overlap_edges(0.1, 0.7, 0)


def test_splits():
    scenes = ["0008", "0015", "0022", "0100", "0101"]
    splits = assign_splits(scenes, "imc2021", SOURCES["megadepth"].val_scenes(scenes))
    assert splits == {"0008": "excluded", "0015": "val", "0022": "val", "0100": "train", "0101": "train"}
    assert assign_splits(scenes, "none", [])["0008"] == "train"
    with pytest.raises(ValueError, match="0008"):
        assign_splits(scenes, "imc2021", ["0008"])
    with pytest.raises(ValueError, match="unknown exclusion"):
        assign_splits(scenes, "imc2030", [])
    assert SOURCES["synthetic"].val_scenes(["synth000", "synth001"]) == ["synth001"]
    assert SOURCES["synthetic"].val_scenes(["synth000"]) == SOURCES["colmap"].val_scenes(["a", "b"]) == []


def test_imc2021_exclusion_drops_glue_factorys_test_and_dropped_scenes():
    """Every MegaDepth scene that overlaps IMC2021 / PhotoTourism (glue-factory's lists, as in the design
    notes) is excluded, under its own id or a LoFTR scene_info name; the scenes around them are not."""
    test, dropped = GLUE_FACTORY_TEST.split(), GLUE_FACTORY_DROPPED.split()
    kept = ["0001", "0015", "0022", "0100", "1590", "5017"]
    scenes = test + dropped + [f"{s}_0.1_0.3" for s in test] + kept
    splits = assign_splits(scenes, "imc2021", SOURCES["megadepth"].val_scenes(scenes))
    assert sorted(s for s, split in splits.items() if split == "excluded") == sorted(scenes[: -len(kept)])
    assert [splits[s] for s in kept] == ["train", "val", "val", "train", "train", "train"]
    assert set(assign_splits(scenes, "none", [kept[1]]).values()) == {"train", "val"}  # nothing excluded


def test_splits_match_loftr_scene_info_names():
    """LoFTR names its scene_info files ``<scene>_<lo>_<hi>.npz``: 0008's must not reach train."""
    scenes = ["0008_0.1_0.3", "0008_0.3_0.5", "0015_0.1_0.3", "0100_0.1_0.3", "00081", "synth000"]
    splits = assign_splits(scenes, "imc2021", SOURCES["megadepth"].val_scenes(scenes))
    assert splits == {
        "0008_0.1_0.3": "excluded",
        "0008_0.3_0.5": "excluded",
        "0015_0.1_0.3": "val",
        "0100_0.1_0.3": "train",
        "00081": "train",
        "synth000": "train",
    }
    assert assign_splits(["0008.0"], "imc2021", [])["0008.0"] == "excluded"
    with pytest.raises(ValueError, match=r"0008_0\.1_0\.3"):
        assign_splits(scenes, "imc2021", ["0008_0.1_0.3"])
