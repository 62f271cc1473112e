"""Benchmark: fusion methods on registered infrared/visible pairs (no training data).

For every pair of the given folders (``ir/`` + ``vi/`` with the same names; default: the
shared TNO set and msrs_flow's registered ``ir/`` / ``vi/``, neither used by
``pipelines/train_ifm.py``), each fuser fuses the grey infrared with the visible luminance.
Figures per fused image F (``sadnet_sfm.fusion.metrics``, whole image, grey levels 0-255):
AG, EI and CT of F (no-reference: sharpness, edges, contrast); MI(F, IR) + MI(F, VI) (bits)
and the mean of SSIM(F, IR) and SSIM(F, VI) (how much of each source F keeps); seconds.
Table: mean over pairs, and for each metric the pairs on which each fuser beats the
weight-free default (laplacian).

    python pipelines/bench_fusion.py --ifm-weights outputs/ifm.pt --out outputs/bench_fusion
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import cv2  # noqa: E402

from sadnet_sfm.fusion import get_fuser  # noqa: E402
from sadnet_sfm.fusion.metrics import (  # noqa: E402
    average_gradient,
    contrast,
    edge_intensity,
    mutual_information,
    ssim,
)

SHARED = REPO.parent / "shared" / "data" / "ir_vis"
DEFAULT_SETS = [SHARED / "tno", SHARED / "msrs_flow"]
METRICS = ("AG", "EI", "CT", "MI_sum", "SSIM_mean")


def pairs_of(folder: Path) -> list[tuple[Path, Path]]:
    ir_dir, vi_dir = folder / "ir", folder / "vi"
    if not ir_dir.is_dir() or not vi_dir.is_dir():
        sys.exit(f"error: {folder} needs ir/ and vi/ folders of registered pairs")
    return [(p, vi_dir / p.name) for p in sorted(ir_dir.iterdir())
            if (vi_dir / p.name).is_file()]


def grey01(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        sys.exit(f"error: cannot read {path}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32) / 255.0


def scores(fused: np.ndarray, ir: np.ndarray, vi: np.ndarray) -> dict[str, float]:
    return {"AG": average_gradient(fused), "EI": edge_intensity(fused), "CT": contrast(fused),
            "MI_sum": mutual_information(fused, ir) + mutual_information(fused, vi),
            "SSIM_mean": 0.5 * (ssim(fused, ir) + ssim(fused, vi))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", type=Path, nargs="+", default=DEFAULT_SETS)
    ap.add_argument("--ifm-weights", type=Path, default=None, help="adds the 'ifm' fuser")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    fusers = {"laplacian": get_fuser("laplacian"), "average": get_fuser("average")}
    if args.ifm_weights is not None:
        fusers["ifm"] = get_fuser("ifm", weights=args.ifm_weights)
    rows: dict[str, list[dict]] = {n: [] for n in fusers}
    names = []
    for folder in args.sets:
        for ir_path, vi_path in pairs_of(folder):
            ir, vi = grey01(ir_path), grey01(vi_path)
            if ir.shape != vi.shape:
                print(f"skipping {ir_path}: sizes differ {ir.shape} vs {vi.shape}")
                continue
            names.append(f"{folder.name}/{ir_path.name}")
            for n, f in fusers.items():
                t = time.perf_counter()
                fused = f(ir, vi)
                dt = time.perf_counter() - t
                rows[n].append({**scores(fused, ir, vi), "seconds": dt})
    if not names:
        sys.exit("error: no pairs found")
    summary = {}
    for n, rs in rows.items():
        summary[n] = {k: float(np.mean([r[k] for r in rs])) for k in (*METRICS, "seconds")}
        summary[n]["beats_laplacian"] = {
            k: int(sum(r[k] > b[k] for r, b in zip(rs, rows["laplacian"], strict=True)))
            for k in METRICS}
    lines = [f"Machine: {platform.machine()}, {os.cpu_count()} cores; {len(names)} pairs "
             f"({', '.join(str(s) for s in args.sets)})", "",
             "| fuser | " + " | ".join(METRICS) + " | s / pair | pairs better than laplacian "
             "(" + ", ".join(METRICS) + ") |",
             "|---|" + "---:|" * (len(METRICS) + 2)]
    for n, s in summary.items():
        lines.append(f"| {n} | " + " | ".join(f"{s[k]:.3f}" for k in METRICS)
                     + f" | {s['seconds']:.2f} | "
                     + ", ".join(str(s["beats_laplacian"][k]) for k in METRICS) + " |")
    table = "\n".join(lines)
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_fusion.json").write_text(json.dumps(
        {"pairs": names, "summary": summary, "rows": rows,
         "ifm_weights": str(args.ifm_weights) if args.ifm_weights else None}, indent=2))
    (args.out / "bench_fusion.md").write_text(table + "\n")


if __name__ == "__main__":
    main()
