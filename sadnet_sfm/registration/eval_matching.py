"""Table II evaluation: feature matching inside the semantic region (paper Sec. IV-B).

On a folder laid out like ``ir_vis/msrs_flow`` (see ``registration/msrs.py``: ``vi/``,
``ir_warp/``, ``flow/``, ``boxes_vi/``, ``boxes_ir/``) every method matches the distorted
infrared image (``ir_warp``) to the visible one; only matches with both points inside the
sROIs count; a match is correct when its visible point lies < 8 px from the ground-truth
correspondence (the paper's rule). Per method we report

- ``mean_matches``, ``mean_correct``: per-pair means over the evaluated pairs;
- ``accuracy``: pooled, total correct / total matches (``accuracy_mean_per_pair`` is the mean
  of the per-pair ratios over pairs with matches);
- ``pairs_without_matches``;
- ``epe_median_px``: median over pairs of the median end-point error inside the visible sROI of
  a TPS (eq. 24) fitted on the RANSAC inliers (homography, 10 px, ``registration/ransac.py``)
  of that method's matches, its regularisation chosen per pair by the unbiased risk estimate
  with the known quantisation noise of grid positions (``registration/tps.py``, as in the
  registration pipeline); ``epe_homography_median_px``: a least-squares homography on the
  same inliers; ``epe_tps_fixed_reg_median_px``: TPS with the former fixed reg 0.05;
  ``epe_fine_*``: the same three after the fine level (the infrared end of every inlier
  refined, ``matching/guided.py``: what ``sadnet-sfm register`` fits). The fine level does
  not change the match counts (Table II counts grid matches);
  ``epe_dense_median_px`` / ``epe_dense_homography_median_px``: TPS (UBRE with the dense
  match noise) / least-squares homography on the control points of the dense coarse-to-fine
  stage started from the fine-level inliers (``registration/dense.py``, what
  ``sadnet-sfm register`` fits by default; settings chosen on the synthetic-warp TNO / LLVIP
  development set of ``datasets/ir_vis_dev.py``, not on msrs_flow); ``num_dense`` per pair;
  ``epe_registered_median_px``: the transform ``register`` fits by default on those control
  points (``RegisterConfig.transform``, or with ``roi="full"`` the whole-image configuration:
  no HOL, dense samples near the grid inliers, TPS or homography chosen by blocked
  cross-validation, ``registration/select.py``).
  A pair with too few inliers (< ``RegisterConfig.min_inliers``, where ``register`` fails)
  is scored as unregistered (identity map) and counted in ``epe_fallback_pairs``.

sROIs (``roi="boxes"``): the protocol of ``registration/msrs.py`` (person boxes; the infrared box
moved into ``ir_warp`` as the bounding box of the warped box region); ``roi="full"``: the
whole image on both sides; ``roi="sam"``: the SAM network (``sam_weights``) run on ``ir_warp``
and on ``vi`` alone (sROI source ``"sam"``), on the same pairs as ``"boxes"`` (a pair where
SAM finds nothing on a side counts with 0 matches and no registration). The sROI grid has
one point per 8 px cell (>= 50 % covered), the cell centre; ``grid_points_per_pair`` (the
infrared grid, the most matches a pair can have) is reported beside the numbers, with
``grid_points_vi_per_pair``.

Methods:

- ``hdm``: HDM (eqs. 12-16) on the ``folded_orient_ms`` descriptor (``features/orient_ms.py``)
  in two stages (``sadnet_sfm.matching.guided.guided_hdm_match`` with the registration
  pipeline's ``RegisterConfig().guided``, the same code ``sadnet-sfm register`` runs):
  (1) one-stage HDM (delta 0.001, omega 0.5, mutual nearest neighbours, no threshold,
  optional window prior); (2) a local-consistency check of those matches (the
  displacement of each agrees within 8 px with the median displacement of its neighbours
  within 48 px; >= 2 neighbours), a smooth displacement field interpolated from the
  survivors (Gaussian weights, sigma 24 px, up to 64 px away), and guided HDM: every
  infrared point is matched (mutual NN of eq. 13, delta 0.001) among the visible points
  within one cell (8 px) of its predicted position. Only the method's own matches guide
  stage 2; the ground truth only scores. AKAZE rows need an OpenCV build with AKAZE
  (OpenCV 5 moved it out of the main modules); unavailable methods are listed in
  ``unavailable_methods`` and skipped.
- ``hdm_plain``: stage (1) alone (the paper's one-shot HDM on the same descriptor).
- ``identity``: each infrared grid point matched to the same pixel of the visible image
  (kept when that pixel is in the visible sROI): what no registration scores.
- ``dense_sift``: folded dense SIFT (``features/crossmodal.py``) at the grid points, mutual NN.
- ``sift_roi`` / ``orb_roi`` / ``akaze_roi``: OpenCV keypoints detected inside the sROI only,
  brute-force mutual-NN matching; ``*_full``: detected and matched on the whole images, then
  the matches outside the sROIs dropped.

``window_px`` (a search-window prior: maximal misalignment of the rig) applies to ``hdm``,
``hdm_plain`` and ``dense_sift``.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sadnet_sfm.config import to_dict
from sadnet_sfm.features import get_descriptor
from sadnet_sfm.features import orient_ms as _orient_ms  # noqa: F401  (registers the backend)
from sadnet_sfm.io.outputs import prepare_output_dir
from sadnet_sfm.matching.fine import FineConfig
from sadnet_sfm.matching.guided import (
    DenseConfig,
    GuidedConfig,
    guided_hdm_match,
    local_consistency,
)
from sadnet_sfm.matching.hdm import HDMConfig, extract_features
from sadnet_sfm.registration.config import RegisterConfig
from sadnet_sfm.registration.controls import is_whole_image
from sadnet_sfm.registration.eval_baselines import METHODS, available_methods, runners
from sadnet_sfm.registration.eval_report import PAPER_ROWS, json_safe, markdown, summarise
from sadnet_sfm.registration.eval_scoring import CORRECT_PX, NO_EPE, STRIDE, epe_after

logger = logging.getLogger("sadnet_sfm")

__all__ = [
    "METHODS",
    "PAPER_ROWS",
    "available_methods",
    "GuidedConfig",
    "eval_matching",
    "guided_hdm_match",
    "local_consistency",  # re-exported from sadnet_sfm.matching.guided
]

HDM_DESCRIPTOR = "folded_orient_ms"


# ----------------------------------------------------------------------------- main


@dataclass(frozen=True)
class _Confs:
    """The matchers' options of one evaluation: the registration pipeline's (one code path,
    one set of defaults) with the evaluation's window and stage-1 overrides."""

    reg: RegisterConfig
    guided: Any
    plain: HDMConfig
    fine: FineConfig
    dense: DenseConfig
    sift: HDMConfig
    hdm_desc: Any
    sift_desc: Any


