"""The files ``oetr match`` writes into its output folder, as one commit (:mod:`oetr.utils.output_set`), and the
check that they are one run's: ``summary.json`` records the size and SHA-256 of the two HDF5 files."""

from __future__ import annotations

import json
from pathlib import Path

from oetr.utils.files import file_digest
from oetr.utils.output_set import OutputSet

FEATURES, MATCHES_FILE, SUMMARY = "features.h5", "matches.h5", "summary.json"


def check_outputs(folder: Path) -> None:
    """Refuse ``features.h5`` or ``matches.h5`` of ``folder`` that are not the files its ``summary.json`` was
    written with (sizes and SHA-256 digests); folders without a summary, or with one of before the digests (hloc's,
    older runs), are not checked.

    Raises:
        ValueError: naming the file that differs.
    """
    try:
        outputs = json.loads((folder / SUMMARY).read_text()).get("outputs")
    except (OSError, ValueError, AttributeError):
        return
    for name, recorded in (outputs if isinstance(outputs, dict) else {}).items():
        if name in (FEATURES, MATCHES_FILE) and (folder / name).is_file() and file_digest(folder / name) != recorded:
            raise ValueError(
                f"{folder / name}: not the file {folder / SUMMARY} was written with (another run's?); "
                f"run oetr match --out {folder} again"
            )


def output_set(out: Path) -> OutputSet:
    """The output set of ``out`` (:mod:`oetr.utils.output_set`), its folder made now."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"{out}: cannot create the output folder ({e.strerror or e})") from e
    return OutputSet(out)
