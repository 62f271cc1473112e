"""SAM training losses beside the paper's weighted BCE: the focal form and the per-object
Dice (``models/sam.py``), against hand computations; ``train_sam.py --loss`` and
``bench_sam.py validate --split train``."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from sadnet_sfm.models.sam import focal_bce, object_dice, object_regions, weighted_bce

TRAIN_SAM = Path(__file__).resolve().parents[1] / "pipelines" / "train_sam.py"


def test_focal_bce_by_hand_and_its_checks():
    logits = torch.tensor([[[[2.0, -1.0], [0.5, -3.0]]]])
    y = torch.tensor([[[[1.0, 0.0], [0.25, 1.0]]]])
    assert float(focal_bce(logits, y, 0.7, 0.0)) == pytest.approx(
        float(weighted_bce(logits, y, 0.7)), rel=1e-6)
    r = 1 / (1 + np.exp(-logits.numpy().ravel()))
    yy = y.numpy().ravel()
    per = -(0.7 * yy * np.log(r) + 0.3 * (1 - yy) * np.log(1 - r))
    hand = np.mean(per * np.abs(yy - r) ** 2)
    assert float(focal_bce(logits, y, 0.7, 2.0)) == pytest.approx(hand, rel=1e-6)
    # an easy cell (r close to its target) counts far less than under the plain BCE
    easy = torch.tensor([[[[-6.0]]]])
    zero = torch.zeros(1, 1, 1, 1)
    assert float(focal_bce(easy, zero)) < 1e-3 * float(weighted_bce(easy, zero))
    with pytest.raises(ValueError, match="differ"):
        focal_bce(logits, y[..., :1])
    with pytest.raises(ValueError, match="gamma"):
        focal_bce(logits, y, 0.7, -1.0)


def test_object_regions_grow_each_component():
    cells = np.zeros((2, 20, 30), np.float32)
    cells[0, 4:8, 10:12] = 0.6  # 4 x 2 cells -> grown by 2 rows, 1 column
    cells[0, 15:16, 0:1] = 0.3  # 1 x 1 at the border -> grown by 1, clipped
    cells[0, 10, 25] = 0.01  # below min_mass: no object
    cells[1, 0:20, 28:30] = 1.0  # second class, touching two borders
    regs = sorted(object_regions(cells, margin=0.5))
    assert regs == [(0, 2, 10, 9, 13), (0, 14, 17, 0, 2), (1, 0, 20, 27, 30)]
    assert object_regions(np.zeros((1, 8, 8), np.float32)) == []


def test_object_dice_by_hand_and_equal_weight_per_object():
    target = torch.zeros(1, 1, 10, 10)
    target[0, 0, 1:3, 1:3] = 1.0
    logits = torch.full((1, 1, 10, 10), -2.0)
    logits[0, 0, 1:2, 1:3] = 1.0
    region = [[(0, 0, 4, 0, 4)]]
    r = torch.sigmoid(logits)[0, 0, 0:4, 0:4]
    y = target[0, 0, 0:4, 0:4]
    hand = 1 - (2 * float((r * y).sum()) + 1) / (float(r.sum() + y.sum()) + 1)
    assert float(object_dice(logits, target, region)) == pytest.approx(hand, rel=1e-6)
    # a large object predicted well and a small one missed: the small one weighs half
    big_small = torch.zeros(1, 1, 40, 40)
    big_small[0, 0, 2:32, 2:22] = 1.0
    big_small[0, 0, 35:37, 35:37] = 1.0
    pred = torch.where(big_small > 0, 30.0, -30.0)
    pred[0, 0, 35:37, 35:37] = -30.0
    regs = [object_regions(big_small[0].numpy())]
    assert len(regs[0]) == 2
    loss = float(object_dice(pred, big_small, regs))
    assert loss == pytest.approx(0.5 * (1 - 1 / (4 + 1)), abs=1e-3)
    # no object: zero, and still differentiable
    empty = torch.zeros(2, 1, 6, 6, requires_grad=True)
    out = object_dice(empty, torch.zeros(2, 1, 6, 6), [[], []])
    out.backward()
    assert out.item() == 0.0 and empty.grad is not None
    with pytest.raises(ValueError, match="region lists"):
        object_dice(empty, torch.zeros(2, 1, 6, 6), [[]])


def _synthetic_msrs(root: Path) -> None:
    import cv2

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


def test_train_sam_with_focal_dice_loss_and_resume_guard(tmp_path: Path):
    from sadnet_sfm.models.sam import load_sam

    root = tmp_path / "seg"
    _synthetic_msrs(root)
    out = tmp_path / "w.pt"
    base = [sys.executable, str(TRAIN_SAM), "--data", str(root), "--out", str(out),
            "--crop", "64,64", "--batch", "2", "--steps", "3", "--checkpoint-every", "2",
            "--width", "4", "--dim", "8", "--no-calibrate"]
    run = subprocess.run(base + ["--loss", "focal+dice"], capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert '"loss": "focal+dice"' in run.stdout
    assert load_sam(out).conf.width == 4
    other = subprocess.run(base + ["--loss", "bce", "--resume"], capture_output=True,
                           text=True, timeout=300)
    assert other.returncode != 0 and "--loss" in other.stderr
    # bench_sam.py validate scores the training split too (fit vs generalisation)
    import json

    bench = Path(__file__).resolve().parents[1] / "pipelines" / "bench_sam.py"
    res_dir = tmp_path / "val"
    val = subprocess.run([sys.executable, str(bench), "validate", "--weights", str(out),
                          "--data", str(root), "--split", "train", "--out", str(res_dir)],
                         capture_output=True, text=True, timeout=300)
    assert val.returncode == 0, val.stderr[-2000:]
    res = json.loads((res_dir / "validate_train.json").read_text())[str(out)]
    from datasets.msrs_seg import list_names, split_names

    train = split_names(list_names(root))[0]
    assert res["split"] == "train" and res["num_pairs"] == len(train) > 0
    assert res["ir"]["person_boxes"] == len(train)  # one box per synthetic image
