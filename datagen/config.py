"""What determines a build's output (:class:`BuildSettings`, saved as ``build.json``), and the
``datagen build`` flags generated from it: one definition of each setting, its default and its help."""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass, field

from oetr.utils.settings_flags import add_setting_flags, setting
from oetr.utils.settings_flags import flag_values as given_flag_values


def _setting(default, help: str, group: str, **argparse_options):
    """A field that is also a ``datagen`` flag (of ``build`` or ``reconstruct``), in ``group``
    (:func:`oetr.utils.settings_flags.setting`)."""
    return setting(default, help, group, **argparse_options)


PAIRS, SPLITS, LABELS = "pairs", "splits", "labels and storage"


@dataclass
class BuildSettings:
    """Everything that determines a build's output (``build.json`` holds it).

    Attributes:
        source, root, source_options, scenes: what to read (see ``datagen.sources``).
        min_overlap, max_overlap, overlap_bins: pairs kept and the bins they are balanced over.
        pairs_per_scene: at most this many pairs per scene (0: no limit).
        candidates_per_pair: dense-score at most this many candidates per pair to keep.
        min_covisible: a candidate pair shares at least this many sparse points.
        seed: master seed (with the scene id, seeds every random choice of the scene).
        exclude: ``"imc2021"`` or ``"none"``; default: imc2021 for MegaDepth, none otherwise.
        val_scenes: scenes of the ``val`` split; default: 0015/0022 (MegaDepth), the last
            scene (synthetic), none (COLMAP).
        max_size: long side of the stored images (never upscaled; ``None`` keeps the size).
        depth_size: long side of the stored depth maps (for exact labels after augmentation).
        stride: labelling grid stride in pixels (``None``: about 200 samples on the long side).
        depth_tolerance: relative depth tolerance of the visibility test.
        min_box: boxes narrower or shorter than this (source pixels) are degenerate.
        jpeg_quality, shard_size: encoding quality, samples per shard.
    """

    source: str
    root: str
    source_options: dict = field(default_factory=dict)
    scenes: list[str] | None = None
    min_overlap: float = _setting(0.1, "lowest pair overlap kept (default 0.1, as the paper)", PAIRS, type=float)
    max_overlap: float = _setting(0.7, "highest pair overlap kept", PAIRS, type=float)
    overlap_bins: int = _setting(6, "bins the kept pairs are balanced over", PAIRS, type=int)
    pairs_per_scene: int = _setting(200, "at most this many pairs per scene (default 200; 0: all)", PAIRS, type=int)
    candidates_per_pair: float = _setting(
        4.0, "dense-score at most this many candidates per pair kept", PAIRS, type=float
    )
    min_covisible: int = _setting(10, "candidates share at least this many sparse points", PAIRS, type=int)
    seed: int = _setting(0, "random seed (default 0); same seed, byte-identical pairs.jsonl", PAIRS, type=int)
    exclude: str | None = _setting(
        None,
        "scene list kept out of every split (default: imc2021 for megadepth, none otherwise)",
        SPLITS,
        choices=["imc2021", "none"],
    )
    val_scenes: list[str] | None = _setting(
        None,
        "validation scenes (default: 0015 0022 for megadepth, the last synthetic scene, none for colmap)",
        SPLITS,
        nargs="*",
        metavar="ID",
    )
    max_size: int | None = _setting(None, "long side of stored images (default: keep)", LABELS, type=int)
    depth_size: int = _setting(256, "long side of stored float16 depth", LABELS, type=int)
    stride: int | None = _setting(
        None, "labelling grid stride in pixels (default: ~200 samples on the long side)", LABELS, type=int
    )
    depth_tolerance: float = _setting(0.02, "relative depth tolerance of visibility", LABELS, type=float)
    min_box: float = _setting(8.0, "boxes smaller than this many pixels are degenerate", LABELS, type=float)
    jpeg_quality: int = _setting(95, "JPEG quality of stored images", LABELS, type=int)
    shard_size: int = _setting(500, "samples per shard", LABELS, type=int)

    def to_json(self) -> dict:
        return json.loads(json.dumps(asdict(self)))


def add_build_arguments(parser: argparse.ArgumentParser, settings: type | None = None) -> None:
    """One ``--flag-name`` per flag field of ``settings`` (default :class:`BuildSettings`), in its group,
    defaulting to ``None`` (unset: the pipeline's value or the field's default applies)."""
    add_setting_flags(parser, settings or BuildSettings, unset=True)


def flag_values(args: argparse.Namespace, settings: type | None = None) -> dict:
    """The flags of ``settings`` (default :class:`BuildSettings`) given on the command line (those not ``None``)."""
    return given_flag_values(args, settings or BuildSettings, unset=True)
