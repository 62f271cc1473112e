"""Benchmark: object-only SfM (HDM) vs COLMAP's SIFT on the same images, same machine.

Each run is a separate ``sadnet-sfm`` process, so wall time and peak memory (max RSS from
``os.wait4``) are measured the same way for both. Prints a markdown table with the ratio
ours / COLMAP and writes ``OUT/bench_sfm.json``.

    python pipelines/bench_sfm.py --dataset fox --out outputs/bench_fox
    python pipelines/bench_sfm.py --dataset lego --out outputs/bench_lego
    python pipelines/bench_sfm.py --images DIR --masks DIR --out OUT   # any image set
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def run_timed(cmd: list[str], log_path: Path) -> dict:
    """Run ``cmd``; return wall and CPU time (user + system), peak RSS (MiB), the exit code
    and the load average before and after (CPU time shifts less than wall time with the load)."""
    load_before = os.getloadavg()[0]
    start = time.perf_counter()
    with open(log_path, "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    return {"cmd": " ".join(cmd), "wall_s": wall, "cpu_s": usage.ru_utime + usage.ru_stime,
            "peak_rss_mib": usage.ru_maxrss / 1024.0,
            "exit_code": os.waitstatus_to_exitcode(status),
            "load_avg_1min": [load_before, os.getloadavg()[0]]}


def _fmt(value: float | None) -> str:
    """A figure of report.json (None for NaN, or absent in an older report) for the table."""
    return "–" if value is None else f"{value:.3f}"


def machine() -> str:
    """CPU model (as ``lscpu`` names it), matrix/bfloat16 extensions, cores, system."""
    cpu, flags = platform.processor() or platform.machine(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                cpu = value.strip()
            elif key.strip() == "flags":
                flags = set(value.split())
    except OSError:
        pass
    ext = [f for f in ("amx_tile", "avx512_bf16", "avx512f", "avx2") if f in flags]
    ext_text = " ".join(ext) or "extensions unknown"
    return f"{cpu} ({ext_text}), {os.cpu_count()} cores, {platform.system()}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawTextHelpFormatter)
    parser.add_argument("--dataset", choices=["fox", "lego"], default=None)
    parser.add_argument("--data-root", type=Path, default=REPO.parent / "shared" / "data")
    parser.add_argument("--images", type=Path, default=None)
    parser.add_argument("--masks", type=Path, default=None)
    parser.add_argument("--reference", type=Path, default=None)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--skip-baseline", action="store_true")
    parser.add_argument("--masked-baseline", action="store_true",
                        help="also run COLMAP SIFT restricted to the masks")
    parser.add_argument("--camera-model", default=None, help="known intrinsics, given to all runs")
    parser.add_argument("--camera-params", default=None, help="COLMAP order, comma separated")
    parser.add_argument("--known-intrinsics", action="store_true",
                        help="give every run the reference's intrinsics (--dataset only)")
    parser.add_argument("--extra", nargs=argparse.REMAINDER, default=[],
                        help="extra options for `sadnet-sfm reconstruct`")
    args = parser.parse_args()

    args.out.mkdir(parents=True, exist_ok=True)
    images, masks, reference = args.images, args.masks, args.reference
    if args.dataset is not None:
        from datasets.multiview import prepare_fox, prepare_lego

        root = args.data_root / "multiview" / args.dataset
        if not root.is_dir():
            raise SystemExit(f"{root} not found: the benchmark needs ../shared/data")
        prepared = (prepare_fox if args.dataset == "fox" else prepare_lego)(root, args.out / "data")
        images, masks, reference = prepared.images_dir, prepared.masks_dir, prepared.reference
        if args.known_intrinsics:
            from datasets.multiview import reference_intrinsics

            model, params = reference_intrinsics(reference)
            args.camera_model, args.camera_params = model, ",".join(f"{p:.10g}" for p in params)
    if images is None or masks is None:
        raise SystemExit("give --dataset, or --images and --masks")

    exe = [sys.executable, "-m", "sadnet_sfm.cli"]
    cam = []
    if args.camera_params:
        cam = ["--camera-model", args.camera_model or "PINHOLE", "--camera-params",
               args.camera_params]
    runs = {"ours": exe + ["reconstruct", str(images), "--masks", str(masks), "--out",
                           str(args.out / "ours"), "--overwrite", *cam, *args.extra]}
    if not args.skip_baseline:
        runs["colmap_full"] = exe + ["baseline", str(images), "--out",
                                     str(args.out / "colmap_full"), "--overwrite", *cam]
    if args.masked_baseline:
        runs["colmap_masked"] = exe + ["baseline", str(images), "--masks", str(masks), "--out",
                                       str(args.out / "colmap_masked"), "--overwrite", *cam]
    results = {}
    for name, cmd in runs.items():
        print(f"running {name}: {' '.join(cmd)}", flush=True)
        res = run_timed(cmd, args.out / f"{name}.log")
        report_path = args.out / name / "report.json"
        if res["exit_code"] == 0 and reference is not None:
            subprocess.run(exe + ["evaluate", str(args.out / name), "--reference", str(reference),
                                  "--masks", str(masks)], check=False, capture_output=True)
        if report_path.exists():
            res["report"] = json.loads(report_path.read_text())
        results[name] = res

    print(f"\nMachine: {machine()}\n")
    print("| run | exit | wall (s) | CPU (s) | load before / after | peak RSS (MiB) | "
          "registered | points | object points | "
          "rot. err. median / max (deg), rotation-aware | rel. rot. median (deg) | "
          "AUC@2deg | rot. median (deg), centre-aligned |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, res in results.items():
        rep = res.get("report", {})
        pe = rep.get("pose_error", {})
        frac = rep.get("object_fraction")
        pts = rep.get("num_points3d")
        obj = int(round(frac * pts)) if frac is not None and pts is not None else None
        rot = (f"{_fmt(pe.get('rotation_deg_median'))} / {_fmt(pe.get('rotation_deg_max'))}"
               if pe else "–")
        load = " / ".join(f"{v:.1f}" for v in res["load_avg_1min"])
        print(f"| {name} | {res['exit_code']} | {res['wall_s']:.1f} | {res['cpu_s']:.1f} | "
              f"{load} | "
              f"{res['peak_rss_mib']:.0f} | "
              f"{rep.get('num_registered', '–')}/{rep.get('num_images', '–')} | {pts} | {obj} | "
              f"{rot} | {_fmt(pe.get('relative_rotation_deg_median'))} | "
              f"{_fmt(pe.get('pose_auc_2deg'))} | "
              f"{_fmt(pe.get('rotation_deg_median_center_aligned'))} |")
    if "colmap_full" in results:
        ratio = results["ours"]["wall_s"] / results["colmap_full"]["wall_s"]
        cpu_ratio = results["ours"]["cpu_s"] / results["colmap_full"]["cpu_s"]
        mem = results["ours"]["peak_rss_mib"] / results["colmap_full"]["peak_rss_mib"]
        print(f"\nwall-time ratio ours / COLMAP full-scene SIFT: {ratio:.3f}; "
              f"CPU-time ratio: {cpu_ratio:.3f}; peak-memory ratio: {mem:.3f}")
        results["ratio_wall"] = ratio
        results["ratio_cpu"] = cpu_ratio
        results["ratio_peak_rss"] = mem
    results["machine"] = machine()
    (args.out / "bench_sfm.json").write_text(json.dumps(results, indent=2, default=float))


if __name__ == "__main__":
    main()
