"""The numbered fields of a pairs file's lines, whatever its format (:mod:`oetr.utils.text_fields`)."""

from __future__ import annotations

import pytest

from oetr.utils.text_fields import pairs_file_fields


def test_blank_and_comment_lines_are_skipped_and_numbers_kept(tmp_path):
    path = tmp_path / "pairs.txt"
    path.write_text("# name0 name1\na.png b.png\n\n   \n  # indented comment\nb.png\tc.png 1 2\n")
    assert pairs_file_fields(path) == [(2, ["a.png", "b.png"]), (6, ["b.png", "c.png", "1", "2"])]


class _InputError(ValueError):
    pass


@pytest.mark.parametrize("content", [None, b"\xff\xfe\x00bad"])
def test_unreadable_files_raise_the_callers_error(tmp_path, content):
    path = tmp_path / "pairs.txt"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(_InputError, match=r"pairs\.txt: cannot read the pairs file \("):
        pairs_file_fields(path, _InputError)
