"""On-disk cache of the two slow inputs of ``segment``: the salient maps and the quick cameras.

``SegmentConfig.cache_dir`` (``sadnet-sfm segment --cache DIR``) keeps them between runs on
the same images, e.g. while trying options. An entry is keyed by the images (names, sizes
in bytes, modification times) and the options that produced it; any change makes a new
entry. Files are ``.npz`` without pickled objects.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from sadnet_sfm.segment.cameras import QuickModel, ViewCamera

logger = logging.getLogger("sadnet_sfm")


def cache_key(images_dir: Path, names: list[str], options: dict[str, Any]) -> str:
    """Hex digest of the images' names, sizes, modification times and ``options``."""
    h = hashlib.sha256()
    for n in names:
        st = (Path(images_dir) / n).stat()
        h.update(f"{n}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    h.update(json.dumps(options, sort_keys=True, default=str).encode())
    return h.hexdigest()[:24]


def load_salient(path: Path, names: list[str]) -> dict[str, np.ndarray] | None:
    """Saliency maps (float32 (H, W)) by image name, or None when absent or incomplete."""
    if not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as z:
        stored = [str(v) for v in z["names"]]
        if stored != list(names):
            return None
        return {n: z[f"map_{i}"].astype(np.float32) for i, n in enumerate(stored)}


def save_salient(path: Path, maps: dict[str, np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"map_{i}": m.astype(np.float16) for i, m in enumerate(maps.values())}
    np.savez_compressed(path, names=np.array(list(maps)), **arrays)


def load_model(path: Path) -> QuickModel | None:
    """The cached quick reconstruction, or None when absent."""
    if not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as z:
        names = [str(v) for v in z["names"]]
        cams = {}
        for i, n in enumerate(names):
            cam = pycolmap.Camera(model=str(z["models"][i]), width=int(z["sizes"][i, 0]),
                                  height=int(z["sizes"][i, 1]), params=z[f"params_{i}"])
            cams[n] = ViewCamera(z["R"][i].copy(), z["t"][i].copy(), cam)
        observed = {n: z[f"obs_{i}"].astype(np.int64) for i, n in enumerate(names)
                    if f"obs_{i}" in z.files}
        error = str(z["error"]) or None
        return QuickModel(cams, z["points"].astype(np.float64), float(z["seconds"]), error,
                          observed)


def save_model(path: Path, model: QuickModel) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    names = list(model.cameras)
    arrays: dict[str, np.ndarray] = {
        "names": np.array(names, dtype=str),
        "models": np.array([c.camera.model.name for c in model.cameras.values()], dtype=str),
        "sizes": np.array([[c.camera.width, c.camera.height]
                           for c in model.cameras.values()], np.int64).reshape(-1, 2),
        "R": np.array([c.R for c in model.cameras.values()]).reshape(-1, 3, 3),
        "t": np.array([c.t for c in model.cameras.values()]).reshape(-1, 3),
        "points": np.asarray(model.points, np.float64).reshape(-1, 3),
        "seconds": np.array(model.seconds),
        "error": np.array(model.error or ""),
    }
    for i, (n, c) in enumerate(model.cameras.items()):
        arrays[f"params_{i}"] = np.asarray(c.camera.params, np.float64)
        if n in model.observed:
            arrays[f"obs_{i}"] = np.asarray(model.observed[n], np.int64)
    np.savez_compressed(path, **arrays)
