"""MSRS pairs with person / bicycle / car boxes for training SAM (layout of ``ir_vis/msrs_seg``).

Layout under ``root``: ``ir/NAME.png`` (grey), ``vi/NAME.png`` (RGB), ``boxes_ir/NAME.txt``,
``boxes_vi/NAME.txt`` (YOLO boxes annotated separately on each image; ``classes.txt``:
0 person, 1 bicycle, 2 car). No per-pixel labels exist, so :func:`pseudo_label` derives
them from the boxes: inside a box the hot region of the infrared image (:func:`hot_region`:
pixels above the midpoint of the box's Otsu threshold and the median of the surrounding
background, closed, components >= 10 % of the largest, holes filled); outside every box,
background. The pairs are pixel-registered, so a visible image takes its infrared partner's
label by default (``vi_labels="ir"``: the visible annotators missed most far / night
people); ``vi_labels="grabcut"``: the GrabCut region inside the visible image's own boxes
(``sroi.sources.tighten_box``), which mostly falls back to the filled box.

Split by name (:func:`split_names`): a name goes to validation when crc32(name) % 5 == 0
(deterministic, ~20 %). Names that also occur in ``msrs_flow`` (the matching benchmark) are
refused. Evaluation (:func:`box_scores`): connected components of a predicted mask against
the human boxes, one-to-one at IoU >= 0.5.
"""

from __future__ import annotations

import logging
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage

from sadnet_sfm.io.boxes import YoloBox, boxes_to_xyxy, read_yolo_boxes

logger = logging.getLogger("sadnet_sfm")

__all__ = ["CLASS_IDS", "SegImage", "list_names", "split_names", "load_images",
           "pseudo_label", "component_boxes", "box_iou", "box_scores", "parse_classes",
           "cached_labels", "evaluate_split", "hot_region", "VI_LABELS", "calibrate"]

CLASS_IDS = {"person": 0, "bicycle": 1, "car": 2}
MODALITIES = ("ir", "vi")


def parse_classes(text: str | Sequence[str] | None) -> tuple[str, ...]:
    """``"person,car"`` or a sequence -> ``("person", "car")``; None -> ``("person",)``.

    Raises:
        ValueError: an unknown class name.
    """
    if text is None:
        return ("person",)
    names = [c.strip() for c in (text.split(",") if isinstance(text, str) else text)]
    names = [c for c in names if c]
    bad = [c for c in names if c not in CLASS_IDS]
    if bad or not names:
        raise ValueError(f"unknown classes {bad or text!r}; choose from {sorted(CLASS_IDS)}")
    return tuple(dict.fromkeys(names))


@dataclass
class SegImage:
    """One image of msrs_seg.

    Attributes:
        name: pair file name (``"00111D.png"``); modality: ``"ir"`` or ``"vi"``.
        grey: uint8 (H, W) grey image (the network's input); rgb: uint8 (H, W, 3).
        boxes: the image's own boxes (all classes).
    """

    name: str
    modality: str
    grey: np.ndarray
    rgb: np.ndarray
    boxes: list[YoloBox]


def list_names(root: str | Path, flow_root: str | Path | None = None) -> list[str]:
    """Sorted pair names of ``root`` (files of ``root/ir`` with a ``vi`` partner).

    Raises:
        FileNotFoundError: ``root/ir`` missing; ValueError: a name also in ``flow_root/vi``
        (default: ``root/../msrs_flow``), the matching benchmark, which must stay unseen.
    """
    root = Path(root)
    ir = root / "ir"
    if not ir.is_dir():
        raise FileNotFoundError(f"{ir} does not exist; is {root} laid out like "
                                "ir_vis/msrs_seg (ir/, vi/, boxes_ir/, boxes_vi/)?")
    names = sorted(p.name for p in ir.iterdir()
                   if p.suffix.lower() == ".png" and (root / "vi" / p.name).is_file())
    flow_vi = Path(flow_root) / "vi" if flow_root is not None else root.parent / "msrs_flow" / "vi"
    if flow_vi.is_dir():
        clash = sorted(set(names) & {p.name for p in flow_vi.iterdir()})
        if clash:
            raise ValueError(f"{len(clash)} names of {root} are also in {flow_vi.parent} "
                             f"(the matching benchmark, never trained on): {clash[:5]}")
    return names


