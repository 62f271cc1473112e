"""The learned cross-modal descriptor (sadnet_sfm/models/xdesc.py, features/learned.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sadnet_sfm.features import get_descriptor
from sadnet_sfm.models.xdesc import XDesc, XDescConfig, info_nce, load_xdesc, save_xdesc


def test_map_shape_normalisation_and_sampling() -> None:
    torch.manual_seed(0)
    m = XDesc(XDescConfig(width=8, dim=16)).eval()
    x = torch.rand(2, 1, 64, 80)
    with torch.no_grad():
        d = m(x)
        assert d.shape == (2, 16, 8, 10)
        assert torch.allclose(d.norm(dim=1), torch.ones(2, 8, 10), atol=1e-5)
        # a keypoint at a cell centre (8 i + 3.5) reads that cell exactly
        xy = torch.tensor([[[8 * 3 + 3.5, 8 * 2 + 3.5]]]).expand(2, 1, 2)
        s = XDesc.sample(d, xy, (64, 80))
    assert s.shape == (2, 1, 16)
    assert torch.allclose(s[:, 0], d[:, :, 2, 3], atol=1e-5)


def test_info_nce() -> None:
    a = torch.nn.functional.normalize(torch.randn(2, 10, 8), dim=-1)
    perfect = float(info_nce(a, a, temperature=0.01))
    shuffled = float(info_nce(a, a[:, torch.randperm(10)], temperature=0.01))
    assert perfect < 0.05 < shuffled
    flat = torch.nn.functional.normalize(torch.ones(1, 10, 8), dim=-1)
    assert float(info_nce(flat, flat)) == pytest.approx(math.log(10), abs=1e-4)


def test_checkpoint_and_backend(tmp_path) -> None:
    torch.manual_seed(0)
    m = XDesc(XDescConfig(width=8, dim=16)).eval()
    path = tmp_path / "xdesc.pt"
    save_xdesc(m, path)
    with pytest.raises(FileNotFoundError, match="train_xdesc"):
        load_xdesc(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(ValueError, match="junk.pt"):
        load_xdesc(tmp_path / "junk.pt")
    with pytest.raises(ValueError, match="needs weights"):
        get_descriptor("learned_xmodal")
    desc = get_descriptor("learned_xmodal", weights=path)
    rng = np.random.default_rng(0)
    img = rng.random((48, 64)).astype(np.float32)
    kps = np.array([[10.0, 12.0], [40.0, 30.0], [3.0, 44.0]], np.float32)
    out = desc(img, kps)
    assert out.shape == (3, 16) and out.dtype == np.float32
    assert np.allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-5)
    assert desc(img, np.zeros((0, 2), np.float32)).shape == (0, 16)
    with torch.no_grad():
        ref = XDesc.sample(m(torch.from_numpy(img)[None, None]), torch.from_numpy(kps)[None],
                           img.shape)[0].numpy()
    assert np.allclose(out, ref, atol=1e-5)


def test_register_and_eval_matching_take_the_descriptor_flags(monkeypatch, tmp_path) -> None:
    import sadnet_sfm.registration.eval_matching as em
    import sadnet_sfm.registration.pipeline as rp
    from sadnet_sfm.cli import main

    seen = {}

    def fake_register(ir, vis, out, conf=None, **kw):
        seen["conf"] = conf
        return {}

    def fake_eval(data, out, **kw):
        seen["eval"] = kw
        (tmp_path / "e").mkdir(exist_ok=True)
        (tmp_path / "e" / "results.md").write_text("x")
        return {"ok": True}

    monkeypatch.setattr(rp, "register", fake_register)
    monkeypatch.setattr(em, "eval_matching", fake_eval)
    assert main(["register", "ir.png", "vis.png", "--out", str(tmp_path / "o"), "--roi", "full",
                 "--descriptor", "learned_xmodal", "--descriptor-weights", "w.pt"]) == 0
    assert (seen["conf"].descriptor, seen["conf"].descriptor_weights) == ("learned_xmodal",
                                                                          "w.pt")
    assert main(["eval-matching", "--data", "d", "--out", str(tmp_path / "e"),
                 "--descriptor", "learned_xmodal", "--descriptor-weights", "w.pt"]) == 0
    assert seen["eval"]["descriptor"] == "learned_xmodal"
    assert str(seen["eval"]["descriptor_options"]["weights"]) == "w.pt"
