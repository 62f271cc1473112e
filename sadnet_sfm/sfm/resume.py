"""On-disk outputs of the reconstruct stages, and resuming a killed run from them.

Every stage output records a hash of what made it: the stage's resolved options and its
inputs (the previous stage's hash; for the features, the images' names, byte sizes and
mtimes, and the mask files'). ``features.h5`` and ``matches.h5`` (hloc's layout,
:mod:`sadnet_sfm.io.hloc`) carry it as root attributes (``sadnet_stage_hash``, and the
hashed values as JSON in ``sadnet_stage_inputs``); the verification and mapping stages
record theirs in ``stages.json``. On resume, an output with the same hash is reused, one
with another hash is a :class:`StageMismatchError`.

Crash safety: ``features.h5``, ``database_verified.db`` and ``stages.json`` are written
under a temporary name and renamed into place; matches are written while matching, every
``flush_s`` seconds, as small ``.npz`` files in ``matches.parts/`` (each renamed into
place; cheaper than HDF5 groups) and merged into ``matches.h5`` when matching ends.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from sadnet_sfm import __version__
from sadnet_sfm.io.hloc import read_pair_matches, write_image_features, write_pair_matches
from sadnet_sfm.io.images import mask_path_for
from sadnet_sfm.io.outputs import prepare_output_dir
from sadnet_sfm.sfm.report import Report, load_report
from sadnet_sfm.sroi.canonical import Canonical
from sadnet_sfm.types import ImageFeatures

logger = logging.getLogger("sadnet_sfm")

HASH_ATTR = "sadnet_stage_hash"
INPUTS_ATTR = "sadnet_stage_inputs"
Pair = tuple[str, str]
FrameKey = tuple[str, Canonical | None]  # (image, extra frame); None = its canonical frame

# options of ReconstructConfig that each stage's output depends on
_FEATURE_KEYS = {"hdm": ("max_image_size", "stride", "descriptor", "refine", "min_coverage",
                         "refine_original", "keypoint_fraction", "orientation"),
                 "sift": ("max_image_size", "sift_max_features")}
_PAIR_KEYS = ("selection", "max_exhaustive", "num_neighbors", "expansion_min_inliers",
              "expansion_rounds")
_DATABASE_KEYS = ("verification", "verify", "shared_camera", "intrinsics")
_MAPPING_KEYS = ("mapper", "mapping", "refine_intrinsics", "intrinsics", "check", "pose_refine",
                 "export")


class StageMismatchError(ValueError):
    """A stage output on disk was made with other options or inputs than this run's."""


@dataclass
class FeatureSet:
    """Output of the feature stage of :func:`sadnet_sfm.sfm.pipeline.reconstruct`."""

    feats: dict[FrameKey, ImageFeatures]  # HDM features of every image / extra frame
    offsets: dict[FrameKey, int]  # where each one's keypoints start in ``keypoints``
    pair_frames: dict[Pair, list[tuple[FrameKey, FrameKey]]]  # extra matchings
    sift: dict[str, np.ndarray]  # SIFT matcher: float32 (N, 128) RootSIFT per image
    keypoints: dict[str, np.ndarray]  # float32 (N, 2), original pixels, all frames
    local_descs: list[np.ndarray]  # per image, its own frame's descriptors (retrieval)
    canonical: dict[str, Any] | None  # summary for the report


