"""hloc's features.h5 / matches.h5 into object-only SfM (``sadnet-sfm import-hloc``).

Keypoints (hloc's convention: original pixels, pixel centres at integers) are kept only
where they fall on the object mask, the matches of the listed pairs re-indexed to them;
then our verification, mapping (with the silhouette model check) and export, as
:func:`sadnet_sfm.sfm.pipeline.reconstruct` does after its matching.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import h5py
import numpy as np

from sadnet_sfm.config import to_dict, write_config
from sadnet_sfm.io.hloc import read_pair_matches
from sadnet_sfm.io.images import camera_for_image, list_images
from sadnet_sfm.io.masks import inside_mask, load_masks
from sadnet_sfm.io.outputs import prepare_output_dir
from sadnet_sfm.matching.pairs import read_pairs_txt, write_pairs_txt
from sadnet_sfm.sfm.config import ReconstructConfig
from sadnet_sfm.sfm.report import Report
from sadnet_sfm.sfm.stages import map_stage, verify_stage

logger = logging.getLogger("sadnet_sfm")


def masked_matches(features_h5: Path, matches_h5: Path, pairs: list[tuple[str, str]],
                   masks: dict[str, np.ndarray]
                   ) -> tuple[dict[str, np.ndarray], dict[tuple[str, str], np.ndarray]]:
    """(keypoints float32 (N, 2) inside each mask, matches int64 (K, 2) between them) from
    hloc's files; an image or pair missing from them raises ValueError naming the file."""
    keypoints, index = {}, {}
    with h5py.File(features_h5, "r") as fd:
        for n, mask in masks.items():
            if n not in fd or "keypoints" not in fd[n]:
                raise ValueError(f"{features_h5} has no keypoints for image {n!r}; extract "
                                 "features for every image of --images")
            kps = np.asarray(fd[n]["keypoints"], np.float32).reshape(-1, 2)
            keep = inside_mask(mask, kps)
            keypoints[n] = kps[keep]
            index[n] = np.where(keep, np.cumsum(keep) - 1, -1)
    matches = {}
    with h5py.File(matches_h5, "r") as fd:
        for a, b in pairs:
            got = read_pair_matches(fd, a, b)
            if got is None:
                raise ValueError(f"{matches_h5} has no matches for the pair ({a}, {b}) of the "
                                 "pairs file; match the same pairs list")
            m = got[0]
            ia, ib = index[a][m[:, 0]], index[b][m[:, 1]]
            ok = (ia >= 0) & (ib >= 0)
            if ok.any():
                matches[(a, b)] = np.stack([ia[ok], ib[ok]], 1)
    return keypoints, matches


def import_hloc(features_h5: str | Path, matches_h5: str | Path, pairs_txt: str | Path,
                images_dir: str | Path, masks_dir: str | Path | None, out_dir: str | Path,
                conf: ReconstructConfig | None = None, overwrite: bool = False) -> Report:
    """Object-only SfM from hloc's features and matches of the pairs in ``pairs_txt``
    (``name0 name1`` lines; a pair listed both ways is used once); ``conf``'s verification,
    mapping and export options apply. Outputs as :func:`reconstruct`'s (no features.h5 /
    matches.h5). Raises ReconstructionError when no model is produced."""
    conf = conf if conf is not None else ReconstructConfig()
    t_start = time.perf_counter()
    features_h5, matches_h5, images_dir = Path(features_h5), Path(matches_h5), Path(images_dir)
    out_dir = Path(out_dir)
    masks_dir = Path(masks_dir) if masks_dir is not None else None
    for p in (features_h5, matches_h5):
        if not p.is_file():
            raise FileNotFoundError(f"{p} does not exist")
    if masks_dir is not None and not masks_dir.is_dir():
        raise FileNotFoundError(f"mask directory {masks_dir} does not exist")
    names = list_images(images_dir)
    seen: set[frozenset[str]] = set()
    pairs = []
    for a, b in read_pairs_txt(pairs_txt):
        if a not in names or b not in names:
            raise ValueError(f"pair ({a}, {b}) of {pairs_txt}: image not in {images_dir}")
        if a != b and frozenset((a, b)) not in seen:
            seen.add(frozenset((a, b)))
            pairs.append((a, b))
    prepare_output_dir(out_dir, overwrite)
    write_config(conf, out_dir / "config.json")
    logger.info("import-hloc: %d images, %d pairs from %s / %s: %s", len(names), len(pairs),
                features_h5, matches_h5, to_dict(conf))
    timings: dict[str, float] = {}
    t = time.perf_counter()
    masks, sizes = load_masks(images_dir, masks_dir, names)
    cameras = {n: camera_for_image(images_dir / n, sizes[n][0], sizes[n][1], conf.intrinsics)
               for n in names}
    shared = conf.shared_camera
    if shared is None:
        shared = len(set(sizes.values())) == 1
    keypoints, matches = masked_matches(features_h5, matches_h5, pairs, masks)
    timings["load"] = time.perf_counter() - t
    num_kps = {n: len(k) for n, k in keypoints.items()}
    t = time.perf_counter()
    pairs_out = write_pairs_txt(pairs, out_dir / "pairs.txt")
    num_verified, verified = verify_stage(out_dir / "database.db", pairs_out, cameras,
                                          keypoints, matches, shared, conf)
    timings["verification"] = time.perf_counter() - t
    extra = {"matcher": "hloc", "features_h5": str(features_h5.resolve()),
             "matches_h5": str(matches_h5.resolve()),
             "images_dir": str(images_dir.resolve()),
             "masks_dir": str(masks_dir.resolve()) if masks_dir is not None else None,
             "masks_source": "given" if masks_dir else "none",
             "verification": conf.verification, "num_pairs": len(pairs),
             "num_matched_pairs": len(matches), "num_verified_pairs": int(num_verified),
             "mean_num_keypoints": float(np.mean(list(num_kps.values()))),
             "shared_camera": bool(shared)}
    return map_stage(out_dir / "database.db", images_dir, out_dir, names, masks, masks_dir,
                     num_kps, verified, extra, timings, t_start, conf,
                     method=f"hloc_{conf.verification}_{conf.mapper}")
