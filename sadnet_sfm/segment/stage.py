"""``sadnet-sfm segment``: :func:`segment_images`, the wiring of the methods' stages."""

from __future__ import annotations

import json
import logging
import resource
import time
from pathlib import Path
from typing import Any

import numpy as np

from sadnet_sfm.config import to_dict
from sadnet_sfm.io.images import list_images
from sadnet_sfm.segment import salient as salient_mod
from sadnet_sfm.segment.config import SegmentConfig
from sadnet_sfm.segment.files import check_examples, check_output, work_image, write_masks
from sadnet_sfm.segment.guesses import (
    cache_file,
    carve_seeds,
    learned_masks,
    quick_model,
    salient_guesses,
    usable_cameras,
)
from sadnet_sfm.segment.loop import ViewResult, multiview_masks, per_image

logger = logging.getLogger("sadnet_sfm")


def _cpu_seconds() -> float:
    """User + system CPU time of this process, all threads (pycolmap, onnxruntime)."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


class StageClock:
    """Wall and CPU seconds per stage of :func:`segment_images`."""

    def __init__(self) -> None:
        self.wall: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self._t = (time.perf_counter(), _cpu_seconds())

    def start(self) -> None:
        self._t = (time.perf_counter(), _cpu_seconds())

    def stop(self, name: str) -> None:
        self.wall[name] = time.perf_counter() - self._t[0]
        self.cpu[name] = _cpu_seconds() - self._t[1]


def _method(conf: SegmentConfig, notes: list[str]) -> str:
    """The method that runs: ``auto`` becomes ``carve`` without the salient network."""
    method = conf.method
    unavailable = salient_mod.salient_available()
    if method == "salient" and unavailable:
        raise RuntimeError(f"--method salient needs the U2-Net-p network: {unavailable}")
    if method == "auto" and unavailable:
        msg = (f"the salient first guess is unavailable ({unavailable}); segmenting with "
               "--method carve (fixation point and sparse points only)")
        logger.warning("%s", msg)
        notes.append(msg)
        method = "carve"
    return method


def _multiview_stage(method: str, images_dir: Path, names: list[str], out_dir: Path,
                     rgbs: dict[str, np.ndarray], sizes: dict[str, tuple[int, int]],
                     guesses: dict[str, np.ndarray], conf: SegmentConfig, clock: StageClock,
                     info: dict[str, Any], notes: list[str]
                     ) -> tuple[dict[str, ViewResult], bool]:
    """The quick cameras and, when they are usable, the multi-view loop; (results of the
    registered views, whether the loop ran)."""
    clock.start()
    model = quick_model(images_dir, names, conf, out_dir)
    clock.stop("cameras")
    fix, why = usable_cameras(model, names, conf)
    info["registered"] = len(model.cameras)
    if fix is None:
        msg = f"multi-view check skipped: {why}; each image is segmented alone"
        logger.warning("%s", msg)
        notes.append(msg)
        return {}, False
    info["fixation_point"] = fix.point.tolist()
    clock.start()
    if method == "carve":
        guesses.update(carve_seeds(model, fix, rgbs, sizes))
    results = multiview_masks(rgbs, sizes, model, fix, guesses, conf, info,
                              salient=method == "auto")
    for r in results.values():
        if not r.source:
            r.source = "hull" if r.replaced else (
                "salient+hull" if method == "auto" else "carve")
    clock.stop("multiview")
    return results, True


def _segment(method: str, images_dir: Path, names: list[str], out_dir: Path,
             rgbs: dict[str, np.ndarray], sizes: dict[str, tuple[int, int]],
             conf: SegmentConfig, examples: dict[str, Path], clock: StageClock,
             info: dict[str, Any], notes: list[str]) -> dict[str, ViewResult]:
    """The masks of every view (work size) by ``method``."""
    if method in ("sam", "examples"):
        clock.start()
        results = learned_masks(method, images_dir, names, rgbs, conf, examples)
        clock.stop(method)
        return results
    guesses: dict[str, np.ndarray] = {}
    if method in ("auto", "salient"):
        clock.start()
        guesses = salient_guesses(rgbs, conf, cache_file(
            conf, images_dir, names, "salient", {"work_size": conf.work_size}))
        clock.stop("salient")
    results: dict[str, ViewResult] = {}
    multiview = False
    if method in ("auto", "carve"):
        results, multiview = _multiview_stage(method, images_dir, names, out_dir, rgbs, sizes,
                                              guesses, conf, clock, info, notes)
    rest = [n for n in names if n not in results]
    if rest:
        if not guesses:
            raise ValueError(
                "no object found: without the salient network (onnxruntime) the masks "
                "come from the cameras alone, and the whole-image reconstruction gave "
                f"none usable for {len(rest)} images ({notes[-1] if notes else ''}); "
                'install the extra: pip install "sadnet_sfm[segment]"')
        clock.start()
        source = "salient" if method == "salient" or not multiview \
            else "salient (unregistered)"
        results.update(per_image(rgbs, {n: guesses[n] for n in rest}, conf, source))
        clock.stop("per_image")
    return results


def _report(images_dir: Path, method: str, conf: SegmentConfig, names: list[str],
            results: dict[str, ViewResult], coverage: dict[str, float], empty: list[str],
            notes: list[str], info: dict[str, Any], clock: StageClock) -> dict[str, Any]:
    return {
        "images_dir": str(images_dir),
        "method": method,
        "requested_method": conf.method,
        "notes": notes,
        "num_images": len(names),
        "num_replaced": sum(r.replaced for r in results.values()),
        "empty": empty,
        "images": {n: {"coverage": coverage[n], "source": results[n].source,
                       "replaced_by_hull": results[n].replaced,
                       "first_guess_hull_coverage": results[n].first_guess_coverage,
                       "first_guess_outside_hull": results[n].first_guess_outside,
                       "hull_iou": results[n].hull_iou} for n in names},
        "multiview": info,
        "timings_s": clock.wall,
        "cpu_s": clock.cpu,
        "config": to_dict(conf),
    }


def segment_images(images_dir: str | Path, out_dir: str | Path,
                   conf: SegmentConfig | None = None, overwrite: bool = False) -> dict[str, Any]:
    """Object masks for every image of ``images_dir``, written to ``out_dir``.

    Returns the report (also ``out_dir/segment_report.json``): per image the mask's
    coverage, its ``source`` and whether the multi-view check replaced the first guess.

    Raises:
        FileExistsError: ``out_dir`` already holds masks or products (without
            ``overwrite``); nothing is written then.
        ValueError: no object found in any image; bad examples; unknown method.
        RuntimeError: ``method="salient"`` without onnxruntime (the message says how to
            install the extra).
    """
    conf = conf or SegmentConfig()
    t0, cpu0 = time.perf_counter(), _cpu_seconds()
    images_dir, out_dir = Path(images_dir), Path(out_dir)
    names = list_images(images_dir)
    examples = check_examples(Path(conf.examples_dir), names) if conf.method == "examples" \
        else {}
    check_output(out_dir, names, overwrite)
    notes: list[str] = []
    method = _method(conf, notes)
    logger.info("segment %d images of %s (method %s)", len(names), images_dir, method)
    clock = StageClock()
    clock.start()
    rgbs, sizes = {}, {}
    for n in names:
        rgbs[n], sizes[n] = work_image(images_dir / n, conf.work_size)
    clock.stop("load")
    info: dict[str, Any] = {}
    results = _segment(method, images_dir, names, out_dir, rgbs, sizes, conf, examples,
                       clock, info, notes)
    coverage = {n: float(results[n].mask.mean()) for n in names}
    empty = [n for n in names if coverage[n] < conf.min_coverage]
    if len(empty) == len(names):
        raise ValueError(f"no object found in any of the {len(names)} images of {images_dir} "
                         "(every mask is empty); give masks with --masks, or try "
                         "--method examples with a few masks you draw")
    clock.start()
    write_masks(out_dir, names, results, rgbs, sizes, examples)
    clock.stop("write")
    clock.wall["total"] = time.perf_counter() - t0
    clock.cpu["total"] = _cpu_seconds() - cpu0
    report = _report(images_dir, method, conf, names, results, coverage, empty, notes, info,
                     clock)
    (out_dir / "segment_report.json").write_text(json.dumps(report, indent=2) + "\n")
    for n in empty:
        logger.warning("no object found in %s: its mask is empty", n)
    logger.info("segment: %d masks in %s (%d replaced by the hull), %.1f s (%s)", len(names),
                out_dir, report["num_replaced"], clock.wall["total"],
                ", ".join(f"{k} {v:.1f}" for k, v in clock.wall.items()))
    return report