def _confs(window_px: float | None, stage1_options: dict | None, descriptor: str,
           descriptor_options: dict | None, reg: RegisterConfig | None = None) -> _Confs:
    reg = RegisterConfig() if reg is None else reg
    guided = replace(reg.guided, stage1=replace(reg.guided.stage1, window_px=window_px,
                                                **(stage1_options or {})), enabled=True)
    return _Confs(reg, guided, guided.stage1,
                  reg.fine if reg.fine.radius > 0 else FineConfig(),
                  reg.dense if reg.dense.stride > 0 else DenseConfig(),
                  HDMConfig(delta=0.0, use_hol=False, theta=None, mutual=True,
                            window_px=window_px),
                  get_descriptor(descriptor, **(descriptor_options or {})),
                  get_descriptor("dense_sift_folded"))


def _checked_methods(roi: str, sam_weights: str | Path | None,
                     methods: Sequence[str] | None, window_px: float | None
                     ) -> tuple[tuple[str, ...], list[str]]:
    """(the methods to run, those this OpenCV lacks); bad arguments raise ValueError (a
    missing SAM checkpoint before any work)."""
    if roi not in ("boxes", "full", "sam"):
        raise ValueError(f"roi must be 'boxes', 'full' or 'sam', got {roi!r}")
    if (roi == "sam") != (sam_weights is not None):
        raise ValueError("roi='sam' needs sam_weights (and sam_weights needs roi='sam')")
    if roi == "sam":
        from sadnet_sfm.models.sam import load_sam

        load_sam(sam_weights)  # a missing or foreign file fails before any work
    methods = tuple(METHODS if methods is None else methods)
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise ValueError(f"unknown methods {bad}; choose from {METHODS}")
    unavailable = [m for m in methods if m not in available_methods()]
    if unavailable:
        logger.warning("eval-matching: %s not available in OpenCV %s; skipped", unavailable,
                       cv2.__version__)
        methods = tuple(m for m in methods if m not in unavailable)
    if window_px is not None and not window_px > 0:
        raise ValueError(f"window_px must be > 0 or None, got {window_px}")
    return methods, unavailable


