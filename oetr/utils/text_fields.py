"""Pairs files as text, whatever their format: the fields of every line that holds a pair, numbered.

The scaffold that hloc's pairs files (:mod:`oetr.hloc.pair_lists`) and the field's pairs files with ground truth
(:mod:`oetr.eval.ground_truth_files`) are read with alike: fields are separated by white space, blank lines and lines
starting with ``#`` are skipped.
"""

from __future__ import annotations

from pathlib import Path


def pairs_file_fields(path: Path, error: type[ValueError] = ValueError) -> list[tuple[int, list[str]]]:
    """``(line number, fields)`` of every line of the pairs file ``path`` that is not blank or a comment,
    numbers 1-based, in file order.

    Raises:
        error: the file cannot be read, or is not text (``"FILE: cannot read the pairs file (...)"``).
    """
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise error(f"{path}: cannot read the pairs file ({getattr(e, 'strerror', None) or e})") from e
    numbered = ((number, raw.split()) for number, raw in enumerate(text.splitlines(), 1))
    return [(number, fields) for number, fields in numbered if fields and not fields[0].startswith("#")]
