"""Output folders: never overwrite a user's results by accident."""

from __future__ import annotations

import shutil
from pathlib import Path

# Everything any sadnet-sfm command writes at the top of its output folder. With
# ``overwrite=True`` only these are removed; anything else in the folder is kept.
PRODUCTS = (
    "database.db", "database.db-shm", "database.db-wal", "sparse", "points.ply", "points.glb",
    "report.json", "config.json", "pairs.txt", "comparison.md", "scene", "object", "baseline",
    "baseline_masked", "warped_ir.png", "fused.png", "matches.png", "results.json", "results.md",
    "pairs", "colmap_masks", "export", "viewer.html", "mesh.ply", "mesh.glb",
    "features.h5", "matches.h5", "matches.parts", "database_verified.db", "stages.json",
    "features.h5.tmp", "matches.h5.tmp", "database.db.tmp", "database_verified.db.tmp",
    "stages.json.tmp", ".mapping_tmp", "database_guided.db",
)


def prepare_output_dir(out_dir: Path | str, overwrite: bool = False) -> Path:
    """Create ``out_dir``; refuse a non-empty one unless ``overwrite`` is set.

    With ``overwrite`` the previous products of this tool (``PRODUCTS``) are deleted so
    that a stale database or model cannot leak into the new run; other files stay.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise FileExistsError(f"output path {out_dir} exists and is not a folder; "
                              "choose another --out")
    if out_dir.is_dir() and any(out_dir.iterdir()):
        if not overwrite:
            raise FileExistsError(
                f"output folder {out_dir} is not empty; pass --overwrite to replace the "
                "previous results there, or choose another --out")
        for name in PRODUCTS:
            path = out_dir / name
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path)
            elif path.exists() or path.is_symlink():
                path.unlink()
    out_dir.mkdir(parents=True, exist_ok=True)
    return out_dir
