"""``oetr box-report``, the box report as a subcommand of ``oetr``: a bad checkpoint is one line, exit status 2."""

from __future__ import annotations

from oetr.cli.main import main


def test_box_report_missing_checkpoint_is_one_line(tmp_path, capsys):
    missing = tmp_path / "missing.ckpt"
    code = main(["box-report", "--checkpoint", str(missing), "--shards", str(tmp_path), "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error: ") and str(missing) in err and err.count("\n") == 1
    assert not (tmp_path / "r").exists()
