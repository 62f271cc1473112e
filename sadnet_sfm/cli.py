"""Command-line interface: ``sadnet-sfm <command> ...``.

Logging handlers are set up here only. Every command maps its arguments onto the
frozen configuration dataclass of its stage and calls one public function; user errors
(missing files, bad shapes, an output folder that would be overwritten) end with a
one-line message and exit code 2, a run that produced no model with exit code 1.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from . import __version__

logger = logging.getLogger("sadnet_sfm")


def _setup_logging(verbose: bool) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("[%(asctime)s %(levelname)s] %(message)s", "%H:%M:%S"))
    root = logging.getLogger("sadnet_sfm")
    root.handlers[:] = [handler]
    root.setLevel(logging.DEBUG if verbose else logging.INFO)
    root.propagate = False


def _add_reconstruct(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reconstruct",
        help="object-only SfM: sROI grid features + HOL-Deep matching + pycolmap mapping",
    )
    p.add_argument("images", type=Path, help="folder of images")
    p.add_argument(
        "--masks", type=Path, required=True, help="object masks, COLMAP naming MASKS/<image>.png; "
        "'auto': segment the images first into OUT/masks (as `sadnet-sfm segment`)"
    )
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--preset", default="hdm",
                   help="named configuration (sadnet_sfm/confs.py: hdm (default), "
                   "hdm-upright, hdm-global, sift); flags and --config override it")
    p.add_argument("--config", type=Path, default=None,
                   help="JSON file of options (nested as in a run's config.json); "
                   "flags override it")
    p.add_argument("--matcher", choices=["hdm", "sift"], default=None,
                   help="hdm (default) or sift")
    p.add_argument("--mapper", choices=["incremental", "global"], default=None,
                   help="incremental (default) or global (GLOMAP)")
    p.add_argument("--max-image-size", type=int, default=None, help="working resolution (px)")
    p.add_argument("--descriptor", default=None, help="dense descriptor backend (default rootsift)")
    p.add_argument("--pairs", choices=["auto", "exhaustive", "retrieval", "sequential"],
                   default=None, help="image pair selection (auto: exhaustive for small sets)")
    p.add_argument("--num-neighbors", type=int, default=None, help="pairs per image (retrieval)")
    p.add_argument("--expansion-min-inliers", type=int, default=None,
                   help="retrieval / sequential pairs: also match the pairs of images verified "
                        "with a common third by at least this many inliers (0 = off; 30)")
    p.add_argument("--orientation", choices=["auto", "upright"], default=None,
                   help="auto: bring rotated / rescaled views to a canonical in-plane "
                   "rotation and scale before describing them, and match pairs left apart "
                   "once more in a frame of their own (default); upright: skip that stage")
    p.add_argument("--pose-refine", choices=["sift", "none"], default=None,
                   help="sift: add SIFT tracks the model's epipolar geometry confirms and "
                   "adjust again (more accurate on the demo and lego, not on fox); none "
                   "(default): skip")
    p.add_argument("--screen", action=argparse.BooleanOptionalAction, default=None,
                   help="screen the pairs by a coarse HDM match on 1/4 of the grid points and "
                   "match in full only those with enough coarse inliers")
    p.add_argument("--screen-min-inliers", type=int, default=None,
                   help="coarse inliers a pair needs to pass the screen (default 10)")
    p.add_argument("--camera", choices=["auto", "single", "per-image"], default=None,
                   help="share one camera across images (auto: when all sizes agree)")
    p.add_argument("--camera-model", default=None,
                   help="known camera model for every image (COLMAP name, e.g. PINHOLE, OPENCV)")
    p.add_argument("--camera-params", default=None,
                   help="its parameters in COLMAP's order, comma separated (e.g. fx,fy,cx,cy)")
    p.add_argument("--refine-intrinsics", action=argparse.BooleanOptionalAction, default=None,
                   help="refine focal length and distortion in bundle adjustment (default: "
                   "yes, unless --camera-params gives them)")
    p.add_argument("--remove-outliers", action="store_true", help="statistical outlier removal "
                   "on the exported point cloud")
    p.add_argument("--viz", action="store_true", help="write OUT/viewer.html at the end")
    p.add_argument("--overwrite", action="store_true", help="allow a non-empty OUT")
    p.add_argument("--resume", action="store_true", help="continue a killed run in OUT: "
                   "reuse its features, matches and verified database made with the same "
                   "options and inputs (another configuration is an error)")


def _add_import_hloc(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("import-hloc", help="hloc's features.h5 / matches.h5 restricted to the "
                       "masks -> our verification, mapping and export")
    p.add_argument("features", type=Path, help="hloc features.h5 (keypoints per image name)")
    p.add_argument("matches", type=Path, help="hloc matches.h5 (matches0 per pair)")
    p.add_argument("pairs", type=Path, help="pairs file (name0 name1 per line)")
    p.add_argument("--images", type=Path, required=True, help="folder of the images")
    p.add_argument("--masks", type=Path, default=None, help="object masks (COLMAP naming); "
                   "keypoints outside them are dropped")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--mapper", choices=["incremental", "global"], default="incremental")
    p.add_argument("--overwrite", action="store_true", help="allow a non-empty OUT")


def _add_baseline(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("baseline", help="COLMAP's own SIFT pipeline (full scene or masked)")
    p.add_argument("images", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--masks", type=Path, default=None, help="restrict SIFT to the masks")
    p.add_argument("--max-image-size", type=int, default=None)
    p.add_argument("--mapper", choices=["incremental", "global"], default="incremental")
    p.add_argument("--camera-model", default=None,
                   help="known camera model for every image (COLMAP name, e.g. PINHOLE, OPENCV)")
    p.add_argument("--camera-params", default=None,
                   help="its parameters in COLMAP's order, comma separated (e.g. fx,fy,cx,cy)")
    p.add_argument("--overwrite", action="store_true")


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="pose / object metrics of OUT against a reference")
    p.add_argument("out", type=Path, help="a reconstruct/baseline output folder")
    p.add_argument("--reference", type=Path, required=True,
                   help="reference.json, a NeRF transforms*.json, or a COLMAP model folder")
    p.add_argument("--masks", type=Path, default=None, help="masks for object_fraction")


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="render a synthetic scene, reconstruct it both ways, compare")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--num-views", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--roll", type=float, default=0.0,
                   help="camera roll about the optical axis spread over [0, ROLL) deg")
    p.add_argument("--distance-range", type=float, default=1.0,
                   help="camera distances spread over this factor (e.g. 2)")
    p.add_argument("--pose-refine", choices=["none", "sift"], default="none",
                   help="pose refinement of the object-only run (as in `reconstruct`)")
    p.add_argument("--masks", choices=["given", "auto"], default="given",
                   help="given: the scene's exact masks; auto: masks the tool makes itself "
                   "(reconstruct --masks auto), evaluated against the exact ones")
    p.add_argument("--overwrite", action="store_true")


def _add_register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("register", help="register an infrared image onto a visible one and fuse")
    p.add_argument("ir", type=Path)
    p.add_argument("vis", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--ir-mask", type=Path, default=None)
    p.add_argument("--vis-mask", type=Path, default=None)
    p.add_argument("--ir-boxes", type=Path, default=None, help="YOLO boxes on the infrared image")
    p.add_argument("--vis-boxes", type=Path, default=None, help="YOLO boxes on the visible image")
    p.add_argument("--classes", default=None,
                   help="YOLO classes to keep, comma separated (default 0 = person); with "
                   "--roi sam: SAM class names, e.g. person,car (default: all of the weights)")
    p.add_argument("--roi", choices=["masks", "boxes", "full", "hot", "sam"], default=None,
                   help="sROI source (default: inferred from the given files, else full; "
                   "hot: the infrared image's warmest objects; sam: the SAM network on each "
                   "image alone, needs --sam-weights)")
    p.add_argument("--sam-weights", type=Path, default=None,
                   help="SAM checkpoint written by pipelines/train_sam.py (--roi sam)")
    p.add_argument("--ir-tighten", choices=["none", "hot", "cold"], default="none",
                   help="boxes -> infrared sROI: the box, or its hot / cold region")
    p.add_argument("--vis-tighten", choices=["none", "grabcut"], default="none",
                   help="boxes -> visible sROI: the box, or GrabCut inside it")
    p.add_argument("--rescale-tol", type=float, default=None,
                   help="re-match at a corrected scale when the inliers show the object "
                   "more than this fraction larger in one image (default 0.1; 0 = off)")
    p.add_argument("--transform", choices=["tps", "homography", "auto"], default="tps",
                   help="transform for sROIs smaller than the image (auto: TPS or homography "
                   "by blocked cross-validation; whole-image sROIs always use auto)")
    p.add_argument("--dense-stride", type=int, default=None,
                   help="px between the visible points of the dense coarse-to-fine stage "
                   "(default 4; 0 = off: the transform is fitted on the grid inliers)")
    p.add_argument("--descriptor", default=None,
                   help="dense descriptor (default folded_orient_ms; learned_xmodal needs "
                   "--descriptor-weights)")
    p.add_argument("--descriptor-weights", type=Path, default=None,
                   help="checkpoint of pipelines/train_xdesc.py for --descriptor learned_xmodal")
    p.add_argument("--fusion", choices=["laplacian", "average", "ifm"], default="laplacian",
                   help="fusion method (ifm: the paper's learned module, needs --ifm-weights)")
    p.add_argument("--ifm-weights", type=Path, default=None,
                   help="IFM checkpoint written by pipelines/train_ifm.py")
    p.add_argument("--overwrite", action="store_true")


def _add_eval_matching(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval-matching", help="Table II protocol on an msrs_flow-like folder")
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--roi", choices=["boxes", "full", "sam"], default="boxes",
                   help="sam: the SAM network on ir_warp and vi alone (--sam-weights), on the "
                   "pairs with person boxes on both sides")
    p.add_argument("--sam-weights", type=Path, default=None,
                   help="SAM checkpoint written by pipelines/train_sam.py (--roi sam)")
    p.add_argument("--classes", default=None,
                   help="with --roi sam: SAM class names, comma separated (default: all)")
    p.add_argument("--window-px", type=float, default=None,
                   help="optional search-window prior for HDM (max misalignment, px)")
    p.add_argument("--descriptor", default=None,
                   help="dense descriptor of HDM (default folded_orient_ms; learned_xmodal "
                   "needs --descriptor-weights)")
    p.add_argument("--descriptor-weights", type=Path, default=None,
                   help="checkpoint of pipelines/train_xdesc.py for --descriptor learned_xmodal")
    p.add_argument("--register-config", type=Path, default=None,
                   help="JSON of registration options (RegisterConfig, e.g. "
                   '{"whole_image_grow": {"rounds": 30}}) for the HDM rows\' dense stage and '
                   "transform (default: register's defaults)")
    p.add_argument("--overwrite", action="store_true")


def _add_recorded_inputs(p: argparse.ArgumentParser) -> None:
    """--images / --masks of the commands that read a reconstruct output folder."""
    p.add_argument("--images", type=Path, default=None,
                   help="images folder (default: the one recorded in OUT/report.json)")
    p.add_argument("--masks", type=Path, default=None,
                   help="masks folder (default: the one recorded in OUT/report.json)")


def _add_export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="hand the object-only model to nerfstudio, instant-ngp, "
                       "3DGS, OpenMVS or COLMAP (undistorted images + masks)")
    p.add_argument("out", type=Path, help="a reconstruct output folder")
    p.add_argument("--to", required=True, dest="target",
                   choices=["nerfstudio", "instant-ngp", "3dgs", "openmvs", "colmap"])
    p.add_argument("--dest", type=Path, default=None, help="default OUT/export/<target>")
    p.add_argument("--downscale", default=None,
                   help="nerfstudio image pyramid, comma separated (default 1,2,4,8)")
    p.add_argument("--background", choices=["keep", "black", "white", "alpha"],
                   default="keep", help="pixels outside the mask: kept, filled, or alpha")
    _add_recorded_inputs(p)
    p.add_argument("--overwrite", action="store_true", help="replace a previous export")


def _add_viz(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("viz", help="write OUT/viewer.html: points, cameras, images, masks, "
                       "matches (one static page)")
    p.add_argument("out", type=Path, help="a reconstruct output folder")
    p.add_argument("--baseline", type=Path, default=None,
                   help="a baseline output folder to compare with (e.g. OUT_DEMO/baseline)")
    _add_recorded_inputs(p)
    p.add_argument("--overwrite", action="store_true", help="replace an earlier viewer.html")


def _add_mesh(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("mesh", help="object mesh on the CPU (visual hull from the masks + the "
                       "sparse points, Poisson): OUT/mesh.ply and OUT/mesh.glb")
    p.add_argument("out", type=Path, help="a reconstruct output folder")
    p.add_argument("--resolution", type=int, default=None,
                   help="voxels along the longest side of the carving box (default 128)")
    p.add_argument("--max-outside-fraction", type=float, default=None,
                   help="share of the views whose mask may leave a voxel out (default 0: "
                   "strict; raise it for masks that miss parts of the object)")
    p.add_argument("--trim-unseen", type=float, default=None,
                   help="remove surface no camera sees farther than this share of the "
                   "object's diagonal from every point (default 0: off)")
    p.add_argument("--pictures", type=int, default=0,
                   help="also write OUT/mesh_views.jpg: this many views, each photo beside "
                   "the mesh rendered by its camera (default 0: none)")
    _add_recorded_inputs(p)
    p.add_argument("--overwrite", action="store_true",
                   help="replace an earlier mesh.ply / mesh.glb / mesh_views.jpg")


def _add_segment(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("segment", help="object masks for the images of a capture (COLMAP "
                       "naming), a contact sheet overlays.jpg and segment_report.json")
    p.add_argument("images", type=Path, help="folder of images")
    p.add_argument("--out", type=Path, required=True, help="masks folder")
    p.add_argument("--method", choices=["auto", "salient", "carve", "examples", "sam"],
                   default="auto", help="auto: salient first guess + multi-view hull + "
                   "refinement (carve without onnxruntime); salient: each image alone; carve: "
                   "no network; examples: from masks you drew (--examples); sam: the SAM "
                   "network (--sam-weights)")
    p.add_argument("--examples", type=Path, default=None,
                   help="masks you drew for 1-3 of the images (DIR/<image name>.png)")
    p.add_argument("--sam-weights", type=Path, default=None,
                   help="SAM checkpoint written by pipelines/train_sam.py (--method sam)")
    p.add_argument("--classes", default=None,
                   help="with --method sam: SAM class names, comma separated (default: all)")
    p.add_argument("--device", default="cpu", help="torch device of --method sam/examples")
    p.add_argument("--cache", type=Path, default=None,
                   help="keep the salient maps and the quick cameras in this folder and "
                   "reuse them when the images and options are the same")
    p.add_argument("--overwrite", action="store_true", help="replace masks already in OUT")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sadnet-sfm",
        description="Object-only SfM and semantic-region IR/visible registration (SA-DNet).",
    )
    parser.add_argument("--version", action="version", version=f"sadnet-sfm {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true")
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (_add_reconstruct, _add_segment, _add_baseline, _add_evaluate, _add_demo,
                _add_register, _add_eval_matching, _add_export, _add_viz, _add_mesh,
                _add_import_hloc):
        add(sub)
    return parser


def _options(args: argparse.Namespace, names: dict[str, str]) -> dict:
    """Options the user actually gave (None = keep the dataclass default)."""
    return {key: getattr(args, attr) for attr, key in names.items()
            if getattr(args, attr, None) is not None}


def _camera(args: argparse.Namespace) -> tuple[str | None, list[float] | None]:
    """--camera-model / --camera-params -> (model, params)."""
    if args.camera_params is None:
        if args.camera_model is not None:
            raise ValueError("--camera-model needs --camera-params (COLMAP's parameter order)")
        return None, None
    try:
        params = [float(v) for v in args.camera_params.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--camera-params {args.camera_params!r} must be comma-separated "
                         "numbers, e.g. 1111.1,1111.1,400,400") from None
    return args.camera_model, params


def _sam_classes(text: str | None) -> tuple[str, ...] | None:
    """--classes for SAM: names (``person,car``) or YOLO ids (0 person, 1 bicycle, 2 car)."""
    if text is None:
        return None
    yolo = ("person", "bicycle", "car")
    out = []
    for c in (c.strip() for c in text.split(",")):
        if c.isdigit():
            if int(c) >= len(yolo):
                raise ValueError(f"--classes {text!r}: YOLO id {c} is not one of 0 person, "
                                 "1 bicycle, 2 car; give SAM class names instead")
            c = yolo[int(c)]
        if c:
            out.append(c)
    return tuple(out) or None


def cmd_reconstruct(args: argparse.Namespace) -> int:
    from .confs import merge, preset_values, read_config_file
    from .sfm.config import nest_legacy_options
    from .sfm.pipeline import reconstruct, reconstruct_config_from_dict

    values = _options(args, {"matcher": "matcher", "mapper": "mapper"})
    features = _options(args, {"max_image_size": "max_image_size", "descriptor": "descriptor",
                               "orientation": "orientation"})
    pairs = _options(args, {"pairs": "selection", "num_neighbors": "num_neighbors",
                            "expansion_min_inliers": "expansion_min_inliers",
                            "screen": "screen"})
    if args.screen_min_inliers is not None:
        pairs["screening"] = {"min_inliers": args.screen_min_inliers}
    if args.remove_outliers:
        values["export"] = {"remove_outliers": True}
    for group, given in (("features", features), ("pairs", pairs)):
        if given:
            values[group] = given
    if args.camera is not None:
        values["shared_camera"] = {"auto": None, "single": True, "per-image": False}[args.camera]
    if getattr(args, "pose_refine", None) is not None:
        values["pose_refine"] = {"method": args.pose_refine}
    if args.refine_intrinsics is not None:
        values["refine_intrinsics"] = args.refine_intrinsics
    model, params = _camera(args)
    if params is not None:
        values["intrinsics"] = {"model": model or "PINHOLE", "params": params}
    base = preset_values("reconstruct", args.preset)
    if args.config is not None:
        base = merge(base, nest_legacy_options(read_config_file(args.config)))
    conf = reconstruct_config_from_dict(merge(base, values))
    report = reconstruct(args.images, args.masks, args.out, conf, overwrite=args.overwrite,
                         resume=args.resume)
    _print_summary(report)
    if args.viz and report.num_registered > 0:
        from .handoff.viewer import write_viewer

        write_viewer(args.out)
    return 0 if report.num_registered > 0 else 1


def cmd_import_hloc(args: argparse.Namespace) -> int:
    from .sfm.import_hloc import import_hloc
    from .sfm.pipeline import reconstruct_config_from_dict

    conf = reconstruct_config_from_dict({"mapper": args.mapper})
    report = import_hloc(args.features, args.matches, args.pairs, args.images, args.masks,
                         args.out, conf, overwrite=args.overwrite)
    _print_summary(report)
    return 0 if report.num_registered > 0 else 1


def cmd_segment(args: argparse.Namespace) -> int:
    from .config import from_dict
    from .segment import SegmentConfig, segment_images

    values: dict = {"method": args.method, "device": args.device}
    if args.examples is not None:
        if args.method != "examples":
            raise ValueError("--examples needs --method examples")
        values["examples_dir"] = str(args.examples)
    if args.sam_weights is not None:
        values["sam_weights"] = str(args.sam_weights)
    if args.classes is not None:
        values["classes"] = tuple(c.strip() for c in args.classes.split(",") if c.strip())
    if args.cache is not None:
        values["cache_dir"] = str(args.cache)
    report = segment_images(args.images, args.out, from_dict(SegmentConfig, values),
                            overwrite=args.overwrite)
    print(json.dumps({k: report[k] for k in ("method", "num_images", "num_replaced", "empty",
                                             "notes")}
                     | {"total_s": report["timings_s"]["total"]}, indent=2))
    return 0


def cmd_baseline(args: argparse.Namespace) -> int:
    from .sfm.baseline import run_colmap_sift

    model, params = _camera(args)
    report = run_colmap_sift(args.images, args.out, masks_dir=args.masks,
                             max_image_size=args.max_image_size, mapper=args.mapper,
                             overwrite=args.overwrite, camera_model=model, camera_params=params)
    _print_summary(report)
    return 0 if report.num_registered > 0 else 1


def cmd_evaluate(args: argparse.Namespace) -> int:
    from .sfm.evaluate import evaluate_output

    result = evaluate_output(args.out, args.reference, masks_dir=args.masks)
    print(json.dumps(result, indent=2, default=float))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from .demo import run_demo

    run_demo(args.out, num_views=args.num_views, seed=args.seed, overwrite=args.overwrite,
             roll_deg=args.roll, distance_range=args.distance_range, masks=args.masks,
             pose_refine=args.pose_refine)
    print((Path(args.out) / "comparison.md").read_text())
    return 0


def cmd_register(args: argparse.Namespace) -> int:
    from .config import from_dict
    from .registration.pipeline import RegisterConfig, register

    values: dict = {"transform": args.transform, "ir_box_tighten": args.ir_tighten,
                    "vis_box_tighten": args.vis_tighten, "fusion": args.fusion}
    if args.ifm_weights is not None:
        if args.fusion != "ifm":
            raise ValueError("--ifm-weights needs --fusion ifm")
        values["fusion_weights"] = str(args.ifm_weights)
    elif args.fusion == "ifm":
        raise ValueError("--fusion ifm needs --ifm-weights W (train W with "
                         "`python pipelines/train_ifm.py --out W`)")
    if args.descriptor is not None:
        values["descriptor"] = args.descriptor
    if args.descriptor_weights is not None:
        values["descriptor_weights"] = str(args.descriptor_weights)
    if args.rescale_tol is not None:
        values["rescale_tol"] = args.rescale_tol
    if args.dense_stride is not None:
        if args.dense_stride < 0:
            raise ValueError(f"--dense-stride must be >= 0, got {args.dense_stride}")
        values["dense"] = {"stride": args.dense_stride}
    conf = from_dict(RegisterConfig, values)
    if args.roi == "sam":
        classes: tuple = (0,)
        sam = {"sam_weights": args.sam_weights, "sam_classes": _sam_classes(args.classes)}
    else:
        classes = tuple(int(c) for c in (args.classes or "0").split(",") if c.strip())
        sam = {"sam_weights": args.sam_weights} if args.sam_weights is not None else {}
    report = register(args.ir, args.vis, args.out, ir_mask=args.ir_mask, vis_mask=args.vis_mask,
                      ir_boxes=args.ir_boxes, vis_boxes=args.vis_boxes, roi=args.roi,
                      classes=classes, conf=conf, overwrite=args.overwrite, **sam)
    print(json.dumps(report, indent=2, default=float))
    return 0


def cmd_eval_matching(args: argparse.Namespace) -> int:
    from .registration.eval_matching import eval_matching

    extra: dict = {}
    if args.descriptor is not None:
        extra["descriptor"] = args.descriptor
    if args.descriptor_weights is not None:
        extra["descriptor_options"] = {"weights": args.descriptor_weights}
    if args.sam_weights is not None or args.roi == "sam":
        if args.roi != "sam" or args.sam_weights is None:
            raise ValueError("--roi sam and --sam-weights W go together")
        extra["sam_weights"] = args.sam_weights
        extra["sam_options"] = {"classes": _sam_classes(args.classes)}
    elif args.classes is not None:
        raise ValueError("--classes is for --roi sam (the box protocol uses person boxes)")
    if args.register_config is not None:
        from .config import from_dict
        from .registration.config import RegisterConfig

        if not args.register_config.is_file():
            raise FileNotFoundError(f"--register-config {args.register_config} does not exist")
        extra["register_conf"] = from_dict(RegisterConfig,
                                           json.loads(args.register_config.read_text()))
    results = eval_matching(args.data, args.out, roi=args.roi, window_px=args.window_px,
                            overwrite=args.overwrite, **extra)
    print((Path(args.out) / "results.md").read_text())
    return 0 if results else 1


def cmd_export(args: argparse.Namespace) -> int:
    from .handoff.export import ExportConfig, export_model

    if args.downscale is None:
        factors = (1, 2, 4, 8) if args.target == "nerfstudio" else (1,)
    else:
        try:
            factors = tuple(int(v) for v in args.downscale.split(",") if v.strip())
        except ValueError:
            raise ValueError(f"--downscale {args.downscale!r} must be comma-separated "
                             "integers, e.g. 1,2,4,8") from None
    conf = ExportConfig(args.target, downscale=factors, background=args.background)
    res = export_model(args.out, conf, dest=args.dest, images_dir=args.images,
                       masks_dir=args.masks, overwrite=args.overwrite)
    print(json.dumps({"dest": str(res.dest), "num_images": res.num_images,
                      "num_points": res.num_points, "commands": list(res.commands)}, indent=2))
    return 0


def _keep_earlier(out: Path, names: tuple[str, ...], overwrite: bool, command: str) -> None:
    """Refuse to replace files an earlier ``command`` wrote into ``out`` unless --overwrite."""
    found = [n for n in names if (Path(out) / n).exists()]
    if found and not overwrite:
        raise FileExistsError(f"{Path(out) / found[0]} exists (an earlier `sadnet-sfm "
                              f"{command}`); pass --overwrite to replace it")


def cmd_viz(args: argparse.Namespace) -> int:
    from .handoff.viewer import write_viewer

    _keep_earlier(args.out, ("viewer.html",), args.overwrite, "viz")
    print(write_viewer(args.out, baseline_dir=args.baseline, images_dir=args.images,
                       masks_dir=args.masks))
    return 0


def cmd_mesh(args: argparse.Namespace) -> int:
    from .config import from_dict
    from .handoff.mesh import MeshConfig, mesh_reconstruction, write_mesh_report

    conf = from_dict(MeshConfig, _options(args, {
        "resolution": "resolution", "max_outside_fraction": "max_outside_fraction",
        "trim_unseen": "trim_unseen"}))
    _keep_earlier(args.out, ("mesh.ply", "mesh.glb", "mesh_views.jpg"), args.overwrite, "mesh")
    res = mesh_reconstruction(args.out, conf, images_dir=args.images, masks_dir=args.masks)
    write_mesh_report(Path(args.out), res)
    if args.pictures > 0:
        from .handoff.mesh import mesh_views

        mesh_views(args.out, args.pictures, images_dir=args.images)
    print(json.dumps({"ply": str(res.ply), "glb": str(res.glb), "vertices": res.num_vertices,
                      "triangles": res.num_triangles, "seconds": round(res.seconds, 1)},
                     indent=2))
    return 0


def _print_summary(report) -> None:
    d = report if isinstance(report, dict) else report.to_dict()
    keys = ("num_images", "num_registered", "num_points3d", "mean_reprojection_error_px",
            "mean_track_length", "object_fraction")
    print(json.dumps({k: d.get(k) for k in keys} | {"total_s": d["timings_s"].get("total")},
                     indent=2, default=float))
    for name, why in (d.get("extra") or {}).get("dropped_views", {}).items():
        print(f"not registered: {name}: {why}")


COMMANDS = {
    "reconstruct": cmd_reconstruct,
    "segment": cmd_segment,
    "baseline": cmd_baseline,
    "evaluate": cmd_evaluate,
    "demo": cmd_demo,
    "register": cmd_register,
    "eval-matching": cmd_eval_matching,
    "export": cmd_export,
    "viz": cmd_viz,
    "mesh": cmd_mesh,
    "import-hloc": cmd_import_hloc,
}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _setup_logging(args.verbose)
    start = time.perf_counter()
    try:
        code = COMMANDS[args.command](args)
    except (FileNotFoundError, FileExistsError, ValueError) as exc:
        print(f"sadnet-sfm {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:
        print(f"sadnet-sfm {args.command}: failed: {exc}", file=sys.stderr)
        return 1
    logger.info("%s finished in %.1f s", args.command, time.perf_counter() - start)
    return code


if __name__ == "__main__":
    sys.exit(main())
