"""SAM (paper Sec. III-A): its pieces against their equations, a tiny training run, the
checkpoint errors, on-demand selection from examples, and the msrs_seg helpers."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from sadnet_sfm.models.sam import (
    DECISION_THRESHOLD,
    SAM,
    AttentionStripPool,
    SamConfig,
    load_sam,
    save_sam,
    strip_means,
    weighted_bce,
    window_attention,
)


def _naive_window_attention(q, k, v, window):
    """Eq. 3 window by window with explicit loops, only the real (unpadded) tokens."""
    b, d, h, w = q.shape
    out = torch.zeros_like(q)
    for bi in range(b):
        for y0 in range(0, h, window):
            for x0 in range(0, w, window):
                ys, xs = slice(y0, min(y0 + window, h)), slice(x0, min(x0 + window, w))
                qq = q[bi, :, ys, xs].reshape(d, -1).T
                kk = k[bi, :, ys, xs].reshape(d, -1).T
                vv = v[bi, :, ys, xs].reshape(d, -1).T
                a = torch.softmax(qq @ kk.T / math.sqrt(d), dim=-1) @ vv
                out[bi, :, ys, xs] = a.T.reshape(d, ys.stop - ys.start, xs.stop - xs.start)
    return out


@pytest.mark.parametrize("h,w", [(16, 24), (13, 19)])
def test_window_attention_matches_a_naive_loop(h, w):
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 6, h, w, generator=g) for _ in range(3))
    fast = window_attention(q, k, v, window=8)
    assert fast.shape == (2, 6, h, w)
    torch.testing.assert_close(fast, _naive_window_attention(q, k, v, 8), atol=1e-5, rtol=1e-5)
    # attention never crosses a window: changing one window leaves the others unchanged
    k2 = k.clone()
    k2[:, :, :8, :8] += 5.0
    other = window_attention(q, k2, v, window=8)
    torch.testing.assert_close(other[:, :, 8:, :], fast[:, :, 8:, :])
    assert not torch.allclose(other[:, :, :8, :8], fast[:, :, :8, :8])


def test_strip_means_are_row_and_column_means():
    x = torch.randn(2, 3, 5, 7)
    y_h, y_w = strip_means(x)
    assert y_h.shape == (2, 3, 5) and y_w.shape == (2, 3, 7)
    for i in range(5):  # eq. 4: y^h_i = 1/W sum_j x_ij
        torch.testing.assert_close(y_h[:, :, i], sum(x[:, :, i, j] for j in range(7)) / 7)
    for j in range(7):  # eq. 5: y^w_j = 1/H sum_i x_ij
        torch.testing.assert_close(y_w[:, :, j], sum(x[:, :, i, j] for i in range(5)) / 5)


def test_aesp_sums_the_broadcast_strips():
    """With the attention and MLP outputs zeroed the blocks are identities, so AESP returns
    eq. 6 of the plain strip means: y_ij = y^h_i + y^w_j."""
    aesp = AttentionStripPool(4, 2)
    for blk in (aesp.row_block, aesp.col_block):
        for lin in (blk.proj, blk.mlp[2]):
            torch.nn.init.zeros_(lin.weight)
            torch.nn.init.zeros_(lin.bias)
    x = torch.randn(1, 4, 6, 9)
    out = aesp(x)
    y_h, y_w = x.mean(dim=3), x.mean(dim=2)
    for i in range(6):
        for j in range(9):
            torch.testing.assert_close(out[0, :, i, j], y_h[0, :, i] + y_w[0, :, j])
    # with attention, every row's strip feature depends on every other row (global context)
    aesp2 = AttentionStripPool(4, 2)
    x2 = x.clone()
    x2[:, :, 0, :] += 3.0
    diff = (aesp2(x2) - aesp2(x))[0].abs().sum(dim=(0, 2))
    assert (diff[1:] > 1e-4).all()


def test_weighted_bce_by_hand():
    logits = torch.tensor([[[[2.0, -1.0], [0.5, -3.0]]]])
    y = torch.tensor([[[[1.0, 0.0], [0.0, 1.0]]]])
    r = 1 / (1 + np.exp(-logits.numpy().ravel()))
    yy = y.numpy().ravel()
    hand = -np.mean(0.7 * yy * np.log(r) + 0.3 * (1 - yy) * np.log(1 - r))
    assert float(weighted_bce(logits, y, 0.7)) == pytest.approx(hand, rel=1e-6)
    with pytest.raises(ValueError, match="differ"):
        weighted_bce(logits, y[..., :1], 0.7)


@pytest.mark.parametrize("attention", ["both", "lws", "aesp"])
def test_sam_shapes_and_checks(attention):
    model = SAM(SamConfig(attention=attention, classes=("person", "car"))).eval()
    with torch.no_grad():
        out = model(torch.rand(2, 1, 100, 132))
        prob = model.probabilities(torch.rand(1, 1, 100, 132))
    assert out.shape == (2, 2, 13, 17)
    assert prob.shape == (1, 2, 100, 132) and 0 <= prob.min() and prob.max() <= 1
    assert (model.lws is None) == (attention == "aesp")
    assert (model.aesp is None) == (attention == "lws")
    with pytest.raises(ValueError, match="expects"):
        model(torch.rand(1, 3, 64, 64))
    with pytest.raises(ValueError, match="attention"):
        SamConfig(attention="swin")


def _blob_set(n, size, rng):
    """Bright or textured ellipses on a noisy background: images (n, 1, H, W), masks."""
    ys, xs = np.mgrid[0:size, 0:size]
    imgs, masks = [], []
    for _ in range(n):
        img = rng.normal(0.35, 0.08, (size, size))
        m = np.zeros((size, size), bool)
        for _ in range(rng.integers(1, 3)):
            cy, cx = rng.uniform(24, size - 24, 2)
            ry, rx = rng.uniform(12, 22, 2)
            e = ((ys - cy) / ry) ** 2 + ((xs - cx) / rx) ** 2 < 1
            m |= e
        img[m] += 0.35
        imgs.append(np.clip(img, 0, 1))
        masks.append(m)
    return (torch.from_numpy(np.stack(imgs)[:, None].astype(np.float32)),
            torch.from_numpy(np.stack(masks)[:, None].astype(np.float32)))


def test_tiny_sam_learns_blobs():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    x, y = _blob_set(48, 96, rng)
    xv, yv = _blob_set(12, 96, rng)
    model = SAM(SamConfig(width=8, dim=16, heads=2, lws_blocks=1))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    target = F.avg_pool2d(y, 8)
    for _ in range(120):
        idx = torch.from_numpy(rng.integers(0, len(x), 8))
        loss = weighted_bce(model(x[idx]), target[idx], 0.7)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        pred = model.probabilities(xv) > DECISION_THRESHOLD
    inter = (pred & (yv > 0.5)).sum().item()
    union = (pred | (yv > 0.5)).sum().item()
    assert inter / union >= 0.9


def test_checkpoint_round_trip_and_errors(tmp_path: Path):
    model = SAM(SamConfig(width=8, dim=16, classes=("person", "car"))).eval()
    path = tmp_path / "sam.pt"
    save_sam(model, path, {"steps": 1})
    loaded = load_sam(path)
    assert loaded.conf == model.conf and loaded.conf.classes == ("person", "car")
    x = torch.rand(1, 1, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x), model(x))
    with pytest.raises(FileNotFoundError, match="train_sam.py"):
        load_sam(tmp_path / "missing.pt")
    foreign = tmp_path / "foreign.pt"
    torch.save({"format": "sadnet_sfm.xdesc.v1", "config": {}, "state_dict": {}}, foreign)
    with pytest.raises(ValueError, match="not a checkpoint of the SAM"):
        load_sam(foreign)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.pt"):
        load_sam(junk)
    ckpt = torch.load(path, weights_only=True)
    ckpt["state_dict"].pop(next(iter(ckpt["state_dict"])))
    broken = tmp_path / "broken.pt"
    torch.save(ckpt, broken)
    with pytest.raises(ValueError, match="do not fit"):
        load_sam(broken)


def test_segment_sam_and_its_errors(tmp_path: Path):
    from sadnet_sfm.segment.learned import segment_sam

    path = tmp_path / "sam.pt"
    save_sam(SAM(SamConfig(width=8, dim=16, classes=("person", "car"))).eval(), path)
    imgs = {"a": np.zeros((48, 64), np.uint8), "b": np.full((40, 56, 3), 90, np.uint8)}
    out = segment_sam(imgs, path)
    assert out["a"].shape == (48, 64) and out["b"].shape == (40, 56)
    assert out["a"].dtype == bool
    assert segment_sam(imgs, path, classes=["car"])["a"].shape == (48, 64)
    with pytest.raises(ValueError, match="bicycle"):
        segment_sam(imgs, path, classes=["bicycle"])
    with pytest.raises(ValueError, match="uint8"):
        segment_sam({"c": np.zeros((8, 8), np.float32)}, path)


def _shapes_scene(n, rng):
    """A red disc on a textured grey background (the object) plus a blue square (not)."""
    ys, xs = np.mgrid[0:96, 0:128]
    images, masks = {}, {}
    for i in range(n):
        img = rng.integers(60, 140, (96, 128, 1)).repeat(3, axis=2).astype(np.uint8)
        cy, cx = rng.uniform(30, 66), rng.uniform(30, 98)
        disc = (ys - cy) ** 2 + (xs - cx) ** 2 < rng.uniform(12, 20) ** 2
        sy, sx = rng.integers(5, 70), rng.integers(5, 100)
        img[sy:sy + 20, sx:sx + 20] = (40, 60, 200)
        img[disc] = (200, 40, 40)
        images[f"v{i}.png"] = img
        masks[f"v{i}.png"] = disc
    return images, masks


def test_segment_from_examples_on_a_synthetic_capture():
    from sadnet_sfm.segment.learned import ExamplesConfig, segment_from_examples

    rng = np.random.default_rng(1)
    images, masks = _shapes_scene(8, rng)
    conf = ExamplesConfig(max_side=128, steps=120, grabcut=False)
    pred = segment_from_examples(images, {"v0.png": masks["v0.png"], "v1.png": masks["v1.png"]},
                                 seed=0, conf=conf)
    assert set(pred) == set(images)
    ious = [np.logical_and(pred[n], masks[n]).sum() / np.logical_or(pred[n], masks[n]).sum()
            for n in images if n not in ("v0.png", "v1.png")]
    assert np.median(ious) >= 0.8
    with pytest.raises(ValueError, match="nope.png"):
        segment_from_examples(images, {"nope.png": masks["v0.png"]})
    with pytest.raises(ValueError, match="empty"):
        segment_from_examples(images, {"v0.png": np.zeros((96, 128), bool)})
    with pytest.raises(ValueError, match="at least one"):
        segment_from_examples(images, {})


def test_box_scores_and_split():
    from datasets.msrs_seg import box_scores, component_boxes, parse_classes, split_names

    pred = np.zeros((60, 80), bool)
    pred[10:30, 10:20] = True  # matches box 0 exactly
    pred[40:51, 50:70] = True  # 55 % of box 1 (IoU 0.55 -> matched)
    pred[0:5, 70:80] = True  # a false positive
    gt = np.array([[9.5, 9.5, 19.5, 29.5], [49.5, 39.5, 69.5, 59.5], [0, 50, 10, 60]])
    assert len(component_boxes(pred)) == 3
    assert box_scores(pred, gt) == (2, 3, 3)
    assert box_scores(np.zeros((60, 80), bool), gt) == (0, 3, 0)
    names = [f"{i:05d}D.png" for i in range(100)]
    tr, va = split_names(names)
    assert set(tr).isdisjoint(va) and len(tr) + len(va) == 100 and 8 <= len(va) <= 35
    assert split_names(names) == (tr, va)
    assert parse_classes("person, car") == ("person", "car")
    with pytest.raises(ValueError, match="dog"):
        parse_classes("person,dog")


def test_sam_sroi_source_and_command_line_errors(tmp_path: Path, capsys):
    import cv2

    from sadnet_sfm.cli import main
    from sadnet_sfm.registration.eval_matching import eval_matching
    from sadnet_sfm.registration.pipeline import SroiSpec, cli_sroi_specs
    from sadnet_sfm.sroi.sources import get_sroi

    weights = tmp_path / "sam.pt"
    save_sam(SAM(SamConfig(width=8, dim=16, classes=("person", "car"))).eval(), weights)
    grey = np.random.default_rng(0).integers(0, 255, (60, 84), dtype=np.uint8)
    mask = get_sroi("sam", grey, weights=weights, classes=("car",), grow_px=2)
    assert mask.dtype == bool and mask.shape == (60, 84)
    with pytest.raises(ValueError, match="needs weights"):
        get_sroi("sam", grey)
    ir_spec, vis_spec = cli_sroi_specs("sam", sam_weights=weights, sam_classes=("person",))
    assert ir_spec == vis_spec == SroiSpec("sam", {"weights": str(weights),
                                                   "classes": ("person",)})
    with pytest.raises(ValueError, match="--sam-weights"):
        cli_sroi_specs("sam")
    with pytest.raises(ValueError, match="drop --ir-mask"):
        cli_sroi_specs("sam", ir_mask="m.png", sam_weights=weights)
    with pytest.raises(ValueError, match="roi='sam'"):
        cli_sroi_specs("boxes", ir_boxes="a.txt", vis_boxes="b.txt", sam_weights=weights)
    with pytest.raises(ValueError, match="sam_weights"):
        eval_matching(tmp_path, tmp_path / "o", roi="sam")
    ir, vi = tmp_path / "ir.png", tmp_path / "vi.png"
    cv2.imwrite(str(ir), grey)
    cv2.imwrite(str(vi), grey)
    out = tmp_path / "out"
    code = main(["register", str(ir), str(vi), "--out", str(out), "--roi", "sam",
                 "--sam-weights", str(tmp_path / "missing.pt")])
    assert code == 2 and "missing.pt" in capsys.readouterr().err and not out.exists()
    code = main(["register", str(ir), str(vi), "--out", str(out), "--roi", "sam",
                 "--sam-weights", str(weights), "--classes", "bicycle"])
    assert code == 2 and "bicycle" in capsys.readouterr().err
    code = main(["eval-matching", "--data", str(tmp_path), "--out", str(out), "--roi", "sam"])
    assert code == 2 and "--sam-weights" in capsys.readouterr().err


def test_hot_region_keeps_every_warm_part_of_a_person():
    from datasets.msrs_seg import box_iou, component_boxes, hot_region

    rng = np.random.default_rng(0)
    grey = rng.normal(60, 4, (120, 120)).clip(0, 255).astype(np.uint8)
    grey[20:32, 52:64] = 220  # head, hottest
    grey[34:70, 48:68] = 150  # torso, warm
    grey[72:100, 50:56] = 130  # legs, cooler
    grey[72:100, 60:66] = 130
    box = np.array([47.5, 19.5, 68.5, 100.5])
    region = hot_region(grey, box)
    comps = component_boxes(region, 1)
    whole = [comps[:, 0].min(), comps[:, 1].min(), comps[:, 2].max(), comps[:, 3].max()]
    assert box_iou(np.array([whole]), box[None])[0, 0] >= 0.8
    assert 0.3 < region.sum() / ((box[2] - box[0]) * (box[3] - box[1])) < 0.9
    assert not region[:15].any() and not region[105:].any()  # nothing outside the box


def test_visible_images_take_the_label_of_their_infrared_partner():
    from datasets.msrs_seg import SegImage, pseudo_label
    from sadnet_sfm.io.boxes import YoloBox

    rng = np.random.default_rng(1)
    ir = rng.integers(20, 50, (80, 100)).astype(np.uint8)
    ir[20:60, 40:52] = 210
    box = YoloBox(0, 0.46, 0.5, 0.2, 0.6)
    ir_img = SegImage("a.png", "ir", ir, np.dstack([ir] * 3), [box])
    vis = rng.integers(0, 255, (80, 100, 3)).astype(np.uint8)
    vi_img = SegImage("a.png", "vi", vis[..., 0], vis, [])  # no visible box at all
    want = pseudo_label(ir_img, ("person",))
    assert want[0, 20:60, 40:52].mean() > 0.9 and not want[0, :, :30].any()
    assert np.array_equal(pseudo_label(vi_img, ("person",), partner=ir_img), want)
    assert not pseudo_label(vi_img, ("person",)).any()  # own (empty) boxes: nothing
    with pytest.raises(ValueError, match="partner"):
        pseudo_label(vi_img, ("person",), partner=vi_img)


def test_input_scale_threshold_and_small_components(tmp_path: Path):
    import dataclasses

    from sadnet_sfm.segment.learned import drop_small, sam_masks, sam_probabilities

    m = np.zeros((30, 40), bool)
    m[2:4, 2:4] = True  # 4 px
    m[10:20, 10:20] = True  # 100 px
    assert drop_small(m, 5).sum() == 100 and drop_small(m, 0).sum() == 104
    torch.manual_seed(0)
    model = SAM(SamConfig(width=4, dim=8, input_scale=2.0)).eval()
    img = np.random.default_rng(0).integers(0, 255, (36, 52)).astype(np.uint8)
    prob = sam_probabilities(model, img)
    assert prob.shape == (1, 36, 52)
    x = torch.from_numpy(np.zeros((1, 1, 72, 104), np.float32))
    assert model(x).shape[2:] == (9, 13)  # the 1/8 grid of the image at twice its size
    t = float(np.median(prob))
    model.conf = dataclasses.replace(model.conf, threshold=t)
    assert np.array_equal(sam_masks(model, img), prob > t)
    path = tmp_path / "s.pt"
    save_sam(model, path)
    assert load_sam(path).conf.threshold == t and load_sam(path).conf.input_scale == 2.0
    with pytest.raises(ValueError, match="threshold"):
        SamConfig(threshold=1.0)


def test_train_sam_script_checkpoints_resumes_and_logs(tmp_path: Path):
    import json
    import subprocess
    import sys

    import cv2

    root = tmp_path / "seg"
    rng = np.random.default_rng(0)
    for sub in ("ir", "vi", "boxes_ir", "boxes_vi"):
        (root / sub).mkdir(parents=True)
    for i in range(6):
        img = rng.integers(20, 60, (96, 96), dtype=np.uint8)
        img[30:70, 40:56] = 200
        cv2.imwrite(str(root / "ir" / f"{i:05d}D.png"), img)
        cv2.imwrite(str(root / "vi" / f"{i:05d}D.png"), np.dstack([img] * 3))
        for sub in ("boxes_ir", "boxes_vi"):
            (root / sub / f"{i:05d}D.txt").write_text("0 0.5 0.52 0.2 0.45\n")
    out = tmp_path / "w.pt"
    base = [sys.executable, str(Path(__file__).resolve().parents[1] / "pipelines" / "train_sam.py"),
            "--data", str(root), "--out", str(out), "--crop", "64,64", "--batch", "2",
            "--steps", "4", "--checkpoint-every", "2", "--log-every", "1"]
    run = subprocess.run(base, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert load_sam(out).conf.classes == ("person",)
    import importlib.util

    spec = importlib.util.spec_from_file_location("train_sam", base[1])
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    conf = load_sam(out).conf
    assert conf.threshold in mod.THRESHOLDS and conf.min_area in mod.MIN_AREAS
    assert "calibrated on the training images" in run.stdout
    assert '"loss": "bce"' in run.stdout  # the default recipe: the paper's loss
    log = [json.loads(line) for line in (tmp_path / "w.pt.log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2, 3, 4]
    again = subprocess.run(base, capture_output=True, text=True, timeout=300)
    assert again.returncode != 0 and "--overwrite" in again.stderr
    resumed = subprocess.run(base + ["--resume"], capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0 and "resumed" in resumed.stdout
    wrong = subprocess.run(base[:-6] + ["--steps", "9", "--resume"], capture_output=True,
                           text=True, timeout=300)
    assert wrong.returncode != 0 and "--steps" in wrong.stderr
    from datasets.msrs_seg import list_names

    (tmp_path / "msrs_flow" / "vi").mkdir(parents=True)
    (tmp_path / "msrs_flow" / "vi" / "00003D.png").write_bytes(b"")
    with pytest.raises(ValueError, match="never trained on"):
        list_names(root)


def test_out_stride_skips_keep_the_paper_head_and_old_checkpoints(tmp_path: Path):
    from sadnet_sfm.models.sam import CHECKPOINT_FORMAT

    torch.manual_seed(0)
    paper = SAM(SamConfig(width=4, dim=8)).eval()
    x = torch.rand(1, 1, 100, 132)
    for stride, shape in ((4, (25, 33)), (2, (50, 66))):
        model = SAM(SamConfig(width=4, dim=8, out_stride=stride)).eval()
        with torch.no_grad():
            assert model(x).shape[2:] == shape
            assert model.probabilities(x).shape == (1, 1, 100, 132)
        # the paper's modules are all there, with the same parameter shapes; only skips added
        extra = set(model.state_dict()) - set(paper.state_dict())
        assert extra and all(k.split(".")[0] in ("up4", "up2", "fine") for k in extra)
        assert all(model.state_dict()[k].shape == v.shape for k, v in paper.state_dict().items())
    # a checkpoint written before out_stride existed loads as the paper's 1/8 head
    conf = {k: v for k, v in paper.conf.__dict__.items() if k != "out_stride"}
    old = tmp_path / "old.pt"
    torch.save({"format": CHECKPOINT_FORMAT, "config": conf, "state_dict": paper.state_dict(),
                "meta": {}}, old)
    loaded = load_sam(old)
    assert loaded.conf.out_stride == 8
    with torch.no_grad():
        assert torch.equal(loaded(x), paper(x))
    with pytest.raises(ValueError, match="out_stride"):
        SamConfig(out_stride=3)


def test_train_sample_targets_at_the_output_stride_and_object_centres():
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "train_sam", Path(__file__).resolve().parents[1] / "pipelines" / "train_sam.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    lab = np.zeros((1, 120, 160), bool)
    lab[0, 10:60, 20:40] = True  # a large person
    lab[0, 100:106, 140:143] = True  # a small one
    centres = mod.object_centres(lab)
    assert centres.shape == (2, 2)
    assert np.allclose(sorted(centres.tolist()), [[34.5, 29.5], [102.5, 141.0]])
    img = (lab[0] * 200 + 20).astype(np.uint8)
    rng = np.random.default_rng(0)
    x, y = mod.sample(img, lab, (64, 64), rng, 1.0, 4, centres)
    assert x.shape == (1, 64, 64) and y.shape == (1, 16, 16)
    assert 0.0 <= y.min() and y.max() <= 1.0
