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
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sadnet_sfm.features import get_descriptor
from sadnet_sfm.features import orient_ms as _orient_ms  # noqa: F401  (registers the backend)
from sadnet_sfm.io.outputs import prepare_output_dir
from sadnet_sfm.matching.fine import FineConfig, refine_matches
from sadnet_sfm.matching.guided import (
    DenseConfig,
    GuidedConfig,
    guided_hdm_match,
    local_consistency,
)
from sadnet_sfm.matching.hdm import HDMConfig, extract_features, hdm_match
from sadnet_sfm.registration.dense import dense_control_points
from sadnet_sfm.registration.pipeline import RegisterConfig, is_whole_image
from sadnet_sfm.registration.ransac import ransac_inliers
from sadnet_sfm.registration.select import fit_control_transform, subsample_controls
from sadnet_sfm.registration.warp import homography_backward_map, tps_backward_map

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

#: every method, in report order
METHODS = (
    "hdm", "hdm_plain", "identity", "dense_sift",
    "sift_roi", "orb_roi", "akaze_roi", "sift_full", "orb_full", "akaze_full",
)
#: the paper's Table II (38 registered MSRS pairs): mean matches, mean correct, accuracy
PAPER_ROWS = {
    "SA-DNet": (105.9, 72.4, 0.684),
    "MatchFormer": (58.4, 35.6, 0.610),
    "LoFTR": (26.7, 10.5, 0.393),
    "SP+SG": (16.9, 11.4, 0.675),
    "RIFT": (18.7, 14.5, 0.775),
    "R2D2": (0.9, 0.4, 0.444),
}
STRIDE = 8
CORRECT_PX = 8.0
TPS_REG = "ubre"
TPS_REG_FIXED = 0.05
#: per-axis noise of a grid-quantised match end (uniform over an 8 px cell): 8 / sqrt(12)
QUANT_STD = STRIDE / math.sqrt(12.0)
RANSAC_PX = 10.0
HDM_DESCRIPTOR = "folded_orient_ms"


# ----------------------------------------------------------------------------- baselines


def available_methods() -> tuple[str, ...]:
    """The methods of :data:`METHODS` this OpenCV build can run (OpenCV 5 moved AKAZE out of
    the main modules)."""
    return tuple(m for m in METHODS if not m.startswith("akaze") or hasattr(cv2, "AKAZE_create"))


def _mutual_bf(d0: np.ndarray, d1: np.ndarray, norm: int) -> np.ndarray:
    if d0 is None or d1 is None or len(d0) == 0 or len(d1) == 0:
        return np.zeros((0, 2), np.int64)
    bf = cv2.BFMatcher(norm, crossCheck=True)
    ms = bf.match(d0, d1)
    return np.asarray([(m.queryIdx, m.trainIdx) for m in ms], np.int64).reshape(-1, 2)


def _opencv_detector(name: str):
    if name == "sift":
        return cv2.SIFT_create(), cv2.NORM_L2
    if name == "orb":
        return cv2.ORB_create(nfeatures=5000), cv2.NORM_HAMMING
    if name == "akaze" and hasattr(cv2, "AKAZE_create"):
        return cv2.AKAZE_create(threshold=1e-4), cv2.NORM_HAMMING
    raise ValueError(f"unknown OpenCV method {name!r}")