def _pair_names(data_dir: Path, roi: str, classes: Sequence[int],
                names: Sequence[str] | None) -> tuple[list[str], list[str]]:
    """(pairs to evaluate, pairs skipped: no box of ``classes`` on a side)."""
    from sadnet_sfm.registration.msrs import evaluation_pairs, list_pairs

    if roi in ("boxes", "sam"):
        all_names, skipped = evaluation_pairs(data_dir, classes=classes)
    else:
        all_names, skipped = list_pairs(data_dir), []
    if names is None:
        return all_names, skipped
    wanted = list(names)
    missing = sorted(set(wanted) - set(all_names) - set(skipped))
    if missing:
        raise ValueError(f"pairs {missing} are not in {data_dir}")
    return [n for n in all_names if n in wanted], [n for n in skipped if n in wanted]


def _pair_masks(pair: Any, roi: str, classes: Sequence[int], sam_weights: Any,
                sam_options: dict | None) -> tuple[np.ndarray, np.ndarray] | None:
    """The (infrared, visible) sROIs of a pair; None when its boxes give none."""
    from sadnet_sfm.registration.msrs import sroi_masks

    if roi == "boxes":
        return sroi_masks(pair, classes=classes)
    if roi == "sam":
        from sadnet_sfm.sroi.sources import get_sroi

        opts = {"weights": sam_weights, **(sam_options or {})}
        return get_sroi("sam", pair.ir_warp, **opts), get_sroi("sam", pair.vi, **opts)
    h, w = pair.ir_warp.shape
    full = np.ones((h, w), dtype=bool)
    return full, full


def _no_sroi_rows(pair: Any, mask1: np.ndarray, ir: np.ndarray, vi: np.ndarray,
                  methods: tuple[str, ...], rows: dict[str, list[dict]], confs: _Confs,
                  name: str) -> float:
    """Rows of a pair where SAM found no sROI on a side (no match, EPE of no warp);
    returns that EPE."""
    from sadnet_sfm.fusion.metrics import epe
    from sadnet_sfm.registration.msrs import invert_map

    h_, w_ = pair.ir_warp.shape
    ys_, xs_ = np.mgrid[0:h_, 0:w_].astype(np.float32)
    vmask = mask1 if mask1.any() else np.ones((h_, w_), bool)
    none_epe = float(epe(np.stack([xs_, ys_], -1), invert_map(pair.gt), vmask)["median"])
    for meth in methods:
        empty = np.zeros((0, 2), np.float32)
        rows[meth].append({"name": name, "matches": 0, "correct": 0, "seconds": 0.0,
                           **epe_after(empty, empty, ir, vi, None, vmask, none_epe,
                                        confs.fine, confs.dense if meth.startswith("hdm")
                                        else DenseConfig(stride=0))})
    logger.info("eval-matching %s: SAM found no sROI on a side", name)
    return none_epe



def _score_pair(pair: Any, name: str, base0: Any, base1: Any, ir: np.ndarray, vi: np.ndarray,
                mask0: np.ndarray, mask1: np.ndarray, methods: tuple[str, ...],
                rows: dict[str, list[dict]], confs: _Confs, score_epe: bool) -> float:
    """Every method on one pair: matches, correct ones, EPEs; returns the EPE of no warp."""
    from sadnet_sfm.fusion.metrics import epe
    from sadnet_sfm.registration.msrs import invert_map, is_correct

    h, w = pair.ir_warp.shape
    inv_gt = invert_map(pair.gt)
    whole = is_whole_image(mask0, mask1, confs.reg)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    none_epe = float(epe(np.stack([xs, ys], axis=-1), inv_gt, mask1)["median"])
    run = runners(base0, base1, ir, vi, mask0, mask1, confs)
    for meth in methods:
        t0 = time.perf_counter()
        p0, p1 = run[meth]()
        secs = time.perf_counter() - t0
        ok = is_correct(p0, p1, pair.gt, CORRECT_PX) if len(p0) else np.zeros(0, bool)
        scores = (epe_after(p0, p1, ir, vi, inv_gt, mask1, none_epe, confs.fine,
                             confs.dense if meth.startswith("hdm") else DenseConfig(stride=0),
                             confs.reg.min_inliers, whole, confs.reg)
                  if score_epe else NO_EPE)
        rows[meth].append({"name": name, "matches": int(len(p0)), "correct": int(ok.sum()),
                           **scores, "seconds": secs})
    logger.info("eval-matching %s: %s", name, {m: (rows[m][-1]["matches"],
                                                    rows[m][-1]["correct"])
                                                for m in methods})
    return none_epe


