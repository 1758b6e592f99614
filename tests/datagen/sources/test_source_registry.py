"""The sources registry: a new source is one class and one :data:`datagen.sources.SOURCES` entry, and the
``datagen`` command line, the build and its splits follow."""

from __future__ import annotations

import json
import shutil

import pytest

from datagen.cli.main import build_parser, main
from datagen.sources import SOURCES, SourceEntry, SourceOption, open_source
from datagen.sources.megadepth import MegaDepthSource


class NestedSource(MegaDepthSource):
    """A throwaway layout: a MegaDepth-layout dataset in a sub-folder of the root, named by an option."""

    name = "nested"

    def __init__(self, root, inner: str = "data"):
        super().__init__(f"{root}/{inner}")


NESTED = SourceEntry(
    NestedSource,
    "a folder holding a MegaDepth-layout dataset",
    (SourceOption("inner", "the sub-folder that holds the dataset (default data)"),),
    val_scenes=lambda scene_ids: sorted(scene_ids)[:1],
)


@pytest.fixture
def nested(monkeypatch, synthetic_root, tmp_path):
    """The synthetic scenes under ``tmp_path/root/renders``, the ``nested`` source registered."""
    shutil.copytree(synthetic_root, tmp_path / "root" / "renders")
    monkeypatch.setitem(SOURCES, "nested", NESTED)
    return tmp_path / "root"


def test_a_new_source_is_one_entry(nested, tmp_path, capsys):
    assert open_source("nested", nested, inner="renders").scene_ids() == ["synth000", "synth001"]
    help_text = build_parser().parse_args(["inspect", "--source", "nested", "--root", str(nested)])
    assert help_text.source == "nested" and help_text.inner is None
    assert main(["inspect", "--source", "nested", "--root", str(nested), "--inner", "renders"]) == 0
    assert "synth001" in capsys.readouterr().out
    out = tmp_path / "shards"
    argv = ["-q", "build", "--source", "nested", "--root", str(nested), "--inner", "renders", "--out", str(out)]
    assert main([*argv, "--pairs-per-scene", "4", "--max-size", "128", "--depth-size", "64"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["source"] == "nested"
    assert manifest["config"]["source_options"] == {"inner": "renders"}
    assert {split: info["scenes"] for split, info in manifest["splits"].items()} == {
        "train": ["synth001"],
        "val": ["synth000"],  # the entry's split default
    }


def test_an_option_is_read_only_for_its_sources(nested, capsys):
    """``--inner`` belongs to ``nested``: given with another source it is not passed to it, and the help says
    whose it is."""
    assert main(["inspect", "--source", "synthetic", "--root", str(nested / "renders"), "--inner", "x"]) == 0
    with pytest.raises(SystemExit):
        main(["inspect", "--help"])
    assert "nested: the sub-folder that holds the dataset" in capsys.readouterr().out


def test_an_unknown_source_is_named():
    with pytest.raises(ValueError, match="unknown source 'nope'; choose one of megadepth, colmap, synthetic"):
        open_source("nope", ".")
