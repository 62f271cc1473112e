"""Train the learned cross-modal dense descriptor (``sadnet_sfm.models.xdesc``).

Registered infrared/visible pairs (default: the shared TNO and LLVIP sets; msrs_flow is
left for ``sadnet-sfm eval-matching``) give corresponding points for free: a random crop
of the visible image and the same region of the infrared image, the latter under a small
random affine warp (rotation <= 4 deg, scale <= 6 %, shift <= 6 px), both under random
intensity changes (the infrared inverted half the time, gamma 0.6-1.6). 96 points per
crop (half uniform, half where the visible gradient is strong); symmetric InfoNCE with the
other points of the crop as negatives; Adam with cosine decay.

    python pipelines/train_xdesc.py --out outputs/xdesc.pt
    sadnet-sfm eval-matching --data ../shared/data/ir_vis/msrs_flow --out OUT \
        --descriptor learned_xmodal --descriptor-weights outputs/xdesc.pt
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
import torch  # noqa: E402

from sadnet_sfm.models.checkpoint import fit  # noqa: E402
from sadnet_sfm.models.xdesc import XDesc, XDescConfig, info_nce, save_xdesc  # noqa: E402

SHARED = REPO.parent / "shared" / "data" / "ir_vis"
EXTS = {".jpg", ".jpeg", ".png", ".bmp"}


def _grey(path: Path, max_side: int) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        sys.exit(f"error: cannot read {path}")
    s = max_side / max(img.shape)
    if s < 1.0:
        img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    return img.astype(np.float32) / 255.0


def registered_pairs(max_side: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(ir, vi) grey pairs of the shared TNO (ir/, vi/) and LLVIP (*_ir/, *_vi/) sets."""
    folders = [(SHARED / "tno" / "ir", SHARED / "tno" / "vi")]
    for split in ("Train", "Test"):
        folders.append((SHARED / "llvip" / f"{split}_LLVIP_ir",
                        SHARED / "llvip" / f"{split}_LLVIP_vi"))
    out = []
    for ir_dir, vi_dir in folders:
        if not ir_dir.is_dir():
            continue
        for p in sorted(ir_dir.iterdir()):
            q = vi_dir / p.name
            if p.suffix.lower() in EXTS and q.is_file():
                ir, vi = _grey(p, max_side), _grey(q, max_side)
                if ir.shape == vi.shape and min(ir.shape) >= 200:
                    out.append((ir, vi))
    return out


def _sample_crop(ir: np.ndarray, vi: np.ndarray, size: int, n: int, rng: np.random.Generator):
    h, w = vi.shape
    ox, oy = rng.integers(0, w - size + 1), rng.integers(0, h - size + 1)
    vi_c = vi[oy:oy + size, ox:ox + size]
    a = np.radians(rng.uniform(-4, 4))
    s = rng.uniform(0.94, 1.06)
    c = size / 2.0
    R = s * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    t = np.array([ox + c, oy + c]) + rng.uniform(-6, 6, 2) - R @ np.array([c, c])
    M = np.hstack([R, t[:, None]])  # infrared crop pixel y -> infrared image pixel M y
    ir_c = cv2.warpAffine(ir, M, (size, size), flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REFLECT)
    gx = cv2.Sobel(vi_c, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(vi_c, cv2.CV_32F, 0, 1)
    mag = np.sqrt(gx * gx + gy * gy)[16:-16, 16:-16].ravel() + 1e-6
    k = n // 2
    idx = rng.choice(mag.size, k, replace=False, p=mag / mag.sum())
    strong = np.stack([idx % (size - 32), idx // (size - 32)], 1) + 16.0
    uniform = rng.uniform(16, size - 16, (n - k, 2))
    p_vi = np.concatenate([strong, uniform]).astype(np.float64)
    # scene point at visible crop p = image pixel p + o = infrared image pixel M y
    Rinv = np.linalg.inv(R)
    p_ir = (p_vi + np.array([ox, oy]) - t) @ Rinv.T
    return ir_c, vi_c, p_ir.astype(np.float32), p_vi.astype(np.float32)


def _jitter(img: np.ndarray, rng: np.random.Generator, invert: bool) -> np.ndarray:
    out = 1.0 - img if invert and rng.random() < 0.5 else img
    return np.clip(out, 0, 1) ** rng.uniform(0.6, 1.6)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--crop", type=int, default=192)
    ap.add_argument("--points", type=int, default=96)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--max-side", type=int, default=640)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--overwrite", action="store_true")
    args = ap.parse_args()
    if args.out.exists() and not args.overwrite:
        sys.exit(f"error: {args.out} exists; pass --overwrite to replace it")
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    pairs = registered_pairs(args.max_side)
    if not pairs:
        sys.exit(f"error: no registered pairs found under {SHARED}")
    print(f"{len(pairs)} registered pairs", flush=True)
    model = XDesc(XDescConfig())
    size = (args.crop, args.crop)

    def batch_loss(step: int) -> torch.Tensor:
        irs, vis, pis, pvs = [], [], [], []
        for _ in range(args.batch):
            ir, vi = pairs[rng.integers(len(pairs))]
            a, b, pa, pb = _sample_crop(ir, vi, args.crop, args.points, rng)
            irs.append(_jitter(a, rng, True))
            vis.append(_jitter(b, rng, False))
            pis.append(pa)
            pvs.append(pb)
        x_ir = torch.from_numpy(np.stack(irs)[:, None].astype(np.float32))
        x_vi = torch.from_numpy(np.stack(vis)[:, None].astype(np.float32))
        d_ir = XDesc.sample(model(x_ir), torch.from_numpy(np.stack(pis)), size)
        d_vi = XDesc.sample(model(x_vi), torch.from_numpy(np.stack(pvs)), size)
        return info_nce(d_ir, d_vi)

    stats = fit(model, batch_loss, args.steps, args.lr)
    meta = {"steps": args.steps, "batch": args.batch, "crop": args.crop, "points": args.points,
            "lr": args.lr, "seed": args.seed, "num_pairs": len(pairs), **stats}
    save_xdesc(model, args.out, meta)
    print(f"wrote {args.out}: {json.dumps(meta)}")


if __name__ == "__main__":
    main()
