"""Summary and Markdown of the Table II evaluation
(:mod:`sadnet_sfm.registration.eval_matching`): per-method means over the pairs, strict JSON,
``results.md``."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["PAPER_ROWS", "summarise", "json_safe", "markdown"]

PAPER_ROWS = {
    "SA-DNet": (105.9, 72.4, 0.684),
    "MatchFormer": (58.4, 35.6, 0.610),
    "LoFTR": (26.7, 10.5, 0.393),
    "SP+SG": (16.9, 11.4, 0.675),
    "RIFT": (18.7, 14.5, 0.775),
    "R2D2": (0.9, 0.4, 0.444),
}


def summarise(rows: list[dict]) -> dict:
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


def json_safe(obj):
    """NaN / inf -> None (strict JSON), recursively."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def _fmt(v: float | None, nd: int = 1) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def markdown(res: dict) -> str:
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

