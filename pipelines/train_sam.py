"""Train the infrared/visible SAM network (``sadnet_sfm.models.sam``) on msrs_seg.

Pseudo-labels from the human boxes (``datasets/msrs_seg.py``: hot region inside each
infrared box, background elsewhere; the registered visible image takes its infrared
partner's label, ``--vi-labels grabcut`` for GrabCut in its own boxes; cached next to the
output), one grey input channel, both modalities, the training part of the name split
(validation: ``python pipelines/bench_sam.py validate --weights W``). Each image is resized
by ``--input-scale`` (default 2, stored in the weights: the network's 1/8 grid is then 1/4
of the original pixels, which small people need); ``--out-stride 4`` / ``2`` (default 8 =
the paper's head) adds skips from the backbone's 1/4 (/ 1/2) features before the sigmoid
(``models/sam.py``). Random crops of the standardised image (half of them near a labelled
object: a random labelled pixel, or with ``--sample objects`` each object equally likely,
so small people count as much as large ones)
with scale 0.8-1.25, horizontal flips and contrast 0.8-1.25 / brightness +-0.1; targets
are the labels averaged over each output cell; weighted BCE (w = 0.7; ``--loss`` focal /
+dice: its focal form, plus a soft Dice per labelled object), Adam with cosine
decay. At the end the decision threshold
and minimum component area are chosen on the training infrared images (best person box
F1; thresholds 0.2-0.7 x minimum areas 0-160 px, with a +dice loss 0.2-0.9 x 0-320 px;
``--calibrate-thresholds`` / ``--calibrate-min-areas``) and stored in the weights
(``--no-calibrate``: 0.5 / none).
Checkpoints every ``--checkpoint-every`` steps to ``OUT.ckpt`` (``--resume`` continues from it;
``--snapshots`` also writes ``OUT.stepN.pt``), the loss every ``--log-every`` steps to
``OUT.log.jsonl``.

    python pipelines/train_sam.py --data ../shared/data/ir_vis/msrs_seg --out W.pt \
        [--classes person,car] [--attention both|lws|aesp]
    # weighted BCE plus a soft Dice per labelled object (not better on box recall)
    python pipelines/train_sam.py ... --loss bce+dice
    sadnet-sfm register IR VIS --out OUT --roi sam --sam-weights W.pt
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import cv2  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

from datasets.msrs_seg import CALIBRATION_MIN_AREAS as DATASET_MIN_AREAS  # noqa: E402
from datasets.msrs_seg import CALIBRATION_THRESHOLDS as DATASET_THRESHOLDS  # noqa: E402
from datasets.msrs_seg import (  # noqa: E402
    cached_labels,
    calibrate,
    list_names,
    load_images,
    parse_classes,
    split_names,
)
from sadnet_sfm.models.sam import (  # noqa: E402
    CALIBRATION_MIN_AREAS,
    CALIBRATION_THRESHOLDS,
    SAM,
    SamConfig,
    focal_bce,
    object_dice,
    object_regions,
    save_sam,
    standardise,
    weighted_bce,
)

LOSSES = ("bce", "focal", "bce+dice", "focal+dice")
THRESHOLDS, MIN_AREAS = CALIBRATION_THRESHOLDS, CALIBRATION_MIN_AREAS


def object_centres(lab: np.ndarray) -> np.ndarray:
    """(N, 2) float (row, col) centres of the 8-connected components of the union of the
    bool (K, H, W) labels (one per labelled object, whatever its size)."""
    from scipy import ndimage

    comps, n = ndimage.label(lab.any(axis=0), structure=np.ones((3, 3), bool))
    if n == 0:
        return np.zeros((0, 2))
    return np.asarray(ndimage.center_of_mass(np.ones_like(comps), comps, range(1, n + 1)))


def sample(image: np.ndarray, lab: np.ndarray, crop: tuple[int, int],
           rng: np.random.Generator, input_scale: float = 1.0, stride: int = 8,
           centres: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One augmented crop of the uint8 (H, W) grey or (H, W, 3) RGB image resized by
    ``input_scale`` x U(0.8, 1.25): float32 (C, h, w) image, float32 (K, h / stride,
    w / stride) cell targets. Half of the crops are centred (+- a third of the crop) near
    a labelled object: one of ``centres`` ((N, 2) original-pixel (row, col), each object
    equally likely, so small people are seen as often as large ones) when given, else a
    random labelled pixel."""
    s = input_scale * rng.uniform(0.8, 1.25)
    h0, w0 = image.shape[:2]
    hs, ws = max(crop[0], round(h0 * s)), max(crop[1], round(w0 * s))
    img = cv2.resize(standardise(image.astype(np.float32) / 255.0), (ws, hs),
                     interpolation=cv2.INTER_LINEAR)
    lab_s = np.stack([cv2.resize(c.astype(np.float32), (ws, hs), interpolation=cv2.INTER_LINEAR)
                      for c in lab])
    ch, cw = crop
    if centres is not None:
        pos = np.rint(np.asarray(centres, np.float64).reshape(-1, 2) * [hs / h0, ws / w0])
        pos = pos.astype(int)
    else:
        pos = np.argwhere(lab_s.max(axis=0) > 0.5)
    if len(pos) and rng.random() < 0.5:
        cy, cx = pos[rng.integers(len(pos))] + rng.integers(-cw // 3, cw // 3 + 1, 2)
        y0 = int(np.clip(cy - ch // 2, 0, hs - ch))
        x0 = int(np.clip(cx - cw // 2, 0, ws - cw))
    else:
        y0, x0 = int(rng.integers(0, hs - ch + 1)), int(rng.integers(0, ws - cw + 1))
    img = img[y0:y0 + ch, x0:x0 + cw]
    lab_s = lab_s[:, y0:y0 + ch, x0:x0 + cw]
    if rng.random() < 0.5:
        img, lab_s = img[:, ::-1], lab_s[:, :, ::-1]
    img = (img - 0.5) * rng.uniform(0.8, 1.25) + 0.5 + rng.uniform(-0.1, 0.1)
    cells = lab_s.reshape(lab_s.shape[0], ch // stride, stride, cw // stride,
                          stride).mean(axis=(2, 4))
    img = img[None] if img.ndim == 2 else img.transpose(2, 0, 1)
    return np.ascontiguousarray(img), np.ascontiguousarray(cells)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="msrs_seg-like folder")
    ap.add_argument("--out", type=Path, required=True, help="weights file to write")
    ap.add_argument("--classes", default="person", help="comma separated: person,bicycle,car")
    ap.add_argument("--attention", choices=["both", "lws", "aesp"], default="both")
    ap.add_argument("--in-channels", type=int, choices=[1, 3], default=1,
                    help="1: grey input (the paper); 3: RGB (infrared as R = G = B)")
    ap.add_argument("--width", type=int, default=8, help="backbone width")
    ap.add_argument("--out-stride", type=int, choices=[8, 4, 2], default=8,
                    help="output stride: 8 = the paper's 1/8 head; 4 / 2 = skips from the "
                         "backbone's 1/4 / 1/2 features before the sigmoid")
    ap.add_argument("--sample", choices=["objects", "pixels"], default="pixels",
                    help="crops near a labelled object: each labelled pixel equally likely "
                         "(pixels) or each object (objects)")
    ap.add_argument("--dim", type=int, default=24, help="attention width d")
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--batch", type=int, default=6)
    ap.add_argument("--crop", default="256,256", help="crop height,width (multiples of 8)")
    ap.add_argument("--lr", type=float, default=2e-3, help="Adam learning rate (paper: 1e-3)")
    ap.add_argument("--w", type=float, default=0.7, help="positive weight of the BCE")
    ap.add_argument("--loss", choices=LOSSES, default="bce",
                    help="bce: the paper's weighted BCE; focal: its focal form; +dice: plus a "
                         "soft Dice per labelled object (every person counts the same)")
    ap.add_argument("--gamma", type=float, default=2.0, help="focal exponent (--loss focal*)")
    ap.add_argument("--dice-weight", type=float, default=1.0,
                    help="weight of the per-object Dice term (--loss *+dice)")
    ap.add_argument("--modalities", default="ir,vi")
    ap.add_argument("--input-scale", type=float, default=2.0,
                    help="images are resized by this factor before the network")
    ap.add_argument("--vi-labels", choices=["ir", "grabcut"], default="ir",
                    help="visible labels: the infrared partner's (registered pairs) or "
                         "GrabCut in the visible boxes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--checkpoint-every", type=int, default=500)
    ap.add_argument("--log-every", type=int, default=20)
    ap.add_argument("--snapshots", action="store_true",
                    help="also write the weights at every checkpoint to OUT.stepN.pt")
    ap.add_argument("--device", default=None, help="default: cuda when present, else cpu")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ap.add_argument("--label-cache", type=Path, default=None,
                    help="pseudo-label cache (.npz; default OUT.labels.npz)")
    ap.add_argument("--no-calibrate", action="store_true",
                    help="keep threshold 0.5 / no minimum area instead of choosing them on "
                         "the training infrared images (person box F1)")
    ap.add_argument("--calibrate-thresholds", default=None,
                    help="comma separated thresholds tried by the calibration (default: "
                         "0.2-0.7, with a +dice loss 0.2-0.9)")
    ap.add_argument("--calibrate-min-areas", default=None,
                    help="comma separated minimum component areas tried by the calibration "
                         "(default: 0-160 px, with a +dice loss 0-320 px)")
    ap.add_argument("--resume", action="store_true", help="continue from OUT.ckpt")
    ap.add_argument("--overwrite", action="store_true")
    args = ap.parse_args()
    try:
        classes = parse_classes(args.classes)
        crop = tuple(int(v) for v in args.crop.split(","))
        if len(crop) != 2 or any(c % 8 or c < 64 for c in crop):
            raise ValueError(f"--crop {args.crop!r} must be two multiples of 8, >= 64")
        conf = SamConfig(in_channels=args.in_channels, width=args.width, dim=args.dim,
                         attention=args.attention, classes=classes,
                         input_scale=args.input_scale, out_stride=args.out_stride)
        dice = args.loss.endswith("+dice")
        cal_t = (tuple(float(v) for v in args.calibrate_thresholds.split(","))
                 if args.calibrate_thresholds else
                 (THRESHOLDS if dice else DATASET_THRESHOLDS))
        cal_a = (tuple(int(v) for v in args.calibrate_min_areas.split(","))
                 if args.calibrate_min_areas else (MIN_AREAS if dice else DATASET_MIN_AREAS))
        if not all(0 < t < 1 for t in cal_t) or min(cal_a) < 0:
            raise ValueError("--calibrate-thresholds must lie in (0, 1) and "
                             "--calibrate-min-areas be >= 0")
        names = list_names(args.data)
    except (ValueError, FileNotFoundError) as exc:
        sys.exit(f"error: {exc}")
    ckpt_path = args.out.with_name(args.out.name + ".ckpt")
    log_path = args.out.with_name(args.out.name + ".log.jsonl")
    if args.out.exists() and not (args.overwrite or args.resume):
        sys.exit(f"error: {args.out} exists; pass --overwrite to replace it")
    if args.resume and not ckpt_path.is_file():
        sys.exit(f"error: --resume needs {ckpt_path} (written every --checkpoint-every steps)")
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    train_names, val_names = split_names(names)
    images = load_images(args.data, train_names, args.modalities.split(","))
    labels = cached_labels(args.data, images, classes, args.label_cache
                           or args.out.with_name(args.out.name + ".labels.npz"),
                           args.vi_labels)
    centres = ([object_centres(lab) for lab in labels] if args.sample == "objects"
               else [None] * len(labels))
    print(f"{len(train_names)} train pairs ({len(images)} images), {len(val_names)} validation "
          f"pairs; classes {classes}; device {device}", flush=True)
    model = SAM(conf).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=args.steps)
    start = 0
    if args.resume:
        state = torch.load(ckpt_path, map_location=device, weights_only=True)
        if state.get("config") != conf.__dict__ | {"classes": classes}:
            sys.exit(f"error: {ckpt_path} was written with another configuration "
                     f"({state.get('config')}); drop --resume or match its options")
        loss_opts = {"loss": args.loss, "gamma": args.gamma, "dice_weight": args.dice_weight}
        if state.get("loss", {"loss": "bce", "gamma": 2.0, "dice_weight": 1.0}) != loss_opts:
            sys.exit(f"error: {ckpt_path} was trained with {state.get('loss')}, not "
                     f"{loss_opts}; resume with the same --loss / --gamma / --dice-weight")
        if state.get("steps") != args.steps:
            sys.exit(f"error: {ckpt_path} is a run of --steps {state.get('steps')}, not "
                     f"{args.steps}; resume with the same --steps")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["opt"])
        sched.load_state_dict(state["sched"])
        rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])
        start = state["step"]
        print(f"resumed from {ckpt_path} at step {start}", flush=True)
    elif log_path.exists():
        log_path.unlink()
    model.train()
    recent: list[float] = []
    t0 = time.perf_counter()
    bar = tqdm(range(start + 1, args.steps + 1), initial=start, total=args.steps, unit="step")
    for step in bar:
        xs, ys = zip(*(sample(images[i].grey if args.in_channels == 1 else images[i].rgb,
                              labels[i], crop, rng, args.input_scale, conf.out_stride,
                              centres[i])
                       for i in rng.integers(len(images), size=args.batch)), strict=True)
        x = torch.from_numpy(np.stack(xs)).to(device)
        y = torch.from_numpy(np.stack(ys)).to(device)
        out = model(x)
        loss = (focal_bce(out, y, args.w, args.gamma) if args.loss.startswith("focal")
                else weighted_bce(out, y, args.w))
        if args.loss.endswith("+dice"):
            loss = loss + args.dice_weight * object_dice(out, y, [object_regions(c) for c in ys])
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        recent.append(float(loss.detach()))
        if step % args.log_every == 0 or step == args.steps:
            mean = sum(recent) / len(recent)
            bar.set_postfix(loss=f"{mean:.4f}")
            with log_path.open("a") as f:
                f.write(json.dumps({"step": step, "loss": mean, "lr": sched.get_last_lr()[0],
                                    "seconds": time.perf_counter() - t0}) + "\n")
            recent = []
        if step % args.checkpoint_every == 0 or step == args.steps:
            torch.save({"model": model.state_dict(), "opt": opt.state_dict(),
                        "sched": sched.state_dict(), "rng": rng.bit_generator.state,
                        "torch_rng": torch.get_rng_state(), "step": step, "steps": args.steps,
                        "loss": {"loss": args.loss, "gamma": args.gamma,
                                 "dice_weight": args.dice_weight},
                        "config": conf.__dict__ | {"classes": classes}}, ckpt_path)
            if args.snapshots and step < args.steps:
                snap = copy.deepcopy(model).cpu().eval()
                save_sam(snap, args.out.with_name(f"{args.out.stem}.step{step}{args.out.suffix}"),
                         {"step": step, "steps": args.steps})
    bar.close()
    model.eval()
    meta = {"data": str(args.data), "steps": args.steps, "batch": args.batch, "crop": crop,
            "lr": args.lr, "w": args.w, "loss": args.loss, "gamma": args.gamma,
            "dice_weight": args.dice_weight, "seed": args.seed, "modalities": args.modalities,
            "vi_labels": args.vi_labels, "sample": args.sample,
            "train_pairs": len(train_names), "validation_pairs": len(val_names),
            "seconds": time.perf_counter() - t0, "device": device}
    model = model.cpu()
    if "person" in classes and not args.no_calibrate:
        cal = calibrate(model, args.data, train_names, thresholds=cal_t, min_areas=cal_a)
        model.conf = dataclasses.replace(model.conf, threshold=cal["threshold"],
                                         min_area=cal["min_area"])
        best = [r for r in cal["table"] if r[:2] == [cal["threshold"], cal["min_area"]]][0]
        meta["calibration"] = {"on": "train infrared person boxes", "threshold": best[0],
                               "min_area": best[1], "recall": best[2], "precision": best[3],
                               "f1": best[4]}
        print(f"calibrated on the training images: threshold {best[0]}, min_area {best[1]} "
              f"(train IR person box recall {best[2]:.3f}, precision {best[3]:.3f})")
    save_sam(model, args.out, meta)
    print(f"wrote {args.out}: {json.dumps(meta)}")


if __name__ == "__main__":
    main()
