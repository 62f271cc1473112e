"""Benchmarks of the SAM network (``sadnet_sfm.models.sam``), written as JSON + markdown.

    # on-demand selection from 2 example masks (lego composited on grey 128; fox)
    python pipelines/bench_sam.py examples --out outputs/sam_examples
    # threshold / minimum area of SAM weights chosen on the training split (writes OUT/W.pt)
    python pipelines/bench_sam.py calibrate --weights W.pt --out outputs/sam_cal
    # infrared/visible SAM on the msrs_seg validation split (box recall / precision, IoU);
    # without --weights: the weight-free `hot` sROI source on the validation infrared images
    python pipelines/bench_sam.py validate --weights W.pt [W2.pt ...] --out outputs/sam_val \
        [--split train]   # the same on the training split (fit vs generalisation)
    # msrs_flow: eval-matching with SAM sROIs vs box sROIs, and Table I (decay, omega)
    python pipelines/bench_sam.py matching --weights W.pt --out outputs/sam_matching \
        [--rows boxes,sam,sam_grow0,nodecay,omega0.3,...,omega1.0]

The example views are fixed: the sorted names' first and middle one; IoU is measured on
every other view. Never trains on msrs_flow.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import cv2  # noqa: E402

SHARED = REPO.parent / "shared" / "data"
LEGO_BACKGROUND = 128


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def load_multiview(name: str, root: Path = SHARED / "multiview"
                   ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(images RGB uint8, exact / reference masks bool) of lego (alpha composited on grey
    128, the alpha never in the image otherwise) or fox."""
    images, masks = {}, {}
    if name == "lego":
        for p in sorted((root / "lego" / "train").glob("r_*.png")):
            rgba = cv2.cvtColor(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), cv2.COLOR_BGRA2RGBA)
            a = rgba[..., 3:].astype(np.float32) / 255.0
            rgb = rgba[..., :3].astype(np.float32) * a + LEGO_BACKGROUND * (1 - a)
            images[p.name] = np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
            masks[p.name] = rgba[..., 3] > 127
    elif name == "fox":
        for p in sorted((root / "fox" / "images").glob("*.jpg")):
            images[p.name] = cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)
            m = cv2.imread(str(root / "fox" / "masks" / f"{p.name}.png"), cv2.IMREAD_GRAYSCALE)
            masks[p.name] = m > 127
    else:
        raise ValueError(f"unknown set {name!r}")
    if not images:
        raise FileNotFoundError(f"no images of {name} under {root}")
    return images, masks


