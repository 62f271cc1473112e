"""Benchmark of the HOL / chi^2 / HDM matching core (paper eqs. 9-16).

Builds a realistic synthetic pair per size: a textured image with a blob-shaped sROI (union
of ellipses) and a copy warped by a small similarity, extracts sROI grid features (DoG
refinement + RootSIFT + HOL) and times every stage. Prints a markdown table.

Usage:
    .venv/bin/python pipelines/bench_hdm.py [--sizes 2000 5000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

import cv2
import numpy as np
import torch

from sadnet_sfm.features import get_descriptor
from sadnet_sfm.matching import (
    HDMConfig,
    chi2_cost,
    chi2_cost_fast,
    extract_features,
    hdm_match,
    hol_descriptors,
)

STRIDE = 8


def blob_mask(cells: int, rng: np.random.Generator) -> np.ndarray:
    """bool (H, W) union of random ellipses covering about ``cells`` stride-8 cells."""
    side = int(np.sqrt(cells * 1.6) * STRIDE)
    h, w = int(side * 0.8) + 64, side + 64
    for scale in np.linspace(0.7, 1.3, 25):
        m = np.zeros((h, w), np.uint8)
        cx, cy = w / 2, h / 2
        r = scale * side / 2
        sub = np.random.default_rng(int(rng.integers(1 << 30)) if scale == 0.7 else 0)
        for _ in range(5):
            ax = (r * sub.uniform(0.4, 0.8), r * sub.uniform(0.3, 0.6))
            c = (cx + sub.uniform(-0.35, 0.35) * r, cy + sub.uniform(-0.25, 0.25) * r)
            cv2.ellipse(
                m,
                (int(c[0]), int(c[1])),
                (int(ax[0]), int(ax[1])),
                sub.uniform(0, 180),
                0,
                360,
                1,
                -1,
            )
        if (
            m[: h // 8 * 8, : w // 8 * 8].reshape(h // 8, 8, w // 8, 8).mean((1, 3)) >= 0.5
        ).sum() >= cells:
            return m.astype(bool)
    return m.astype(bool)


def texture(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """float32 (H, W) multi-scale smoothed noise in [0, 1]."""
    img = np.zeros((h, w), np.float32)
    for s, a in ((1.5, 0.5), (4.0, 1.0), (12.0, 1.5)):
        n = cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), s)
        img += a * n / n.std()
    img -= img.min()
    return img / img.max()


def timeit(fn: Callable[[], object], repeat: int) -> tuple[float, object]:
    """Best wall time of ``repeat`` runs (after one warm-up run) and the last result."""
    out = fn()
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def bench(n: int, repeat: int, exact_rows: int) -> list[tuple[str, float, str]]:
    rng = np.random.default_rng(n)
    mask0 = blob_mask(n, rng)
    h, w = mask0.shape
    img0 = texture(h, w, rng)
    a = cv2.getRotationMatrix2D((w / 2, h / 2), 3.0, 1.02)
    a[:, 2] += (5.3, -2.6)
    img1 = cv2.warpAffine(img0, a, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    mask1 = cv2.warpAffine(mask0.astype(np.uint8), a, (w, h), flags=cv2.INTER_NEAREST) > 0
    desc = get_descriptor("rootsift")
    t_feat, f0 = timeit(lambda: extract_features(img0, mask0, desc, STRIDE), 1)
    f1 = extract_features(img1, mask1, desc, STRIDE)
    m, nn = len(f0), len(f1)
    rows: list[tuple[str, float, str]] = []
    rows.append((f"extract_features (grid+RootSIFT+HOL, {m} pts)", t_feat, ""))
    t_hol, _ = timeit(lambda: hol_descriptors(f0.cell_mask, f0.cells), repeat)
    rows.append(("hol_descriptors", t_hol, ""))
    sub = f0.hol[:exact_rows]
    t_ex, c_ex = timeit(lambda: chi2_cost(sub, f1.hol), 1)
    t_ex_full = t_ex * m / sub.shape[0]
    rows.append((f"chi2_cost exact (extrapolated from {sub.shape[0]} rows)", t_ex_full, "1.00x"))
    t_fast, c_fast = timeit(lambda: chi2_cost_fast(f0.hol, f1.hol), repeat)
    err = float(np.abs(c_fast[: sub.shape[0]] - c_ex).max())
    rows.append(("chi2_cost_fast", t_fast, f"{t_ex_full / t_fast:.0f}x faster, max err {err:.1e}"))
    # ground truth: warped keypoints
    kp0 = np.c_[f0.keypoints, np.ones(m)] @ a.T
    confs = {
        "hdm_match no HOL (S_deep MNN)": HDMConfig(use_hol=False),
        "hdm_match dense (candidates=0)": HDMConfig(candidates=0),
        "hdm_match pruned (default)": HDMConfig(),
    }
    # Round-robin over the configurations so that a change of machine load hits all alike.
    best = dict.fromkeys(confs, np.inf)
    out = {}
    for _ in range(repeat + 1):
        for name, conf in confs.items():
            t = time.perf_counter()
            out[name] = hdm_match(f0, f1, conf)
            best[name] = min(best[name], time.perf_counter() - t)
    base = best["hdm_match no HOL (S_deep MNN)"]
    for name, (mt, _) in out.items():
        err_px = np.linalg.norm(kp0[mt[:, 0]] - f1.keypoints[mt[:, 1]], axis=1)
        note = f"{len(mt)} matches, {np.mean(err_px < STRIDE):.1%} within 8 px"
        if best[name] != base:
            note += f", {best[name] / base:.1f}x the no-HOL time"
        rows.append((name, best[name], note))
    return [(f"{m}x{nn}", *r) for r in rows]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[2000, 5000])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--exact-rows", type=int, default=300)
    args = parser.parse_args()
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(
        f"torch threads: {torch.get_num_threads()}, cv2 threads: {cv2.getNumThreads()}, "
        f"load average before: {load}\n"
    )
    print("| points (M x N) | stage | time [s] | notes |")
    print("|---|---|---:|---|")
    for n in args.sizes:
        for size, stage, t, note in bench(n, args.repeat, args.exact_rows):
            print(f"| {size} | {stage} | {t:.4f} | {note} |", flush=True)
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"\nload average after: {load} (best-of-{args.repeat + 1} wall times)")


if __name__ == "__main__":
    main()