def split_names(names: Sequence[str]) -> tuple[list[str], list[str]]:
    """(train, validation): validation when crc32(name) % 5 == 0."""
    val = [n for n in names if zlib.crc32(n.encode()) % 5 == 0]
    train = [n for n in names if zlib.crc32(n.encode()) % 5 != 0]
    return train, val


def load_images(root: str | Path, names: Sequence[str],
                modalities: Sequence[str] = MODALITIES) -> list[SegImage]:
    """The images of ``names`` (infrared and / or visible), with their own boxes."""
    root = Path(root)
    out = []
    for name in names:
        stem = Path(name).stem
        for mod in modalities:
            if mod not in MODALITIES:
                raise ValueError(f"modality must be one of {MODALITIES}, got {mod!r}")
            path = root / mod / name
            bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if bgr is None:
                raise ValueError(f"cannot read image {path}")
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
            bpath = root / f"boxes_{mod}" / f"{stem}.txt"
            boxes = read_yolo_boxes(bpath) if bpath.is_file() else []
            out.append(SegImage(name, mod, grey, rgb, boxes))
    return out


LABEL_VERSION = "v2"  # hot_region; part of the label cache key


def hot_region(grey: np.ndarray, box_xyxy: Sequence[float]) -> np.ndarray:
    """bool (H, W): the warm object inside one box (x0, y0, x1, y1 pixel corners) of a uint8
    white-hot infrared image (module docstring); the filled box when nothing stands out."""
    from sadnet_sfm.io.boxes import boxes_to_mask

    h, w = grey.shape
    box = boxes_to_mask(np.asarray([box_xyxy], np.float32), grey.shape)
    if not box.any():
        return box
    rows, cols = np.nonzero(box)
    r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    crop = np.ascontiguousarray(grey[r0:r1, c0:c1])
    bh, bw = r1 - r0, c1 - c0
    R0, R1, C0, C1 = max(0, r0 - bh // 2), min(h, r1 + bh // 2), max(0, c0 - bw), min(w, c1 + bw)
    ring = np.ones((R1 - R0, C1 - C0), bool)
    ring[r0 - R0:r1 - R0, c0 - C0:c1 - C0] = False
    bg = grey[R0:R1, C0:C1][ring]
    if crop.size < 4 or int(crop.max()) == int(crop.min()) or bg.size == 0:
        return box
    otsu, _ = cv2.threshold(crop, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    fg = crop > 0.5 * (otsu + float(np.median(bg)))
    fg = cv2.morphologyEx(fg.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)) > 0
    labels, n = ndimage.label(fg)
    if n == 0:
        return box
    sizes = np.bincount(labels.ravel())[1:]
    keep = np.zeros(n + 1, bool)
    keep[1:] = sizes >= 0.1 * sizes.max()
    out = np.zeros(grey.shape, bool)
    out[r0:r1, c0:c1] = ndimage.binary_fill_holes(keep[labels])
    return out


VI_LABELS = ("ir", "grabcut")


def pseudo_label(img: SegImage, classes: Sequence[str],
                 partner: SegImage | None = None) -> np.ndarray:
    """bool (K, H, W) labels, one per class of ``classes``, from the boxes (module
    docstring: hot region in infrared, background outside boxes). A visible image takes
    the label of its infrared ``partner`` (the pairs are pixel-registered) when given,
    else GrabCut inside its own boxes."""
    from sadnet_sfm.sroi.sources import tighten_box

    if img.modality == "vi" and partner is not None:
        if partner.modality != "ir" or partner.grey.shape != img.grey.shape:
            raise ValueError(f"partner of vi/{img.name} must be an infrared image of the "
                             f"same size, got {partner.modality}/{partner.name}")
        return pseudo_label(partner, classes)
    h, w = img.grey.shape
    out = np.zeros((len(classes), h, w), dtype=bool)
    for k, cls in enumerate(classes):
        boxes = [b for b in img.boxes if b.cls == CLASS_IDS[cls]]
        for box in boxes_to_xyxy(boxes, (h, w)):
            out[k] |= (hot_region(img.grey, box) if img.modality == "ir"
                       else tighten_box(img.rgb, box, "grabcut"))
    return out


def component_boxes(mask: np.ndarray, min_area: int = 20) -> np.ndarray:
    """Bounding boxes (x0, y0, x1, y1) pixel corners, float (K, 4), of the 8-connected
    components of bool (H, W) ``mask`` with at least ``min_area`` pixels."""
    labels, n = ndimage.label(mask, structure=np.ones((3, 3), bool))
    boxes = []
    for k, sl in enumerate(ndimage.find_objects(labels), start=1):
        if sl is None or (labels[sl] == k).sum() < min_area:
            continue
        ys, xs = sl
        boxes.append((xs.start - 0.5, ys.start - 0.5, xs.stop - 0.5, ys.stop - 0.5))
    return np.asarray(boxes, dtype=np.float64).reshape(-1, 4)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU matrix (len(a), len(b)) of (K, 4) corner boxes."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    x0 = np.maximum(a[:, None, 0], b[None, :, 0])
    y0 = np.maximum(a[:, None, 1], b[None, :, 1])
    x1 = np.minimum(a[:, None, 2], b[None, :, 2])
    y1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area = lambda r: (r[:, 2] - r[:, 0]) * (r[:, 3] - r[:, 1])  # noqa: E731
    union = area(a)[:, None] + area(b)[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def box_scores(pred: np.ndarray, gt_boxes: np.ndarray, iou: float = 0.5,
               min_area: int = 20) -> tuple[int, int, int]:
    """(matched, number of human boxes, number of predicted components): components of bool
    (H, W) ``pred`` matched one-to-one (greedy by IoU) to ``gt_boxes`` (K, 4) at >= ``iou``.
    Recall = matched / boxes, precision = matched / components."""
    comps = component_boxes(pred, min_area)
    gt = np.asarray(gt_boxes, np.float64).reshape(-1, 4)
    if len(comps) == 0 or len(gt) == 0:
        return 0, len(gt), len(comps)
    m = box_iou(comps, gt)
    matched = 0
    while True:
        i, j = np.unravel_index(np.argmax(m), m.shape)
        if m[i, j] < iou:
            break
        matched += 1
        m[i, :] = -1.0
        m[:, j] = -1.0
    return matched, len(gt), len(comps)


def cached_labels(root: str | Path, images: Sequence[SegImage], classes: Sequence[str],
                  cache: str | Path | None, vi_labels: str = "ir") -> list[np.ndarray]:
    """:func:`pseudo_label` of every image, read from / written to the ``.npz`` ``cache``
    (keyed by data folder, classes, ``vi_labels`` and image names). ``vi_labels``:
    ``"ir"`` = a visible image takes its infrared partner's label (read from ``root/ir``),
    ``"grabcut"`` = GrabCut inside its own boxes (~1 s per image)."""
    if vi_labels not in VI_LABELS:
        raise ValueError(f"vi_labels must be one of {VI_LABELS}, got {vi_labels!r}")
    key = f"{Path(root).resolve()}|{','.join(classes)}|{LABEL_VERSION}|vi={vi_labels}"
    ids = [f"{im.modality}/{im.name}" for im in images]
    store: dict[str, np.ndarray] = {}
    if cache is not None and Path(cache).is_file():
        with np.load(cache, allow_pickle=False) as z:
            if str(z["key"]) == key:
                store = {k: z[k] for k in z.files if k != "key"}
    shape = {}
    todo = [i for i, k in enumerate(ids) if k not in store]
    if todo:
        from tqdm import tqdm

        for i in tqdm(todo, desc="pseudo-labels", unit="image"):
            partner = None
            if images[i].modality == "vi" and vi_labels == "ir":
                partner = load_images(root, [images[i].name], ("ir",))[0]
            lab = pseudo_label(images[i], classes, partner)
            store[ids[i]] = np.packbits(lab.ravel())
            shape[ids[i]] = lab.shape
        if cache is not None:
            Path(cache).parent.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(cache, key=np.asarray(key), **store)
    out = []
    for im, k in zip(images, ids, strict=True):
        s = shape.get(k, (len(classes), *im.grey.shape))
        out.append(np.unpackbits(store[k], count=int(np.prod(s))).reshape(s).astype(bool))
    return out


def _person_boxes(im: SegImage) -> np.ndarray:
    return boxes_to_xyxy([b for b in im.boxes if b.cls == CLASS_IDS["person"]], im.grey.shape)


CALIBRATION_THRESHOLDS = (0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.7)
CALIBRATION_MIN_AREAS = (0, 40, 80, 160)


def calibrate(model, root: str | Path, names: Sequence[str], device: str = "cpu",
              thresholds: Sequence[float] = CALIBRATION_THRESHOLDS,
              min_areas: Sequence[int] = CALIBRATION_MIN_AREAS) -> dict:
    """Decision threshold and minimum component area of a person SAM ``model`` chosen on
    the infrared images of ``names`` (give training names only): the pair with the best
    person box F1 (:func:`box_scores`); ties -> the higher recall. Returns
    ``{"threshold", "min_area", "table": [[t, a, recall, precision, f1], ...]}``."""
    from sadnet_sfm.segment.learned import drop_small, sam_probabilities

    classes = model.conf.classes
    if "person" not in classes:
        raise ValueError(f"calibration needs a 'person' map; the weights know {list(classes)}")
    k = classes.index("person")
    probs, gts = [], []
    for im in load_images(root, names, ("ir",)):
        probs.append(sam_probabilities(model, im.grey if model.conf.in_channels == 1 else im.rgb,
                                       device)[k])
        gts.append(_person_boxes(im))
    table = []
    for t in thresholds:
        for a in min_areas:
            tp = nb = nc = 0
            for p, gt in zip(probs, gts, strict=True):
                m, b, c = box_scores(drop_small(p > t, a), gt)
                tp, nb, nc = tp + m, nb + b, nc + c
            r, pr = tp / max(nb, 1), tp / max(nc, 1)
            table.append([float(t), int(a), r, pr, 2 * r * pr / max(r + pr, 1e-12)])
    best = max(table, key=lambda row: (round(row[4], 6), row[2]))
    return {"threshold": best[0], "min_area": best[1], "table": table}


def evaluate_split(weights: str | Path, root: str | Path, names: Sequence[str] | None = None,
                   device: str = "cpu", threshold: float | None = None,
                   cache: str | Path | None = None, vi_labels: str = "ir") -> dict:
    """SAM ``weights`` on the validation split (default) of ``root``, per modality: person
    box recall / precision (:func:`box_scores`, IoU >= 0.5, against each image's own boxes;
    visible images also against the infrared boxes of the registered partner,
    ``vi_vs_ir_boxes``) and pooled IoU of every class map against the box-derived labels
    (``vi_labels`` as in :func:`cached_labels`). Masks: ``segment.learned.sam_masks`` with
    the weights' threshold / minimum area (or ``threshold``)."""
    from sadnet_sfm.models.sam import load_sam
    from sadnet_sfm.segment.learned import sam_masks

    model = load_sam(weights).to(device)
    classes = model.conf.classes
    if names is None:
        names = split_names(list_names(root))[1]
    images = load_images(root, names)
    labels = cached_labels(root, images, classes, cache, vi_labels)
    ir_boxes = {im.name: _person_boxes(im) for im in images if im.modality == "ir"}
    res: dict = {"weights": str(weights), "classes": list(classes), "num_pairs": len(names),
                 "attention": model.conf.attention, "input_scale": model.conf.input_scale,
                 "threshold": model.conf.threshold if threshold is None else threshold,
                 "min_area": model.conf.min_area, "vi_labels": vi_labels, "per_image": {}}
    for mod in MODALITIES:
        tp = nb = nc = 0
        tp2 = nb2 = 0
        inter = np.zeros(len(classes))
        union = np.zeros(len(classes))
        for im, lab in zip(images, labels, strict=True):
            if im.modality != mod:
                continue
            pred = sam_masks(model, im.grey if model.conf.in_channels == 1 else im.rgb,
                             device, threshold)
            inter += (pred & lab).sum(axis=(1, 2))
            union += (pred | lab).sum(axis=(1, 2))
            if "person" in classes:
                p = pred[classes.index("person")]
                m, b, c = box_scores(p, _person_boxes(im))
                tp, nb, nc = tp + m, nb + b, nc + c
                res["per_image"][f"{mod}/{im.name}"] = [m, b, c]
                if mod == "vi":
                    m2, b2, _ = box_scores(p, ir_boxes[im.name])
                    tp2, nb2 = tp2 + m2, nb2 + b2
        res[mod] = {"person_box_recall": tp / nb if nb else None,
                    "person_box_precision": tp / nc if nc else None,
                    "person_boxes": nb, "components": nc,
                    "iou_vs_labels": {c: float(inter[k] / union[k]) if union[k] else None
                                      for k, c in enumerate(classes)}}
        if mod == "vi" and nb2:
            res[mod]["vs_ir_boxes"] = {"person_box_recall": tp2 / nb2,
                                       "person_box_precision": tp2 / nc if nc else None,
                                       "person_boxes": nb2}
    return res
