"""Register and fuse the two unregistered SA-DNet pairs (``ir_vis/unregistered_sadnet``).

Pair ``5`` (1280x1024 infrared, 1920x1080 visible, night; people and two cars) uses the
infrared image's warmest objects as sROI (``roi="hot"``, visible: whole image). Pair
``006393`` (640x512 infrared, 1224x1024 visible, street with parked cars) has no usable
hot region (lights and the road surface are the warmest pixels), so the cars are given as
YOLO boxes, as a detector would give them: the boxes below were read off the two images
by eye (COCO class 2 = car; inclusive pixel ranges x0, y0, x1, y1) and are written to
``OUT/boxes/`` in YOLO format. Nothing is copied from the data folder.

    .venv/bin/python pipelines/register_unregistered.py --out outputs/unregistered \
        [--data ../shared/data/ir_vis/unregistered_sadnet] [--overwrite] [-v]

Writes ``OUT/5/`` and ``OUT/006393/`` (the products of ``sadnet-sfm register``:
``fused.png``, ``warped_ir.png``, ``matches.png``, ``report.json``, ``config.json``),
``OUT/boxes/006393_{ir,vi}.txt`` and ``OUT/summary.json``, and prints the equivalent
command lines and a summary table. No ground truth exists for these pairs: judge the
fused images (``fused.png``) by eye.
"""

from __future__ import annotations

import argparse
import json
import logging
import shlex
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sadnet_sfm.io.images import image_size  # noqa: E402
from sadnet_sfm.io.outputs import prepare_output_dir  # noqa: E402
from sadnet_sfm.registration.pipeline import RegisterConfig, register  # noqa: E402

DEFAULT_DATA = REPO / ".." / "shared" / "data" / "ir_vis" / "unregistered_sadnet"
CAR = 2  # COCO class id of "car"

#: pair 006393: the three parked cars nearest the camera, (x0, y0, x1, y1) inclusive pixel
#: ranges per image, in the same order on both sides (SUV, black sedan, dark SUV behind)
BOXES_006393 = {
    "ir": {"size": (640, 512),
           "boxes": [(68, 230, 210, 332), (198, 242, 268, 288), (235, 232, 288, 278)]},
    "vi": {"size": (1224, 1024),
           "boxes": [(178, 450, 408, 614), (392, 473, 504, 542), (450, 457, 531, 525)]},
}


def yolo_lines(boxes: list[tuple[int, int, int, int]], size: tuple[int, int],
               cls: int = CAR) -> list[str]:
    """YOLO lines ``cls cx cy w h`` (normalised) of inclusive pixel ranges (x0, y0, x1, y1)
    of a ``size`` = (W, H) image (pixel centres at integers: the box spans x0 - 0.5 to
    x1 + 0.5, see ``sadnet_sfm/io/boxes.py``)."""
    w_img, h_img = size
    out = []
    for x0, y0, x1, y1 in boxes:
        u0, u1 = x0 / w_img, (x1 + 1) / w_img
        v0, v1 = y0 / h_img, (y1 + 1) / h_img
        out.append(f"{cls} {(u0 + u1) / 2:.6f} {(v0 + v1) / 2:.6f} {u1 - u0:.6f} {v1 - v0:.6f}")
    return out


def write_boxes(data: Path, out: Path) -> tuple[Path, Path]:
    """Write ``out/006393_ir.txt`` and ``out/006393_vi.txt`` after checking the image sizes.

    Raises:
        ValueError: an image does not have the size the boxes were read on.
    """
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for side in ("ir", "vi"):
        img = data / side / "006393.jpg"
        spec = BOXES_006393[side]
        if tuple(image_size(img)) != spec["size"]:
            raise ValueError(f"{img} is {image_size(img)}, the boxes were read on a "
                             f"{spec['size']} image; is --data the unregistered_sadnet folder?")
        path = out / f"006393_{side}.txt"
        path.write_text("\n".join(yolo_lines(spec["boxes"], spec["size"])) + "\n")
        paths.append(path)
    return paths[0], paths[1]


def main(argv: list[str] | None = None) -> int:
    """Write the box files, register both pairs, print the commands and a summary."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=DEFAULT_DATA,
                   help="folder with ir/ and vi/ (default: ../shared/data/ir_vis/"
                   "unregistered_sadnet)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("-v", "--verbose", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="[%(asctime)s %(levelname)s] %(message)s", datefmt="%H:%M:%S")
    data = args.data.resolve()
    for sub in ("ir", "vi"):
        for name in ("5.jpg", "006393.jpg"):
            if not (data / sub / name).is_file():
                raise FileNotFoundError(f"{data / sub / name} not found; pass --data DIR with "
                                        "ir/ and vi/ holding 5.jpg and 006393.jpg")
    out = prepare_output_dir(args.out, overwrite=args.overwrite)
    ir_boxes, vi_boxes = write_boxes(data, out / "boxes")
    conf = RegisterConfig()
    runs = {
        "5": {"roi": "hot"},
        "006393": {"ir_boxes": ir_boxes, "vis_boxes": vi_boxes, "classes": (CAR,)},
    }
    summary = {}
    for name, kwargs in runs.items():
        ir, vi = data / "ir" / f"{name}.jpg", data / "vi" / f"{name}.jpg"
        cmd = ["sadnet-sfm", "register", str(ir), str(vi), "--out", str(out / name)]
        if "roi" in kwargs:
            cmd += ["--roi", kwargs["roi"]]
        else:
            cmd += ["--ir-boxes", str(ir_boxes), "--vis-boxes", str(vi_boxes),
                    "--classes", str(CAR)]
        print("$", shlex.join(cmd), flush=True)
        rep = register(ir, vi, out / name, conf=conf, overwrite=args.overwrite, **kwargs)
        summary[name] = {k: rep[k] for k in ("sroi_pixels", "working_scales", "num_matches",
                                             "num_inliers", "inlier_ratio", "num_dense_matches",
                                             "transform", "rescale")}
        summary[name]["command"] = shlex.join(cmd)
        summary[name]["seconds"] = rep["timings_s"]["total"]
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print("\n| pair | sROI | matches | inliers | dense | scale ratio (first pass) | s |")
    print("|---|---|---:|---:|---:|---|---:|")
    for name, s in summary.items():
        roi = "hot / full" if name == "5" else "car boxes"
        ratio = "-" if s["rescale"] is None else f"{s['rescale']['ratio']:.3f}"
        print(f"| {name} | {roi} | {s['num_matches']} | {s['num_inliers']} | "
              f"{s['num_dense_matches']} | {ratio} | {s['seconds']:.1f} |")
    print(f"\nfused images: {out}/5/fused.png, {out}/006393/fused.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
