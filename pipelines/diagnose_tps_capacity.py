"""Diagnostic: what TPS (eq. 24) and a homography can reach inside the msrs_flow sROIs when
the control points come from the ground truth itself.

For each pair with a person on both sides (the ``eval-matching`` protocol's sROIs), control
points every 4 px inside the visible sROI are mapped into ``ir_warp`` by the ground-truth
flow, disturbed (none; i.i.d. Gaussian noise of 1 and 2 px; 1 px noise plus a constant
offset of 3.85 px in a random direction, the median misregistration of the person boxes
measured between the *registered* ``ir/`` and ``vi/`` images), and a TPS (UBRE
regularisation with the true noise level, or the dense stage's ``noise_std_px`` for exact
points) and a least-squares homography are fitted on them. The median end-point error
inside the visible sROI is what eval-matching reports. This separates the transforms'
capacity from the matches' errors: it is not a registration method (it uses the truth).

    python pipelines/diagnose_tps_capacity.py --data ../shared/data/ir_vis/msrs_flow
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import cv2  # noqa: E402

from sadnet_sfm.fusion.metrics import epe  # noqa: E402
from sadnet_sfm.matching.guided import DenseConfig  # noqa: E402
from sadnet_sfm.registration.msrs import (  # noqa: E402
    evaluation_pairs,
    invert_map,
    load_pair,
    sroi_masks,
)
from sadnet_sfm.registration.warp import homography_backward_map, tps_backward_map  # noqa: E402

CASES = (("exact", 0.0, 0.0), ("iid_1px", 1.0, 0.0), ("iid_2px", 2.0, 0.0),
         ("offset_3.85px_iid_1px", 1.0, 3.85))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="a folder laid out like msrs_flow")
    ap.add_argument("--step", type=int, default=4, help="control-point spacing (px)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, help="write per-pair figures here")
    args = ap.parse_args()
    if not args.data.is_dir():
        sys.exit(f"error: {args.data} is not a folder")
    names, _ = evaluation_pairs(args.data)
    rng = np.random.default_rng(args.seed)
    exact_noise = DenseConfig().noise_std_px
    rows = []
    for name in names:
        pair = load_pair(args.data, name)
        masks = sroi_masks(pair)
        if masks is None:
            continue
        vi_mask = masks[1]
        inv_gt = invert_map(pair.gt)
        ys, xs = np.nonzero(vi_mask)
        sel = (ys % args.step == 0) & (xs % args.step == 0)
        vis = np.stack([xs[sel], ys[sel]], axis=1).astype(np.float64)
        ir_true = inv_gt[ys[sel], xs[sel]].astype(np.float64)
        row = {"name": name, "num_points": int(len(vis))}
        for label, sigma, offset in CASES:
            a = rng.uniform(0.0, 2.0 * np.pi)
            pts = ir_true + offset * np.array([np.cos(a), np.sin(a)])
            if sigma > 0:
                pts = pts + rng.normal(0.0, sigma, pts.shape)
            bmap, _ = tps_backward_map(vis, pts, vi_mask.shape, reg="ubre",
                                       noise_std=sigma if sigma > 0 else exact_noise)
            H, _ = cv2.findHomography(vis, pts, 0)
            row[label] = {
                "tps": float(epe(bmap, inv_gt, vi_mask)["median"]),
                "homography": float(epe(homography_backward_map(H, vi_mask.shape), inv_gt,
                                        vi_mask)["median"]),
            }
        rows.append(row)
        print(name, row["num_points"], "  ".join(
            f"{k} {row[k]['tps']:.2f}/{row[k]['homography']:.2f}" for k, *_ in CASES))
    print(f"\nmedian EPE inside the visible sROI, TPS / homography, {len(rows)} pairs:")
    summary = {}
    for label, *_ in CASES:
        t = np.median([r[label]["tps"] for r in rows])
        h = np.median([r[label]["homography"] for r in rows])
        wins = sum(r[label]["tps"] < r[label]["homography"] for r in rows)
        summary[label] = {"tps": float(t), "homography": float(h), "tps_better_pairs": wins}
        print(f"  {label}: {t:.2f} / {h:.2f} px (TPS better on {wins} of {len(rows)})")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"summary": summary, "pairs": rows}, indent=2))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
