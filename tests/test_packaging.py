"""Packaging: only ``sadnet_sfm`` is installed (``datasets`` is a name Hugging Face owns),
the package never imports the repository's ``datasets/`` folder, and tests / pipelines
still find that folder from the repository root."""

from __future__ import annotations

import ast
import importlib.metadata
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest
import setuptools

tomllib = pytest.importorskip("tomllib")  # Python >= 3.11

ROOT = Path(__file__).resolve().parents[1]


def _clean_env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}


def test_package_never_imports_the_datasets_folder() -> None:
    offenders = []
    for path in sorted((ROOT / "sadnet_sfm").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            offenders += [f"{path.relative_to(ROOT)}:{node.lineno} {n}" for n in names
                          if n == "datasets" or n.startswith("datasets.")]
    assert not offenders, offenders


def test_pyproject_installs_only_the_package_with_an_spdx_licence() -> None:
    conf = tomllib.loads((ROOT / "pyproject.toml").read_text())
    include = conf["tool"]["setuptools"]["packages"]["find"]["include"]
    found = setuptools.find_packages(str(ROOT), include=include)
    assert {p.split(".")[0] for p in found} == {"sadnet_sfm"}, found
    assert {"sadnet_sfm.scenes", "sadnet_sfm.registration"} <= set(found)
    assert conf["project"]["license"] == "MIT"
    assert conf["project"]["license-files"] == ["LICENSE"]
    assert (ROOT / "LICENSE").is_file()
    assert "setuptools>=77" in conf["build-system"]["requires"]


def test_installed_distribution_provides_only_sadnet_sfm() -> None:
    dist = importlib.metadata.distribution("sadnet_sfm")
    top = (dist.read_text("top_level.txt") or "").split()
    assert top == ["sadnet_sfm"], (
        f"installed top-level packages {top}: reinstall with `pip install -e .` "
        "(or `make setup`) after the pyproject change")


def test_datasets_is_not_importable_outside_the_repository(tmp_path: Path) -> None:
    # -I: no cwd, no PYTHONPATH, no user site; only what the environment installs
    code = ("import importlib.util as u; s = u.find_spec('datasets'); "
            "print(s.origin if s else None)")
    out = subprocess.run([sys.executable, "-I", "-c", code], cwd=tmp_path, env=_clean_env(),
                         capture_output=True, text=True, check=True).stdout.strip()
    assert out == "None" or not Path(out).resolve().is_relative_to(ROOT), out
    # what the package needs of it is inside the package
    assert importlib.util.find_spec("sadnet_sfm.scenes.synthetic") is not None
    assert importlib.util.find_spec("sadnet_sfm.registration.msrs") is not None


def test_pipelines_and_module_runs_find_datasets_from_the_root() -> None:
    # `python pipelines/x.py` puts pipelines/ (not the root) on sys.path: the scripts add it
    script = subprocess.run([sys.executable, "pipelines/bench_segment.py", "--help"],
                            cwd=ROOT, env=_clean_env(), capture_output=True, text=True)
    assert script.returncode == 0, script.stderr
    module = subprocess.run([sys.executable, "-m", "datasets.synthetic", "--help"],
                            cwd=ROOT, env=_clean_env(), capture_output=True, text=True)
    assert module.returncode == 0 and "--num-views" in module.stdout, module.stderr
