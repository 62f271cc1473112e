"""Train the IFM fusion auto-encoder (``sadnet_sfm.models.ifm``), the paper's second stage.

Image reconstruction of single grey images with ``0.3 (1 - SSIM) + 0.7 L1`` (eqs. 20-22),
Adam. The paper used 20,000 COCO images at lr 1e-4 for 5 epochs; here the images are
whatever folders are given (default: the shared LLVIP pairs, both modalities, and the fox
and lego photos; TNO and msrs_flow are left for ``pipelines/bench_fusion.py``), sampled as
random crops at random scales with flips.

    python pipelines/train_ifm.py --out outputs/ifm.pt            # shared data
    python pipelines/train_ifm.py --images DIR [DIR ...] --out W  # your own images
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
from sadnet_sfm.models.ifm import IFM, IFMConfig, ifm_loss, save_ifm  # noqa: E402

EXTS = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff"}
SHARED = REPO.parent / "shared" / "data"
DEFAULT_DIRS = [SHARED / "ir_vis" / "llvip", SHARED / "multiview" / "fox" / "images",
                SHARED / "multiview" / "lego"]


def read_grey(path: Path, max_side: int) -> np.ndarray | None:
    """Grey float32 [0, 1], RGBA composited on mid-grey, longest side <= max_side."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        return None
    img = img.astype(np.float32) / (65535.0 if img.dtype == np.uint16 else 255.0)
    if img.ndim == 3 and img.shape[2] == 4:
        a = img[..., 3:4]
        img = img[..., :3] * a + 0.5 * (1.0 - a)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    s = max_side / max(img.shape)
    if s < 1.0:
        img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    return img


def collect(dirs: list[Path], max_side: int) -> tuple[list[np.ndarray], list[str]]:
    images, names = [], []
    for d in dirs:
        if not d.exists():
            sys.exit(f"error: image folder {d} does not exist (pass --images DIR ...)")
        for p in sorted(d.rglob("*")):
            if p.suffix.lower() in EXTS:
                img = read_grey(p, max_side)
                if img is not None and min(img.shape) >= 64:
                    images.append(img)
                    names.append(str(p))
    return images, names


def batch(images: list[np.ndarray], size: int, n: int, rng: np.random.Generator) -> torch.Tensor:
    out = np.empty((n, 1, size, size), np.float32)
    for k in range(n):
        img = images[rng.integers(len(images))]
        s = rng.uniform(max(size / min(img.shape), 0.35), 1.0)
        if s < 1.0:
            img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        y = rng.integers(img.shape[0] - size + 1)
        x = rng.integers(img.shape[1] - size + 1)
        crop = img[y:y + size, x:x + size]
        if rng.random() < 0.5:
            crop = crop[:, ::-1]
        out[k, 0] = crop
    return torch.from_numpy(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--images", type=Path, nargs="+", default=None,
                    help="image folders (searched recursively; default: shared LLVIP, fox, lego)")
    ap.add_argument("--out", type=Path, required=True, help="checkpoint to write")
    ap.add_argument("--steps", type=int, default=1200)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--crop", type=int, default=96)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--max-side", type=int, default=640, help="images are first resized to this")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = default)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--overwrite", action="store_true")
    args = ap.parse_args()
    if args.out.exists() and not args.overwrite:
        sys.exit(f"error: {args.out} exists; pass --overwrite to replace it")
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    dirs = args.images or DEFAULT_DIRS
    images, names = collect(dirs, args.max_side)
    if not images:
        sys.exit(f"error: no readable images of at least 64 px in {', '.join(map(str, dirs))}")
    print(f"{len(images)} training images from {', '.join(map(str, dirs))}", flush=True)
    model = IFM(IFMConfig())

    def batch_loss(step: int) -> torch.Tensor:
        x = batch(images, args.crop, args.batch, rng)
        return ifm_loss(model(x), x)

    stats = fit(model, batch_loss, args.steps, args.lr)
    meta = {"steps": args.steps, "batch": args.batch, "crop": args.crop, "lr": args.lr,
            "seed": args.seed, "num_images": len(images),
            "folders": [str(d) for d in dirs], **stats}
    save_ifm(model, args.out, meta)
    print(f"wrote {args.out}: {json.dumps(meta)}")


if __name__ == "__main__":
    main()