@dataclass
class _PairRun:
    """What :func:`_evaluate_pairs` found: per-method rows, the pairs used / skipped, grid
    sizes of the two sides, and the no-registration EPE of each used pair."""

    rows: dict[str, list[dict]]
    used: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    grid0: list[int] = field(default_factory=list)
    grid1: list[int] = field(default_factory=list)
    none_epes: list[float] = field(default_factory=list)


def _evaluate_pairs(data_dir: Path, names: list[str], roi: str, classes: Sequence[int],
                    methods: list[str], confs: _Confs, sam_weights: str | Path | None,
                    sam_options: dict | None, score_epe: bool) -> _PairRun:
    """Every method on every pair of ``names``: the sROIs of ``roi``, the HDM grid of both
    sides, then :func:`_score_pair` (or :func:`_no_sroi_rows` when SAM found no sROI)."""
    from sadnet_sfm.registration.msrs import load_pair

    run = _PairRun({m: [] for m in methods})
    for name in names:
        pair = load_pair(data_dir, name)
        masks = _pair_masks(pair, roi, classes, sam_weights, sam_options)
        if masks is None:
            run.skipped.append(name)
            continue
        mask0, mask1 = masks
        ir = pair.ir_warp.astype(np.float32) / 255.0
        vi = cv2.cvtColor(pair.vi, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
        base0 = extract_features(ir, mask0, confs.hdm_desc, stride=STRIDE, refine="center")
        base1 = extract_features(vi, mask1, confs.hdm_desc, stride=STRIDE, refine="center")
        if (len(base0) == 0 or len(base1) == 0) and roi != "sam":
            run.skipped.append(name)
            continue
        run.used.append(name)
        run.grid0.append(len(base0))
        run.grid1.append(len(base1))
        if len(base0) == 0 or len(base1) == 0:  # SAM found no sROI on a side
            run.none_epes.append(_no_sroi_rows(pair, mask1, ir, vi, methods, run.rows, confs,
                                               name))
            continue
        run.none_epes.append(_score_pair(pair, name, base0, base1, ir, vi, mask0, mask1,
                                         methods, run.rows, confs, score_epe))
    return run


def eval_matching(
    data_dir: str | Path,
    out_dir: str | Path,
    roi: str = "boxes",
    window_px: float | None = None,
    overwrite: bool = False,
    methods: Sequence[str] | None = None,
    classes: Sequence[int] = (0,),
    names: Sequence[str] | None = None,
    descriptor: str = HDM_DESCRIPTOR,
    descriptor_options: dict | None = None,
    sam_weights: str | Path | None = None,
    sam_options: dict | None = None,
    stage1_options: dict | None = None,
    score_epe: bool = True,
    register_conf: RegisterConfig | None = None,
) -> dict:
    """Run the Table II protocol on an msrs_flow-like folder and write OUT/results.{json,md}
    and OUT/config.json (the options it ran with).

    Args:
        data_dir: folder with ``vi/``, ``ir_warp/``, ``flow/``, ``boxes_vi/``, ``boxes_ir/``.
        out_dir: output folder (must be empty unless ``overwrite``).
        roi: ``"boxes"`` (the sROI protocol), ``"full"`` (whole images) or ``"sam"``.
        window_px: optional search-window prior (px) for hdm / hdm_plain / dense_sift.
        overwrite: replace previous results in ``out_dir``.
        methods: subset of :data:`METHODS` (default all).
        classes: box classes forming the sROI (default person).
        names: evaluate only these pairs (file names, e.g. ``"00081D.png"``); default all.
        descriptor, descriptor_options: the dense descriptor of hdm / hdm_plain
            (``sadnet_sfm.features.get_descriptor``; e.g. ``"learned_xmodal"`` with
            ``{"weights": PATH}``).
        sam_weights, sam_options: for ``roi="sam"``: the ``pipelines/train_sam.py``
            checkpoint and options of the ``"sam"`` sROI source (``classes``, ``grow_px``,
            ``device``).
        stage1_options: overrides of the stage-1 HDM options (``matching.hdm.HDMConfig``,
            e.g. ``{"omega": 0.3}`` or ``{"use_decay": False}``: Table I).
        score_epe: False skips the transforms and EPEs (match counts only; EPE keys None).
        register_conf: the registration options whose guided matcher, fine level, dense
            stage, whole-image options (re-measurement, seed and grow, fade) and transform
            the hdm rows use (the "EPE register" column is what ``register`` fits with
            them); None = ``RegisterConfig()``.

    Returns:
        The results dict written to ``OUT/results.json`` (see the module docstring).

    Raises:
        ValueError: bad ``roi`` / ``methods`` / ``window_px``; FileNotFoundError: bad folder;
        FileExistsError: non-empty ``out_dir`` without ``overwrite``.
    """
    methods, unavailable = _checked_methods(roi, sam_weights, methods, window_px)
    data_dir = Path(data_dir)
    for sub in ("vi", "ir_warp", "flow"):
        if not (data_dir / sub).is_dir():
            raise FileNotFoundError(f"{data_dir / sub} does not exist; is {data_dir} laid out "
                                    "like ir_vis/msrs_flow (vi/, ir_warp/, flow/, boxes_*/)?")
    out_dir = prepare_output_dir(out_dir, overwrite=overwrite)
    names, skipped = _pair_names(data_dir, roi, classes, names)
    confs = _confs(window_px, stage1_options, descriptor, descriptor_options, register_conf)
    options = {"data_dir": str(data_dir), "roi": roi, "window_px": window_px,
               "methods": list(methods), "classes": list(classes), "names": names,
               "descriptor": descriptor, "stage1_options": dict(stage1_options or {}),
               "score_epe": score_epe}
    options = {**options, **_string_options(descriptor_options, sam_weights, sam_options),
               "register": to_dict(confs.reg)}
    (out_dir / "config.json").write_text(json.dumps(json_safe(options), indent=2) + "\n")
    run = _evaluate_pairs(data_dir, names, roi, classes, methods, confs, sam_weights,
                          sam_options, score_epe)
    results = json_safe(_results(data_dir, roi, window_px, skipped + run.skipped, run,
                                 methods, unavailable, descriptor, options))
    (out_dir / "results.json").write_text(json.dumps(results, indent=2, allow_nan=False))
    (out_dir / "results.md").write_text(markdown(results))
    return results


def _string_options(descriptor_options: dict | None, sam_weights: str | Path | None,
                    sam_options: dict | None) -> dict[str, Any]:
    """The options that may hold paths or objects, as strings (JSON)."""
    return {
        "hdm_descriptor_options": {k: str(v) for k, v in (descriptor_options or {}).items()},
        "sam_weights": None if sam_weights is None else str(sam_weights),
        "sam_options": {k: str(v) for k, v in (sam_options or {}).items()},
    }


def _results(data_dir: Path, roi: str, window_px: float | None, skipped: list[str],
             run: _PairRun, methods: Sequence[str], unavailable: list[str], descriptor: str,
             options: dict[str, Any]) -> dict[str, Any]:
    """The content of ``results.json`` (module docstring)."""
    return {
        "data_dir": str(data_dir),
        "roi": roi,
        "num_pairs": len(run.used),
        "num_skipped": len(skipped),
        "skipped": sorted(skipped),
        "grid_points_per_pair": float(np.mean(run.grid0)) if run.grid0 else 0.0,
        "grid_points_vi_per_pair": float(np.mean(run.grid1)) if run.grid1 else 0.0,
        "window_px": window_px,
        "correct_px": CORRECT_PX,
        "accuracy_averaging": "pooled: total correct / total matches over all pairs",
        "epe_none_median_px": float(np.median(run.none_epes)) if run.none_epes else None,
        "hdm_descriptor": descriptor,
        "sam_weights": options["sam_weights"],
        "sam_options": options["sam_options"],
        "stage1_options": options["stage1_options"],
        "hdm_descriptor_options": options["hdm_descriptor_options"],
        "methods": {m: summarise(run.rows[m]) for m in methods},
        "unavailable_methods": unavailable,
        "per_pair": {m: run.rows[m] for m in methods},
        "paper": {k: dict(zip(("mean_matches", "mean_correct", "accuracy"), v, strict=True))
                  for k, v in PAPER_ROWS.items()},
    }
