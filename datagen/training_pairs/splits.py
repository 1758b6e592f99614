"""Train/val/excluded scene assignment.

MegaDepth scenes that overlap the IMC2021 / PhotoTourism test data must never reach training
(glue-factory's clean lists): ``--exclude imc2021`` drops them, and is the default for MegaDepth.
Validation scenes go to the ``val`` split (each source's defaults: ``datagen.sources.SOURCES``).
Both lists match scenes by their MegaDepth id (:func:`megadepth_id`): a scene named
``0008_0.1_0.3`` or ``0008.0`` (say, a COLMAP folder named after one of LoFTR's scene_info files;
the megadepth source itself reads those as ``0008``) is split as the scene ``0008`` is.
"""

from __future__ import annotations

import re

IMC2021_TEST = ("0008", "0019", "0021", "0024", "0025", "0032", "0063", "1589")
IMC2021_DROPPED = (
    "0000", "0002", "0011", "0020", "0033", "0050", "0092", "0103", "0105", "0121", "0133", "0143", "0168",
    "0176", "0177", "0178", "0209", "0229", "0265", "0349", "0366", "0412", "0430", "0443", "0474", "0494",
    "0860", "1001", "4541", "5014", "5015", "5016",
)  # fmt: skip
EXCLUSION_LISTS = {"imc2021": IMC2021_TEST + IMC2021_DROPPED, "none": ()}


def assign_splits(scene_ids: list[str], exclude: str, val_scenes: list[str]) -> dict[str, str]:
    """``scene -> "train" | "val" | "excluded"`` for every scene id.

    Raises ``ValueError`` for an unknown exclusion list or a validation scene that is excluded.
    """
    if exclude not in EXCLUSION_LISTS:
        raise ValueError(f"unknown exclusion list {exclude!r}; choose one of {', '.join(EXCLUSION_LISTS)}")
    excluded = set(EXCLUSION_LISTS[exclude])
    clash = sorted(v for v in val_scenes if megadepth_id(v) in excluded)
    if clash:
        raise ValueError(f"validation scene(s) {', '.join(clash)} are in the {exclude} exclusion list")
    val = {megadepth_id(v) for v in val_scenes}

    def split(s: str) -> str:
        return "excluded" if megadepth_id(s) in excluded else "val" if megadepth_id(s) in val else "train"

    return {s: split(s) for s in sorted(scene_ids)}


def megadepth_id(scene_id: str) -> str:
    """The MegaDepth scene a scene id names: ``"0008"`` for ``"0008"``, ``"0008_0.1_0.3"`` (LoFTR's
    scene_info names) or ``"0008.0"``; other ids are returned as they are."""
    match = re.fullmatch(r"(\d{4})(?:[._].*)?", scene_id)
    return match.group(1) if match else scene_id
