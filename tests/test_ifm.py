"""The learned fusion module (sadnet_sfm/models/ifm.py) and its fuser (fusion/learned.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from sadnet_sfm.fusion import get_fuser, list_fusers
from sadnet_sfm.fusion.metrics import ssim as ssim_metric
from sadnet_sfm.models.ifm import IFM, IFMConfig, ifm_loss, load_ifm, save_ifm, ssim_torch


def _images(n: int, size: int, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        noise = cv2.GaussianBlur(rng.normal(size=(size, size)).astype(np.float32), (0, 0), 2.0)
        out.append((noise - noise.min()) / (noise.max() - noise.min()))
    return torch.from_numpy(np.stack(out)[:, None])


def test_ifm_shapes_and_range() -> None:
    torch.manual_seed(0)
    m = IFM(IFMConfig(channels=8, context=8)).eval()
    x = _images(2, 37)  # odd size: the 1/4 context is upsampled to the input size
    with torch.no_grad():
        y = m(x)
        f = m.fuse(x[:1], x[1:])
        a = m.attention(x)
    assert y.shape == x.shape and f.shape == (1, 1, 37, 37) and a.shape == (2, 1, 37, 37)
    assert float(y.min()) >= 0.0 and float(y.max()) <= 1.0
    assert float(a.min()) >= 0.0 and float(a.max()) <= 1.0
    with pytest.raises(ValueError, match="equal shapes"):
        m.fuse(x[:1], x[:1, :, :30])


def test_sca_is_symmetric_and_keeps_equal_inputs() -> None:
    f = torch.rand(1, 4, 5, 6)
    g = torch.rand(1, 4, 5, 6)
    assert torch.allclose(IFM.sca(f, g), IFM.sca(g, f), atol=1e-6)
    assert torch.allclose(IFM.sca(f, f), f, atol=1e-6)


def test_ssim_torch_matches_the_metric_and_the_loss_formula() -> None:
    x = _images(2, 48, seed=1)
    a, b = x[:1], (0.7 * x[:1] + 0.3 * x[1:])
    ours = float(ssim_torch(a, b))
    ref = ssim_metric(a[0, 0].numpy(), b[0, 0].numpy())  # 0-255 scale, 5-px border dropped
    assert ours == pytest.approx(ref, abs=1e-4)
    assert float(ssim_torch(a, a)) == pytest.approx(1.0, abs=1e-6)
    loss = float(ifm_loss(b, a))
    assert loss == pytest.approx(0.3 * (1 - ours) + 0.7 * float((b - a).abs().mean()), abs=1e-6)
    assert float(ifm_loss(a, a)) == pytest.approx(0.0, abs=1e-6)


def test_training_reduces_the_reconstruction_loss() -> None:
    torch.manual_seed(0)
    m = IFM(IFMConfig(channels=8, context=8))
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    x = _images(4, 32, seed=2)
    first = None
    for _ in range(40):
        loss = ifm_loss(m(x), x)
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        assert float(ifm_loss(m(x), x)) < 0.6 * first


def test_checkpoint_round_trip_and_clear_errors(tmp_path) -> None:
    torch.manual_seed(0)
    m = IFM(IFMConfig(channels=8, context=8)).eval()
    path = tmp_path / "w" / "ifm.pt"
    save_ifm(m, path, {"steps": 0})
    loaded = load_ifm(path)
    x = _images(2, 24)
    with torch.no_grad():
        assert torch.allclose(loaded.fuse(x[:1], x[1:]), m.fuse(x[:1], x[1:]))
    with pytest.raises(FileNotFoundError, match="train_ifm"):
        load_ifm(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.pt"):
        load_ifm(tmp_path / "junk.pt")
    torch.save({"state_dict": {}}, tmp_path / "foreign.pt")
    with pytest.raises(ValueError, match="not a checkpoint of the IFM"):
        load_ifm(tmp_path / "foreign.pt")

    assert "ifm" in list_fusers()
    with pytest.raises(ValueError, match="needs weights"):
        get_fuser("ifm")
    fuser = get_fuser("ifm", weights=path)
    ir, vi = x[0, 0].numpy(), x[1, 0].numpy()
    fused = fuser(ir, vi)
    assert fused.shape == ir.shape and fused.dtype == np.float32
    assert 0.0 <= fused.min() and fused.max() <= 1.0


def test_register_with_ifm_fusion(tmp_path) -> None:
    from sadnet_sfm.cli import main
    from sadnet_sfm.registration.pipeline import RegisterConfig, register

    torch.manual_seed(0)
    weights = tmp_path / "ifm.pt"
    save_ifm(IFM(IFMConfig(channels=8, context=8)), weights)
    rng = np.random.default_rng(3)
    noise = cv2.GaussianBlur(rng.normal(size=(120, 160)).astype(np.float32), (0, 0), 2.0)
    vis = ((noise - noise.min()) / (noise.max() - noise.min()) * 255).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "vis.png"), vis)
    cv2.imwrite(str(tmp_path / "ir.png"), np.roll(255 - vis, 2, axis=1))
    conf = RegisterConfig(working_height=120, fusion="ifm", fusion_weights=str(weights))
    rep = register(tmp_path / "ir.png", tmp_path / "vis.png", tmp_path / "out", conf=conf)
    assert (tmp_path / "out" / "fused.png").is_file() and rep["num_inliers"] > 0
    # missing weights fail before any output is written
    with pytest.raises(FileNotFoundError, match="train_ifm"):
        register(tmp_path / "ir.png", tmp_path / "vis.png", tmp_path / "out2",
                 conf=RegisterConfig(fusion="ifm", fusion_weights=str(tmp_path / "no.pt")))
    assert not (tmp_path / "out2").exists()
    assert main(["register", "ir.png", "vis.png", "--out", str(tmp_path / "o3"),
                 "--fusion", "ifm"]) == 2
    assert main(["register", "ir.png", "vis.png", "--out", str(tmp_path / "o4"),
                 "--ifm-weights", str(weights)]) == 2
