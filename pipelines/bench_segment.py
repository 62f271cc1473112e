"""Benchmark of ``sadnet-sfm segment`` on the shared multi-view sets (lego, fox).

    python pipelines/bench_segment.py --dataset lego --out outputs/bench_segment_lego
    python pipelines/bench_segment.py --dataset fox --out outputs/bench_segment_fox [--reconstruct]
        [--cache DIR --data DIR] [--config '{"tolerance_candidates": [0.2]}']

Writes the masks (``OUT/masks``), ``OUT/iou.json`` (per-view IoU against the set's masks:
lego's alpha, fox's GrabCut masks) and prints median / min / views below the targets.
``--reconstruct`` also times ``reconstruct`` on the given masks for the speed ratio and
runs ``reconstruct --masks auto`` (object_fraction against the given masks, pose error).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from datasets.multiview import multiview_root, prepare_fox, prepare_lego  # noqa: E402
from sadnet_sfm.config import from_dict  # noqa: E402
from sadnet_sfm.io.images import list_images, mask_path_for, read_mask  # noqa: E402
from sadnet_sfm.segment import SegmentConfig, segment_images  # noqa: E402


def mask_ious(pred_dir: Path, ref_dir: Path, names: list[str]) -> dict[str, float]:
    """IoU of every predicted mask against the reference mask of the same image."""
    out = {}
    for n in names:
        ref = read_mask(mask_path_for(ref_dir, n))
        pred = read_mask(mask_path_for(pred_dir, n), ref.shape)
        union = (ref | pred).sum()
        out[n] = float((ref & pred).sum() / union) if union else 1.0
    return out


def summary(ious: dict[str, float], low: float) -> dict[str, float]:
    v = np.array(list(ious.values()))
    return {"median": float(np.median(v)), "min": float(v.min()), "mean": float(v.mean()),
            f"below_{low}": int((v < low).sum()), "num": len(v)}


def segment_config(values: dict) -> SegmentConfig:
    """SegmentConfig from a JSON dict (nested ``cameras`` / ``hull`` / ``refine`` dicts,
    lists for tuples)."""
    from sadnet_sfm.segment import CameraConfig, HullConfig, RefineConfig

    values = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    for key, cls in (("cameras", CameraConfig), ("hull", HullConfig), ("refine", RefineConfig)):
        if isinstance(values.get(key), dict):
            values[key] = from_dict(cls, values[key])
    return from_dict(SegmentConfig, values)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--dataset", choices=["lego", "fox"], required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--method", default="auto")
    ap.add_argument("--config", default=None, help="JSON dict of SegmentConfig options")
    ap.add_argument("--reconstruct", action="store_true")
    ap.add_argument("--cache", default=None,
                    help="keep/reuse the salient maps and quick cameras here")
    ap.add_argument("--data", type=Path, default=None,
                    help="where the prepared set goes (default OUT/data; reuse one so "
                    "that --cache hits: lego's composites are written there)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s] %(message)s")
    root = multiview_root(args.dataset)
    if root is None:
        print(f"../shared/data/multiview/{args.dataset} is absent", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    prep = (prepare_lego if args.dataset == "lego" else prepare_fox)(
        root, args.data or args.out / "data")
    names = list_images(prep.images_dir)
    values = json.loads(args.config) if args.config else {}
    values["method"] = args.method
    if args.cache:
        values["cache_dir"] = args.cache
    conf = segment_config(values)
    t, c = time.perf_counter(), time.process_time()
    report = segment_images(prep.images_dir, args.out / "masks", conf, overwrite=True)
    seg_s, seg_cpu = time.perf_counter() - t, time.process_time() - c
    ious = mask_ious(args.out / "masks", prep.masks_dir, names)
    low = 0.90 if args.dataset == "lego" else 0.80
    result = {"dataset": args.dataset, "method": report["method"], "segment_s": seg_s,
              "segment_cpu_s": seg_cpu,
              "timings_s": report["timings_s"], "iou": summary(ious, low), "per_view": ious,
              "replaced": [n for n, v in report["images"].items() if v["replaced_by_hull"]],
              "notes": report["notes"]}
    if args.reconstruct:
        from datasets.multiview import reference_intrinsics
        from sadnet_sfm.sfm.evaluate import evaluate_output
        from sadnet_sfm.sfm.pipeline import MappingConfig, ReconstructConfig, reconstruct

        # lego: one mapper thread, as tests/test_real_sfm.py (the multi-threaded mapper is
        # not repeatable there); fox: the intrinsics of transforms.json, as that test
        conf_r = ReconstructConfig(mapping=MappingConfig(num_threads=1))
        if args.dataset == "fox":
            model, params = reference_intrinsics(prep.reference)
            conf_r = ReconstructConfig(intrinsics={"model": model, "params": params})
        for label, masks in (("given", prep.masks_dir), ("auto", args.out / "masks")):
            out = args.out / f"reconstruct_{label}"
            t, c = time.perf_counter(), time.process_time()
            reconstruct(prep.images_dir, masks, out, conf_r, overwrite=True)
            wall, cpu = time.perf_counter() - t, time.process_time() - c
            evaluate_output(out, prep.reference, masks_dir=prep.masks_dir)
            rep = json.loads((out / "report.json").read_text())
            result[f"reconstruct_{label}"] = {
                "wall_s": wall, "cpu_s": cpu, "num_registered": rep["num_registered"],
                "object_fraction_vs_given": rep["object_fraction"],
                "rotation_deg_median": rep["pose_error"]["rotation_deg_median"],
                "rotation_deg_max": rep["pose_error"]["rotation_deg_max"],
                "center_rel_median": rep["pose_error"]["center_rel_median"],
                "accurate_fraction": rep["pose_error"]["accurate_fraction"],
                "masks_source": rep.get("extra", {}).get("masks_source")}
        result["segment_over_reconstruct"] = seg_s / result["reconstruct_given"]["wall_s"]
        result["segment_over_reconstruct_cpu"] = seg_cpu / result["reconstruct_given"]["cpu_s"]
    (args.out / "iou.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "per_view"}, indent=2))
    worst = sorted(ious, key=ious.get)[:8]
    print("worst views:", ", ".join(f"{n} {ious[n]:.3f}" for n in worst))
    return 0


if __name__ == "__main__":
    sys.exit(main())