def bench_examples(out: Path, sets: list[str], seed: int, **overrides: int | None) -> dict:
    from sadnet_sfm.segment.learned import ExamplesConfig, segment_from_examples

    results = {}
    for name in sets:
        images, masks = load_multiview(name)
        names = sorted(images)
        ex = [names[0], names[len(names) // 2]]
        conf = ExamplesConfig(**{k: v for k, v in overrides.items() if v is not None})
        t0 = time.perf_counter()
        pred = segment_from_examples(images, {n: masks[n] for n in ex}, seed=seed, conf=conf)
        secs = time.perf_counter() - t0
        ious = {n: iou(pred[n], masks[n]) for n in names if n not in ex}
        v = np.array(list(ious.values()))
        results[name] = {"examples": ex, "median_iou": float(np.median(v)),
                         "min_iou": float(v.min()), "views_below_0.9": int((v < 0.9).sum()),
                         "views_below_0.8": int((v < 0.8).sum()), "num_views": len(v),
                         "seconds": secs, "per_view": ious, "config": conf.__dict__}
        print(f"{name}: median IoU {np.median(v):.3f}, min {v.min():.3f}, "
              f"< 0.9: {(v < 0.9).sum()}/{len(v)} ({secs:.0f} s)", flush=True)
        sheet = []
        for n in names[:: max(1, len(names) // 12)][:12]:
            img = cv2.resize(images[n], (256, round(256 * images[n].shape[0] / images[n].shape[1])))
            m = cv2.resize(pred[n].astype(np.uint8), (img.shape[1], img.shape[0])) > 0
            over = img.copy()
            over[m] = (0.5 * over[m] + [0, 127, 0]).astype(np.uint8)
            sheet.append(over)
        h = max(s.shape[0] for s in sheet)
        sheet = [np.pad(s, ((0, h - s.shape[0]), (0, 0), (0, 0))) for s in sheet]
        rows = [np.hstack(sheet[i:i + 6]) for i in range(0, len(sheet), 6)]
        rows = [np.pad(r, ((0, 0), (0, rows[0].shape[1] - r.shape[1]), (0, 0))) for r in rows]
        cv2.imwrite(str(out / f"examples_{name}.jpg"), cv2.cvtColor(np.vstack(rows),
                                                                     cv2.COLOR_RGB2BGR))
    return results


def bench_hot(data: Path) -> dict:
    """The weight-free ``hot`` sROI source (warmest 8 % of the infrared image) on the
    validation infrared images: person box recall / precision, for reference."""
    from datasets.msrs_seg import (
        CLASS_IDS,
        box_scores,
        list_names,
        load_images,
        split_names,
    )
    from sadnet_sfm.io.boxes import boxes_to_xyxy
    from sadnet_sfm.sroi.sources import get_sroi

    tp = nb = nc = 0
    for im in load_images(data, split_names(list_names(data))[1], ("ir",)):
        gt = boxes_to_xyxy([b for b in im.boxes if b.cls == CLASS_IDS["person"]], im.grey.shape)
        m, b, c = box_scores(get_sroi("hot", im.grey), gt)
        tp, nb, nc = tp + m, nb + b, nc + c
    return {"hot": {"ir": {"person_box_recall": tp / nb, "person_box_precision": tp / nc,
                           "person_boxes": nb, "components": nc}}}


def bench_calibrate(out: Path, weights: list[Path], data: Path, device: str,
                    wide: bool = False) -> dict:
    """Threshold / minimum area of each ``weights`` chosen on the training infrared images
    (``datasets.msrs_seg.calibrate``); writes ``out/<name>`` with them set."""
    import dataclasses

    from datasets.msrs_seg import calibrate, list_names, split_names
    from sadnet_sfm.models.sam import (
        CALIBRATION_MIN_AREAS,
        CALIBRATION_THRESHOLDS,
        load_sam,
        save_sam,
    )

    res = {}
    train = split_names(list_names(data))[0]
    for w in weights:
        model = load_sam(w)
        cal = (calibrate(model, data, train, device, CALIBRATION_THRESHOLDS,
                         CALIBRATION_MIN_AREAS) if wide else calibrate(model, data, train, device))
        model.conf = dataclasses.replace(model.conf, threshold=cal["threshold"],
                                         min_area=cal["min_area"])
        dst = out / w.name
        save_sam(model, dst, {"calibrated_from": str(w)})
        res[str(w)] = cal | {"written": str(dst)}
        best = [r for r in cal["table"] if r[:2] == [cal["threshold"], cal["min_area"]]][0]
        print(f"{w}: threshold {best[0]}, min_area {best[1]}, train IR recall {best[2]:.3f} "
              f"precision {best[3]:.3f} -> {dst}", flush=True)
    return res


def bench_validate(out: Path, weights: list[Path], data: Path, device: str,
                   cache: Path | None, split: str = "validation") -> dict:
    """``evaluate_split`` of each ``weights`` on the ``split`` ("validation" or "train")
    part of the name split of ``data``."""
    from datasets.msrs_seg import evaluate_split, list_names, split_names

    train, val = split_names(list_names(data))
    names = train if split == "train" else val
    results = {}
    for w in weights:
        results[str(w)] = evaluate_split(w, data, names, device=device, cache=cache) | {
            "split": split}
        print(w, json.dumps({k: v for k, v in results[str(w)].items() if k != "per_image"}),
              flush=True)
    return results


_TABLE1 = ("nodecay", *(f"omega{o:.1f}" for o in (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)))
MATCHING_ROWS = ("boxes", "sam", "sam_grow0", *_TABLE1, *(f"boxes_{r}" for r in _TABLE1))


def bench_matching(out: Path, weights: Path, data: Path, rows: list[str], grow: int,
                   device: str) -> dict:
    """eval-matching (HDM) per row: ``boxes`` (the box protocol), ``sam`` (SAM sROIs grown by
    ``grow`` px), ``sam_grow0`` (not grown), ``nodecay`` / ``omegaX`` (Table I on SAM sROIs
    grown by ``grow``: match counts only), ``boxes_nodecay`` / ``boxes_omegaX`` (the same on
    the box sROIs)."""
    from sadnet_sfm.registration.eval_matching import eval_matching

    res = {}
    kw = {"methods": ("hdm",), "overwrite": True}
    sam = {"roi": "sam", "sam_weights": weights}
    for row in rows:
        if row not in MATCHING_ROWS:
            raise ValueError(f"unknown row {row!r}; choose from {MATCHING_ROWS}")
        t0 = time.perf_counter()
        if row == "boxes":
            r = eval_matching(data, out / row, roi="boxes", **kw)
        elif row in ("sam", "sam_grow0"):
            g = grow if row == "sam" else 0
            r = eval_matching(data, out / row, sam_options={"grow_px": g, "device": device},
                              **sam, **kw)
        else:
            t1 = row.removeprefix("boxes_")
            opts = {"use_decay": False} if t1 == "nodecay" else {"omega": float(t1[5:])}
            roi = ({"roi": "boxes"} if row.startswith("boxes_") else
                   {**sam, "sam_options": {"grow_px": grow, "device": device}})
            r = eval_matching(data, out / row, stage1_options=opts, score_epe=False, **roi,
                              **kw)
        m = r["methods"]["hdm"]
        res[row] = m | {"grid_points_per_pair": r["grid_points_per_pair"],
                        "grid_points_vi_per_pair": r["grid_points_vi_per_pair"],
                        "num_pairs": r["num_pairs"], "seconds": time.perf_counter() - t0}
        print(f"{row}: {m['mean_matches']:.1f} / {m['mean_correct']:.1f} / "
              f"{m['accuracy']:.3f}, EPE dense {m['epe_dense_median_px']}, grid "
              f"{r['grid_points_per_pair']:.1f} ({time.perf_counter() - t0:.0f} s)", flush=True)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("what", choices=["examples", "validate", "matching", "calibrate"])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--weights", type=Path, nargs="*", default=[])
    ap.add_argument("--data", type=Path, default=None)
    ap.add_argument("--sets", default="lego,fox")
    ap.add_argument("--steps", type=int, default=None, help="examples: fine-tune steps")
    ap.add_argument("--max-side", type=int, default=None, help="examples: working side (px)")
    ap.add_argument("--crop", type=int, default=None, help="examples: training crop (px)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rows", default="boxes,sam,sam_grow0",
                    help=f"matching rows, comma separated, of {MATCHING_ROWS}")
    ap.add_argument("--grow", type=int, default=8, help="growth (px) of the SAM sROIs")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--label-cache", type=Path, default=None,
                    help="validate: pseudo-label cache (.npz) of the images scored")
    ap.add_argument("--wide-grid", action="store_true",
                    help="calibrate: thresholds up to 0.9, areas up to 320 px (train_sam's grid "
                         "for --loss *+dice)")
    ap.add_argument("--split", choices=["validation", "train"], default="validation",
                    help="validate: the msrs_seg part scored (train: to compare fit with "
                         "generalisation)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.what == "examples":
        res = bench_examples(args.out, args.sets.split(","), args.seed, steps=args.steps,
                             max_side=args.max_side, crop=args.crop)
    elif args.what == "validate":
        if not args.weights:
            res = bench_hot(args.data or SHARED / "ir_vis" / "msrs_seg")
            print(json.dumps(res))
        else:
            res = bench_validate(args.out, args.weights,
                                 args.data or SHARED / "ir_vis" / "msrs_seg", args.device,
                                 args.label_cache, args.split)
    elif args.what == "calibrate":
        res = bench_calibrate(args.out, args.weights,
                              args.data or SHARED / "ir_vis" / "msrs_seg", args.device,
                              args.wide_grid)
    else:
        if len(args.weights) != 1:
            sys.exit("error: matching needs exactly one --weights W.pt")
        res = bench_matching(args.out, args.weights[0],
                             args.data or SHARED / "ir_vis" / "msrs_flow",
                             args.rows.split(","), args.grow, args.device)
    tag = args.what if args.what != "matching" else "matching_" + args.rows.replace(",", "_")
    if args.what == "validate" and args.weights and args.split == "train":
        tag = "validate_train"
    (args.out / f"{tag}.json").write_text(json.dumps(res, indent=2, default=float))
    print(f"wrote {args.out / (tag + '.json')}")


if __name__ == "__main__":
    main()
