"""Commands that write into a reconstruct folder keep what an earlier run wrote there."""

from __future__ import annotations

import pytest

from sadnet_sfm.cli import main


@pytest.mark.parametrize("command, earlier", [("viz", "viewer.html"), ("mesh", "mesh.ply"),
                                              ("mesh", "mesh_views.jpg")])
def test_earlier_outputs_are_kept_without_overwrite(tmp_path, capsys, command, earlier):
    (tmp_path / earlier).write_text("earlier")
    assert main([command, str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert earlier in err and "--overwrite" in err
    assert (tmp_path / earlier).read_text() == "earlier"
    # with --overwrite the command goes on (and fails here only for want of a model)
    assert main([command, str(tmp_path), "--overwrite"]) != 0
    assert "--overwrite" not in capsys.readouterr().err