def stage_hash(values: dict[str, Any]) -> str:
    """sha256 of the canonical JSON of ``values``."""
    text = json.dumps(values, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def _stat(path: Path) -> list[Any]:
    st = path.stat()
    return [st.st_size, st.st_mtime_ns]


def input_fingerprint(images_dir: Path, names: list[str],
                      masks_dir: Path | None) -> dict[str, Any]:
    """Names, byte sizes and mtimes of the images and of their mask files."""
    out: dict[str, Any] = {"images": [[n, *_stat(images_dir / n)] for n in names]}
    if masks_dir is not None:
        out["masks"] = [[str(p.relative_to(masks_dir)), *_stat(p)]
                        for p in (mask_path_for(masks_dir, n) for n in names)]
    return out


def stage_values(conf: dict[str, Any], fingerprint: dict[str, Any]) -> dict[str, dict]:
    """The hashed values of the four stages (features, matches, database, mapping), each
    holding the previous one's hash (the first the package version and the inputs);
    ``conf`` = the resolved ReconstructConfig as a dict."""
    hdm = conf["matcher"] == "hdm"
    fconf, pconf = conf["features"], conf["pairs"]
    feats = {"matcher": conf["matcher"], **{k: fconf[k] for k in _FEATURE_KEYS[conf["matcher"]]}}
    if hdm and fconf["orientation"] == "auto":
        feats["canonical"] = fconf["canonical"]
    # the package version: a run resumed by another release of this code starts afresh
    features = {"stage": "features", "version": __version__, "inputs": fingerprint,
                "options": feats}
    match = {k: pconf[k] for k in _PAIR_KEYS}
    if hdm:
        match.update(hdm=conf["matching"]["hdm"], screen=pconf["screen"])
        if pconf["screen"]:
            match.update(screening=pconf["screening"])
    else:
        match["sift_ratio"] = conf["matching"]["sift_ratio"]
    if (hdm and pconf["screen"]) or (pconf["expansion_min_inliers"]
                                     and pconf["expansion_rounds"]):
        match["verify"] = conf["verify"]  # the screening and the expansion verify pairs
    matches = {"stage": "matches", "features": stage_hash(features), "options": match}
    database = {"stage": "database", "matches": stage_hash(matches),
                "options": {k: conf[k] for k in _DATABASE_KEYS}}
    mapping = {"stage": "mapping", "database": stage_hash(database),
               "options": {k: conf[k] for k in _MAPPING_KEYS}}
    return {"features": features, "matches": matches, "database": database,
            "mapping": mapping}


def _changed(old: Any, new: Any, prefix: str = "") -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for k in sorted(set(old) | set(new)):
            out += _changed(old.get(k), new.get(k), f"{prefix}{k}.")
        return out
    return [] if old == new else [prefix.rstrip(".") or "(everything)"]


def check_hash(path: Path, stored_hash: str | None, stored_values: str | None,
               values: dict[str, Any]) -> None:
    """Raise :class:`StageMismatchError` naming ``path`` and what changed, unless the stored
    hash is that of ``values``."""
    if stored_hash == stage_hash(values):
        return
    try:
        changed = _changed(json.loads(stored_values or "null"), json.loads(json.dumps(
            values, default=str)))
    except ValueError:
        changed = []
    what = ", ".join(changed[:6]) + (" ..." if len(changed) > 6 else "")
    raise StageMismatchError(
        f"{path} was made with other options or inputs than this run's "
        f"({what or 'no stage hash'}); pass --overwrite to start afresh, "
        "or choose another --out")


def _hash_attrs(fd: h5py.File, values: dict[str, Any]) -> None:
    fd.attrs[HASH_ATTR] = stage_hash(values)
    fd.attrs[INPUTS_ATTR] = json.dumps(values, sort_keys=True, default=str)


def _check_h5(fd: h5py.File, path: Path, values: dict[str, Any]) -> None:
    check_hash(path, fd.attrs.get(HASH_ATTR), fd.attrs.get(INPUTS_ATTR), values)


def _tmp(path: Path) -> Path:
    return path.with_name(path.name + ".tmp")


def check_outputs(out_dir: Path, values: dict[str, dict[str, Any]]) -> None:
    """Before a resumed run touches anything: every stage output in ``out_dir`` must carry
    its stage's hash (:func:`stage_values`), else :class:`StageMismatchError` for the first
    one that does not."""
    for name in ("features", "matches"):
        parts = out_dir / "matches.parts"
        path = out_dir / f"{name}.h5"
        if path.is_file():
            with h5py.File(path, "r") as fd:
                _check_h5(fd, path, values[name])
        for part in sorted(parts.glob("*.npz")) if name == "matches" and parts.is_dir() else []:
            with np.load(part) as z:
                check_hash(part, str(z["hash"]), str(z["values"]), values[name])
    for name in ("database", "mapping"):
        read_stage(out_dir, name, values[name])


# ---- features.h5 ----------------------------------------------------------------------------

def _frame_json(frame: Canonical | None) -> list[float] | None:
    return None if frame is None else [frame.angle_deg, frame.scale]


def _frame(value: list[float] | None) -> Canonical | None:
    return None if value is None else Canonical(float(value[0]), float(value[1]))


def save_features(path: Path, fs: FeatureSet, names: list[str],
                  sizes: dict[str, tuple[int, int]], values: dict[str, Any]) -> Path:
    """Write ``fs`` to ``path`` (hloc layout + what resuming the matching needs: per frame
    ``frame<k>_keypoints`` (working pixels), ``_cells``, ``_cell_mask``, ``_hol``)."""
    tmp = _tmp(path)
    with h5py.File(tmp, "w") as fd:
        _hash_attrs(fd, values)
        fd.attrs["sadnet_pair_frames"] = json.dumps(
            [[a, b, ka[0], _frame_json(ka[1]), kb[0], _frame_json(kb[1])]
             for (a, b), lst in fs.pair_frames.items() for ka, kb in lst])
        fd.attrs["sadnet_canonical"] = json.dumps(fs.canonical)
        for n in names:
            kps = fs.keypoints[n]
            if fs.sift or not fs.feats:
                desc = fs.sift.get(n, np.zeros((0, 128), np.float32))
                write_image_features(fd, n, kps, desc, np.ones(len(kps), np.float32), sizes[n])
                continue
            keys = [k for k in fs.offsets if k[0] == n]  # insertion order = offset order
            extra: dict[str, np.ndarray] = {}
            frames, descs, scores = [], [], []
            for k, key in enumerate(keys):
                f = fs.feats[key]
                descs.append(f.descriptors)
                scores.append(f.scores if f.scores is not None
                              else np.ones(len(f), np.float32))
                frames.append([fs.offsets[key], len(f), _frame_json(key[1]),
                               f.scores is not None, f.stride, f.scale])
                extra.update({f"frame{k}_keypoints": f.keypoints, f"frame{k}_cells": f.cells,
                              f"frame{k}_cell_mask": f.cell_mask, f"frame{k}_hol": f.hol})
            grp = write_image_features(fd, n, kps, np.concatenate(descs),
                                       np.concatenate(scores), sizes[n], extra)
            grp.attrs["sadnet_frames"] = json.dumps(frames)
    os.replace(tmp, path)
    return path


def load_features(path: Path, names: list[str], values: dict[str, Any]) -> FeatureSet | None:
    """The :class:`FeatureSet` stored by :func:`save_features`, or None when ``path`` does
    not exist; another stage hash raises :class:`StageMismatchError`."""
    if not path.is_file():
        return None
    fs = FeatureSet({}, {}, {}, {}, {}, [], None)
    with h5py.File(path, "r") as fd:
        _check_h5(fd, path, values)
        for n in names:
            grp = fd[n]
            fs.keypoints[n] = np.asarray(grp["keypoints"], np.float32)
            desc = np.ascontiguousarray(np.asarray(grp["descriptors"]).T)
            if "sadnet_frames" not in grp.attrs:  # SIFT matcher
                fs.sift[n] = desc
                fs.local_descs.append(desc)
                continue
            scores = np.asarray(grp["scores"], np.float32)
            for k, (off, cnt, frame, has_scores, stride, scale) in enumerate(
                    json.loads(grp.attrs["sadnet_frames"])):
                key: FrameKey = (n, _frame(frame))
                fs.offsets[key] = int(off)
                fs.feats[key] = ImageFeatures(
                    keypoints=np.asarray(grp[f"frame{k}_keypoints"]),
                    cells=np.asarray(grp[f"frame{k}_cells"]),
                    cell_mask=np.asarray(grp[f"frame{k}_cell_mask"]), stride=int(stride),
                    descriptors=desc[off:off + cnt].copy(), hol=np.asarray(grp[f"frame{k}_hol"]),
                    scale=float(scale), scores=scores[off:off + cnt].copy() if has_scores else None)
                if frame is None:
                    fs.local_descs.append(fs.feats[key].descriptors)
        for a, b, na, fa, nb, fb in json.loads(fd.attrs["sadnet_pair_frames"]):
            fs.pair_frames.setdefault((a, b), []).append(((na, _frame(fa)), (nb, _frame(fb))))
        fs.canonical = json.loads(fd.attrs["sadnet_canonical"])
    logger.info("features: read from %s (same stage hash)", path)
    return fs


# ---- matches.h5 -----------------------------------------------------------------------------

class MatchStore:
    """Matches of the pairs, kept on disk as they are found (see the module docstring).

    ``resume``: the pairs already in ``matches.h5`` or in ``matches.parts/`` are loaded
    (their stage hash must be ``values``'); else both are removed first.
    """

    def __init__(self, path: Path, values: dict[str, Any], num_keypoints: dict[str, int],
                 pairs: list[Pair], resume: bool, flush_s: float = 0.5) -> None:
        self.path, self.values, self.num_keypoints = path, values, num_keypoints
        self.parts = path.with_name(path.stem + ".parts")
        self.flush_s = flush_s
        self.found: dict[Pair, tuple[np.ndarray, np.ndarray]] = {}
        self.complete = False
        self.write_s = 0.0  # time spent writing
        self._pending: list[Pair] = []
        self._last = time.monotonic()
        self._resumed = resume
        if not resume:
            self._remove()
            return
        if path.is_file():
            with h5py.File(path, "r") as fd:
                _check_h5(fd, path, values)
                self._read(fd, pairs)
            self.complete = len(self.found) == len(pairs)
        for part in sorted(self.parts.glob("*.npz")) if self.parts.is_dir() else []:
            with np.load(part) as z:
                check_hash(part, str(z["hash"]), str(z["values"]), values)
                ends = np.cumsum(z["sizes"])
                for (a, b), m, sc in zip(z["pairs"].tolist(), np.split(z["matches"], ends[:-1]),
                                         np.split(z["scores"], ends[:-1]), strict=True):
                    self.found[(a, b)] = (m, sc)
        if self.found:
            logger.info("matching: %d of %d pairs read from %s", len(self.found), len(pairs),
                        path if self.complete else self.parts)

    def _read(self, fd: h5py.File, pairs: list[Pair]) -> None:
        for a, b in pairs:
            got = read_pair_matches(fd, a, b)
            if got is not None:
                self.found[(a, b)] = got

    def _remove(self) -> None:
        if self.parts.is_dir():
            shutil.rmtree(self.parts)
        for p in (self.path, _tmp(self.path)):
            p.unlink(missing_ok=True)

    def __contains__(self, pair: Pair) -> bool:
        return pair in self.found

    def load(self, pairs: list[Pair]) -> None:
        """Read the ``pairs`` not yet found from a finished ``matches.h5`` (resume: pairs
        that joined the list after the store was opened, e.g. by the pair expansion)."""
        todo = [p for p in pairs if p not in self.found]
        if todo and self.path.is_file() and self._resumed:
            with h5py.File(self.path, "r") as fd:
                self._read(fd, todo)

    def add(self, pair: Pair, matches: np.ndarray, scores: np.ndarray) -> None:
        """Keep one pair's matches int (K, 2) and scores (K,); written within ``flush_s``."""
        self.found[pair] = (matches, scores)
        self.complete = False
        self._pending.append(pair)
        if time.monotonic() - self._last >= self.flush_s:
            self.flush()

    def flush(self) -> None:
        """Write the pairs found since the last flush as one part file (``.npz``: pairs,
        sizes, matches int64 (K, 2), scores float32 (K,), the stage hash)."""
        self._last = time.monotonic()
        if not self._pending:
            return
        t = time.perf_counter()
        self.parts.mkdir(exist_ok=True)
        path = self.parts / f"{len(list(self.parts.glob('*.npz'))):06d}.npz"
        found = [self.found[p] for p in self._pending]
        with _tmp(path).open("wb") as f:
            np.savez(f, hash=np.array(stage_hash(self.values)),
                     values=np.array(json.dumps(self.values, sort_keys=True, default=str)),
                     pairs=np.array(self._pending, dtype=str).reshape(-1, 2),
                     sizes=np.array([len(m) for m, _ in found], np.int64),
                     matches=np.concatenate([np.asarray(m, np.int64).reshape(-1, 2)
                                             for m, _ in found]),
                     scores=np.concatenate([np.asarray(x, np.float32) for _, x in found]))
        os.replace(_tmp(path), path)
        self._pending = []
        self.write_s += time.perf_counter() - t

    def finish(self, pairs: list[Pair]) -> Path:
        """Write ``matches.h5`` with every pair (in ``pairs`` order); remove the parts."""
        if not self.complete:
            t, tmp = time.perf_counter(), _tmp(self.path)
            with h5py.File(tmp, "w") as fd:
                _hash_attrs(fd, self.values)
                for a, b in pairs:
                    m, sc = self.found[(a, b)]
                    write_pair_matches(fd, a, b, m, sc, self.num_keypoints[a])
            os.replace(tmp, self.path)
            self.write_s += time.perf_counter() - t
            self.complete = True
        if self.parts.is_dir():
            shutil.rmtree(self.parts)
        self._pending = []
        return self.path


# ---- stages.json (verification, mapping) ------------------------------------------------------

def read_stage(out_dir: Path, name: str, values: dict[str, Any]) -> dict[str, Any] | None:
    """The record of stage ``name`` in ``out_dir/stages.json`` when its hash is that of
    ``values``; None when there is none; :class:`StageMismatchError` when it differs."""
    path = out_dir / "stages.json"
    if not path.is_file():
        return None
    rec = json.loads(path.read_text()).get(name)
    if rec is None:
        return None
    check_hash(path, rec.get("hash"), json.dumps(rec.get("values")), values)
    return rec


def write_stage(out_dir: Path, name: str, values: dict[str, Any] | None,
                **info: Any) -> None:
    """Record stage ``name`` as done (``values`` None: forget it)."""
    path = out_dir / "stages.json"
    data = json.loads(path.read_text()) if path.is_file() else {}
    if values is None:
        data.pop(name, None)
    else:
        data[name] = {"hash": stage_hash(values),
                      "values": json.loads(json.dumps(values, default=str)), **info}
    _tmp(path).write_text(json.dumps(data, indent=1) + "\n")
    os.replace(_tmp(path), path)


# ---- the run folder --------------------------------------------------------------------------

def copy_database(src: Path, dst: Path) -> None:
    """Replace ``dst`` (and any journal a killed run left beside it) by a copy of ``src``."""
    for suffix in ("-wal", "-shm", "-journal"):
        dst.with_name(dst.name + suffix).unlink(missing_ok=True)
    tmp = dst.with_name(dst.name + ".tmp")
    shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def prepare_resume(out_dir: Path, overwrite: bool, resume: bool) -> None:
    """The output folder of a run: refused when non-empty unless ``overwrite``
    (:func:`sadnet_sfm.io.outputs.prepare_output_dir`), or kept as it is to ``resume``."""
    if not resume:
        prepare_output_dir(out_dir, overwrite)
        return
    if overwrite:
        raise ValueError("resume and overwrite exclude each other: --resume continues the "
                         "run in --out, --overwrite starts afresh there")
    if out_dir.exists() and not out_dir.is_dir():
        raise FileExistsError(f"output path {out_dir} exists and is not a folder; "
                              "choose another --out")
    out_dir.mkdir(parents=True, exist_ok=True)


def finished_run(out_dir: Path, values: dict[str, dict[str, Any]]) -> Report | None:
    """Resume: the report of a run in ``out_dir`` finished with these stage hashes, or None
    after removing the products of a mapping that did not finish."""
    check_outputs(out_dir, values)
    report = out_dir / "report.json"
    if read_stage(out_dir, "mapping", values["mapping"]) is not None and report.is_file():
        logger.info("reconstruct: the run in %s is finished (same stage hashes)", out_dir)
        return load_report(report)
    for name in ("sparse", ".mapping_tmp", "points.ply", "points.glb", "report.json"):
        path = out_dir / name  # mapped again
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)
    return None