def _opencv_match(name: str, ir: np.ndarray, vi: np.ndarray, mask0: np.ndarray,
                  mask1: np.ndarray, restrict: bool) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV keypoints + mutual NN; (pts0 (K, 2), pts1 (K, 2)) inside the sROIs."""
    det, norm = _opencv_detector(name)
    u0 = np.ascontiguousarray(np.clip(ir * 255.0 + 0.5, 0, 255).astype(np.uint8))
    u1 = np.ascontiguousarray(np.clip(vi * 255.0 + 0.5, 0, 255).astype(np.uint8))
    mk0 = mask0.astype(np.uint8) * 255 if restrict else None
    mk1 = mask1.astype(np.uint8) * 255 if restrict else None
    k0, d0 = det.detectAndCompute(u0, mk0)
    k1, d1 = det.detectAndCompute(u1, mk1)
    m = _mutual_bf(d0, d1, norm)
    if len(m) == 0:
        return np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32)
    p0 = np.asarray([k0[i].pt for i in m[:, 0]], np.float32)
    p1 = np.asarray([k1[j].pt for j in m[:, 1]], np.float32)
    inside = _in_mask(mask0, p0) & _in_mask(mask1, p1)
    return p0[inside], p1[inside]


def _in_mask(mask: np.ndarray, pts: np.ndarray) -> np.ndarray:
    h, w = mask.shape
    xi = np.floor(pts[:, 0] + 0.5).astype(np.int64)
    yi = np.floor(pts[:, 1] + 0.5).astype(np.int64)
    ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    out = np.zeros(len(pts), dtype=bool)
    out[ok] = mask[yi[ok], xi[ok]]
    return out


# ----------------------------------------------------------------------------- scoring


def _epe_after(p0: np.ndarray, p1: np.ndarray, ir: np.ndarray, vi: np.ndarray,
               inv_gt: np.ndarray, vi_mask: np.ndarray, none_epe: float,
               fine: FineConfig, dense: DenseConfig | None = None,
               min_inliers: int = RegisterConfig.min_inliers, whole: bool = False,
               reg_conf: RegisterConfig | None = None) -> dict:
    """Median EPE inside the visible sROI of transforms fitted on the RANSAC inliers of the
    matches (p0 in ir_warp, p1 in vi): TPS (reg by UBRE with the grid quantisation noise
    8 / sqrt(12) px), TPS (fixed reg 0.05, the former setting), least-squares
    homography, each on the grid positions and after the fine level (the infrared end of
    every inlier refined, :func:`sadnet_sfm.matching.fine.refine_matches`); with the dense
    stage also ``epe_registered``: the transform ``register`` fits by default
    (``whole``: the whole-image configuration). TPS fits use at most
    ``reg_conf.tps_max_points`` controls, as ``register``."""
    from sadnet_sfm.fusion.metrics import epe

    reg_conf = RegisterConfig() if reg_conf is None else reg_conf
    keys = ("epe_tps", "epe_tps_fixed", "epe_hom", "epe_tps_fine", "epe_tps_fixed_fine",
            "epe_hom_fine", "epe_tps_dense", "epe_hom_dense", "epe_registered")
    out = dict.fromkeys(keys, none_epe)
    out["epe_fallback"] = True
    out["num_dense"] = 0
    dense = DenseConfig(stride=0) if dense is None else dense
    if dense.stride <= 0:  # not run for this method
        out["epe_tps_dense"] = out["epe_hom_dense"] = out["epe_registered"] = None
    # min_inliers: what `register` accepts (else it fails); below it, scored unregistered
    if len(p0) < min_inliers:
        return out
    inl = ransac_inliers(p0, p1, model="homography", threshold=RANSAC_PX)
    if inl.sum() < min_inliers:
        return out
    out["epe_fallback"] = False
    vis = p1[inl].astype(np.float64)
    grid_ir = p0[inl].astype(np.float64)
    fine_ir = refine_matches(ir, vi, p0[inl], p1[inl], fine).astype(np.float64)
    d_vis, d_ir, used = dense_control_points(
        ir, vi, vi_mask, vis, fine_ir, dense, QUANT_STD, reg_conf.tps_max_points,
        reg_conf.whole_image_dense_max_dist_px if whole else 0.0,
        refine_radius=reg_conf.whole_image_refine_radius if whole else 0,
        refine_half_patch=reg_conf.whole_image_refine_half_patch,
        grow_rounds=reg_conf.whole_image_grow_rounds if whole else 0)
    out["num_dense"] = int(len(d_vis)) if used else 0
    sets = [("", vis, grid_ir, QUANT_STD), ("_fine", vis, fine_ir, QUANT_STD)]
    if dense.stride > 0:
        noise = dense.noise_std_px if used else QUANT_STD
        sets.append(("_dense", d_vis.astype(np.float64), d_ir.astype(np.float64), noise))
    for suffix, vis_pts, irp, noise in sets:
        for key, reg in (("epe_tps", TPS_REG), ("epe_tps_fixed", TPS_REG_FIXED)):
            if key + suffix not in out:
                continue
            try:
                bmap, _ = tps_backward_map(*subsample_controls(vis_pts, irp,
                                                               reg_conf.tps_max_points),
                                           vi_mask.shape, reg=reg, noise_std=noise)
                out[key + suffix] = float(epe(bmap, inv_gt, vi_mask)["median"])
            except ValueError as exc:
                logger.info("TPS fit failed (%s); scored as unregistered", exc)
        hom, _ = cv2.findHomography(vis_pts, irp, 0)
        if hom is not None:
            out["epe_hom" + suffix] = float(
                epe(homography_backward_map(hom, vi_mask.shape), inv_gt, vi_mask)["median"])
        if suffix == "_dense":
            try:
                bmap, name, _, _ = fit_control_transform(
                    vis_pts, irp, vi_mask.shape,
                    reg_conf.whole_image_transform if whole else reg_conf.transform, noise,
                    reg_conf.tps_reg, reg_conf.tps_step, reg_conf.tps_max_points,
                    reg_conf.homography_threshold, reg_conf.auto_gate_px,
                    reject_k=reg_conf.auto_reject_k)
                out["epe_registered"] = float(epe(bmap, inv_gt, vi_mask)["median"])
                out["registered_transform"] = name
            except ValueError as exc:
                logger.info("registration fit failed (%s); scored as unregistered", exc)
    return out


_NO_EPE = {k: None for k in ("epe_tps", "epe_tps_fixed", "epe_hom", "epe_tps_fine",
                              "epe_tps_fixed_fine", "epe_hom_fine", "epe_tps_dense",
                              "epe_hom_dense", "epe_registered")} | {"epe_fallback": False,
                                                                    "num_dense": 0}


def _summarise(rows: list[dict]) -> dict:
    n = len(rows)
    tm = sum(r["matches"] for r in rows)
    tc = sum(r["correct"] for r in rows)
    ratios = [r["correct"] / r["matches"] for r in rows if r["matches"]]

    def med(key: str) -> float | None:
        v = [r[key] for r in rows if r[key] is not None and math.isfinite(r[key])]
        return float(np.median(v)) if v else None

    return {
        "mean_matches": tm / n if n else 0.0,
        "mean_correct": tc / n if n else 0.0,
        "accuracy": tc / tm if tm else 0.0,
        "accuracy_mean_per_pair": float(np.mean(ratios)) if ratios else 0.0,
        "pairs_without_matches": int(sum(1 for r in rows if r["matches"] == 0)),
        "epe_median_px": med("epe_tps"),
        "epe_homography_median_px": med("epe_hom"),
        "epe_tps_fixed_reg_median_px": med("epe_tps_fixed"),
        "epe_fine_median_px": med("epe_tps_fine"),
        "epe_fine_homography_median_px": med("epe_hom_fine"),
        "epe_fine_tps_fixed_reg_median_px": med("epe_tps_fixed_fine"),
        "epe_dense_median_px": med("epe_tps_dense"),
        "epe_dense_homography_median_px": med("epe_hom_dense"),
        "epe_registered_median_px": med("epe_registered"),
        "epe_dense_tps_per_pair_px": [r["epe_tps_dense"] for r in rows],
        "num_dense_per_pair": float(np.mean([r["num_dense"] for r in rows])) if n else 0.0,
        "epe_fallback_pairs": int(sum(1 for r in rows if r["epe_fallback"])),
        "seconds_per_pair": float(np.mean([r["seconds"] for r in rows])) if n else 0.0,
    }


def _json_safe(obj):
    """NaN / inf -> None (strict JSON), recursively."""
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def _fmt(v: float | None, nd: int = 1) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def _markdown(res: dict) -> str:
    lines = [
        f"# Table II protocol: matching inside the sROI ({res['roi']})",
        "",
        f"Data: `{res['data_dir']}`; {res['num_pairs']} pairs evaluated, "
        f"{res['num_skipped']} skipped (no person box on both sides). sROI grid points per "
        f"pair (infrared, = most matches possible): {res['grid_points_per_pair']:.1f} "
        f"(visible: {res['grid_points_vi_per_pair']:.1f}). Window prior: "
        f"{res['window_px'] if res['window_px'] is not None else 'none'}. Correct = < 8 px. "
        "Accuracy = total correct / total matches (pooled). EPE: median over pairs of the "
        "median end-point error in the visible sROI after TPS (reg by UBRE with the grid "
        "quantisation noise) and a homography on the same RANSAC inliers, on the grid "
        "positions and after the fine level (infrared ends refined; the match counts are "
        f"the grid matches); no registration: {_fmt(res['epe_none_median_px'])} px.",
        "",
        "| method | matches | correct | accuracy | pairs w/o matches | EPE TPS px | EPE hom. px "
        "| EPE TPS fine px | EPE hom. fine px | EPE TPS dense px | EPE hom. dense px "
        "| EPE register px |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, r in res["methods"].items():
        lines.append(
            f"| {name} | {r['mean_matches']:.1f} | {r['mean_correct']:.1f} | "
            f"{r['accuracy']:.3f} | {r['pairs_without_matches']} | "
            f"{_fmt(r['epe_median_px'])} | {_fmt(r['epe_homography_median_px'])} | "
            f"{_fmt(r['epe_fine_median_px'])} | {_fmt(r['epe_fine_homography_median_px'])} | "
            f"{_fmt(r['epe_dense_median_px'], 2)} | "
            f"{_fmt(r['epe_dense_homography_median_px'], 2)} | "
            f"{_fmt(r['epe_registered_median_px'], 2)} |")
    lines += ["", "Paper, Table II (38 registered MSRS pairs, learned sROI, not this data):", "",
              "| method | matches | correct | accuracy |", "|---|---:|---:|---:|"]
    for name, (m, c, a) in PAPER_ROWS.items():
        lines.append(f"| {name} (paper) | {m:.1f} | {c:.1f} | {a:.3f} |")
    return "\n".join(lines) + "\n"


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
           descriptor_options: dict | None) -> _Confs:
    reg = RegisterConfig()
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
                           **_epe_after(empty, empty, ir, vi, None, vmask, none_epe,
                                        confs.fine, confs.dense if meth.startswith("hdm")
                                        else DenseConfig(stride=0))})
    logger.info("eval-matching %s: SAM found no sROI on a side", name)
    return none_epe


def _runners(base0: Any, base1: Any, ir: np.ndarray, vi: np.ndarray, mask0: np.ndarray,
             mask1: np.ndarray, confs: _Confs
             ) -> dict[str, Callable[[], tuple[np.ndarray, np.ndarray]]]:
    """Per method: a function returning its matched points (infrared, visible)."""

    def pts(m: np.ndarray, f0=base0, f1=base1) -> tuple[np.ndarray, np.ndarray]:
        return f0.keypoints[m[:, 0]], f1.keypoints[m[:, 1]]

    def identity() -> tuple[np.ndarray, np.ndarray]:
        p = base0.keypoints[_in_mask(mask1, base0.keypoints)]
        return p, p.copy()

    def dense_sift() -> tuple[np.ndarray, np.ndarray]:
        a = replace(base0, descriptors=confs.sift_desc(ir, base0.keypoints))
        b = replace(base1, descriptors=confs.sift_desc(vi, base1.keypoints))
        return pts(hdm_match(a, b, confs.sift)[0], a, b)

    runners: dict[str, Callable[[], tuple[np.ndarray, np.ndarray]]] = {
        "hdm": lambda: pts(guided_hdm_match(base0, base1, confs.guided)[0]),
        "hdm_plain": lambda: pts(hdm_match(base0, base1, confs.plain)[0]),
        "identity": identity,
        "dense_sift": dense_sift,
    }
    for det in ("sift", "orb", "akaze"):
        for restrict, tag in ((True, "roi"), (False, "full")):
            runners[f"{det}_{tag}"] = (lambda det=det, restrict=restrict:
                                       _opencv_match(det, ir, vi, mask0, mask1, restrict))
    return runners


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
    runners = _runners(base0, base1, ir, vi, mask0, mask1, confs)
    for meth in methods:
        t0 = time.perf_counter()
        p0, p1 = runners[meth]()
        secs = time.perf_counter() - t0
        ok = is_correct(p0, p1, pair.gt, CORRECT_PX) if len(p0) else np.zeros(0, bool)
        scores = (_epe_after(p0, p1, ir, vi, inv_gt, mask1, none_epe, confs.fine,
                             confs.dense if meth.startswith("hdm") else DenseConfig(stride=0),
                             confs.reg.min_inliers, whole, confs.reg)
                  if score_epe else _NO_EPE)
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
) -> dict:
    """Run the Table II protocol on an msrs_flow-like folder and write OUT/results.{json,md}.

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
    confs = _confs(window_px, stage1_options, descriptor, descriptor_options)
    run = _evaluate_pairs(data_dir, names, roi, classes, methods, confs, sam_weights,
                          sam_options, score_epe)
    skipped += run.skipped
    results = {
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
        "sam_weights": None if sam_weights is None else str(sam_weights),
        "sam_options": {k: str(v) for k, v in (sam_options or {}).items()},
        "stage1_options": dict(stage1_options or {}),
        "hdm_descriptor_options": {k: str(v) for k, v in (descriptor_options or {}).items()},
        "methods": {m: _summarise(run.rows[m]) for m in methods},
        "unavailable_methods": unavailable,
        "per_pair": {m: run.rows[m] for m in methods},
        "paper": {k: dict(zip(("mean_matches", "mean_correct", "accuracy"), v, strict=True))
                  for k, v in PAPER_ROWS.items()},
    }
    results = _json_safe(results)
    (out_dir / "results.json").write_text(json.dumps(results, indent=2, allow_nan=False))
    (out_dir / "results.md").write_text(_markdown(results))
    return results
