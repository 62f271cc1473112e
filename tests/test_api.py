"""The public API at the package's top level."""

from __future__ import annotations

import subprocess
import sys

import pytest

import sadnet_sfm


def test_top_level_api_names_resolve() -> None:
    from sadnet_sfm.sfm.pipeline import reconstruct

    assert sadnet_sfm.reconstruct is reconstruct
    for name in sadnet_sfm.__all__:
        assert getattr(sadnet_sfm, name) is not None, name
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        sadnet_sfm.nope  # noqa: B018


def test_import_is_light() -> None:
    code = "import sys, sadnet_sfm; print('torch' in sys.modules, 'pycolmap' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["False", "False"]
