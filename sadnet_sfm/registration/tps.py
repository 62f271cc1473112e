"""Thin-plate spline (paper eq. 24) in numpy.

The TPS maps a point x to ``f(x) = a0 + A x + sum_i w_i U(|x - c_i|)`` with the kernel
``U(r) = r^2 log r^2`` (U(0) = 0) and control points c_i. Its parameters solve eq. 24,

    [ K + reg * I   P ] [ w ]   [ dst ]
    [ P^T           0 ] [ a ] = [  0  ],     K_ij = U(|c_i - c_j|),  P = [1, x, y],

``reg = 0`` interpolates the control points exactly; ``reg > 0`` smooths (a least-squares
trade-off between bending and fit). Coordinates are normalised before the solve (centred
on the control points' mean, divided by their RMS radius) for conditioning, so ``reg`` is
scale-invariant: the same value behaves the same at any image resolution. (Scaling the
coordinates only adds an affine term to the kernel, which the side conditions remove.)

``reg="gcv"`` chooses reg by generalised cross-validation (Craven & Wahba 1979; Wahba,
"Spline models for observational data", 1990): with the influence matrix A(reg) mapping
the targets to the fitted values, GCV(reg) = n |(I - A) dst|^2 / tr(I - A)^2 is minimised
over a log grid (:data:`GCV_GRID`). It needs no ground truth: it estimates the noise level of
the control points from their own residuals (quantised or noisy matches -> more smoothing).
GCV assumes independent errors; when neighbouring control points share their error (grid-
quantised matches, whose displacements are piecewise constant) it tends to interpolate.
``reg="ubre"`` instead uses a KNOWN per-axis noise standard deviation ``noise_std`` (pixels;
e.g. stride / sqrt(12) for positions quantised to a grid of that stride) and minimises the
unbiased risk estimate (Mallows' C_p; Wahba 1990, Sec. 4.7)
UBRE(reg) = |(I - A) dst|^2 / n + 2 sigma^2 tr(A) / n (summed over both axes).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["TPS", "fit_tps", "gcv_reg", "tps_kernel", "GCV_GRID", "REG_RULES"]

#: at most this many kernel entries (M x N) are held in memory at once
_CHUNK_ENTRIES = 1 << 22
#: candidate regularisations of ``reg="gcv"`` (normalised units)
GCV_GRID = tuple(float(v) for v in np.logspace(-4, 3, 36))
#: data-driven regularisation rules of :func:`fit_tps`
REG_RULES = ("gcv", "ubre")


def tps_kernel(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """U(|a_i - b_j|) = r^2 log r^2 for float (M, 2) ``a`` and (N, 2) ``b`` -> (M, N)."""
    d2 = np.sum((a[:, None, :] - b[None, :, :]) ** 2, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        k = d2 * np.log(d2)
    k[d2 <= 0.0] = 0.0
    return k


@dataclass(frozen=True)
class TPS:
    """A fitted 2-D thin-plate spline ``src -> dst`` (eq. 24).

    Attributes:
        centres: float64 (N, 2) control points, normalised coordinates.
        weights: float64 (N, 2) kernel weights w.
        affine: float64 (3, 2) affine part a (rows: 1, x, y), normalised coordinates.
        mean: float64 (2,) normalisation centre (pixels).
        scale: normalisation scale (pixels per normalised unit).
        reg: the regularisation used.
    """

    centres: np.ndarray
    weights: np.ndarray
    affine: np.ndarray
    mean: np.ndarray
    scale: float
    reg: float

    def __call__(self, pts: np.ndarray) -> np.ndarray:
        """Map float (M, 2) points (x, y) in source pixels to (M, 2) float64 target pixels.

        Evaluated in chunks so that dense grids (millions of points) fit in memory.
        """
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        out = np.empty_like(pts)
        n = max(1, self.centres.shape[0])
        chunk = max(1, _CHUNK_ENTRIES // n)
        for s in range(0, pts.shape[0], chunk):
            p = (pts[s : s + chunk] - self.mean) / self.scale
            k = tps_kernel(p, self.centres)
            q = k @ self.weights + self.affine[0] + p @ self.affine[1:]
            out[s : s + chunk] = q * self.scale + self.mean
        return out

    def grid(self, height: int, width: int, step: int = 1) -> np.ndarray:
        """Dense map: float32 (height, width, 2), entry [y, x] = f((x, y)).

        With ``step > 1`` the TPS is evaluated every ``step`` pixels and bilinearly
        interpolated in between (the TPS is smooth; step 4 changes the map by well under
        0.1 px for typical warps and is ~16x faster).
        """
        if step <= 1:
            ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
            pts = np.stack([xs.ravel(), ys.ravel()], axis=1)
            return self(pts).reshape(height, width, 2).astype(np.float32)
        import cv2

        xs = np.arange(0, width - 1 + step, step, dtype=np.float64)
        ys = np.arange(0, height - 1 + step, step, dtype=np.float64)
        gx, gy = np.meshgrid(xs, ys)
        coarse = self(np.stack([gx.ravel(), gy.ravel()], 1)).reshape(len(ys), len(xs), 2)
        coarse = coarse.astype(np.float32)
        fy, fx = np.mgrid[0:height, 0:width].astype(np.float32) / float(step)
        return np.stack(
            [cv2.remap(coarse[..., c], fx, fy, cv2.INTER_LINEAR) for c in range(2)], axis=-1
        )


def gcv_reg(kernel: np.ndarray, p: np.ndarray, dst: np.ndarray,
            grid: tuple[float, ...] = GCV_GRID, noise_var: float | None = None
            ) -> tuple[float, np.ndarray]:
    """Generalised cross-validation (or, with ``noise_var``, UBRE) choice of the TPS
    regularisation (eq. 24).

    With Q2 (n, n-3) an orthonormal basis of the null space of P^T and
    B = Q2^T K Q2 = V diag(e) V^T, the residual of the smoothed fit is
    (I - A) dst = Q2 V diag(reg / (e + reg)) V^T Q2^T dst, so GCV is evaluated in O(n) per
    candidate after one eigen-decomposition.

    Args:
        kernel: float (n, n) TPS kernel of the (normalised) control points, no reg.
        p: float (n, 3) [1, x, y]; dst: float (n, 2) normalised targets.
        grid: candidate values.
        noise_var: known per-axis noise variance in normalised units: minimise UBRE
            |(I - A) dst|^2 / n + 2 noise_var tr(A) / n per axis instead of GCV.

    Returns:
        (best reg, score per candidate float64 (len(grid),)).
    """
    n = kernel.shape[0]
    q, _ = np.linalg.qr(p, mode="complete")
    q2 = q[:, 3:]
    e, v = np.linalg.eigh(q2.T @ kernel @ q2)
    e = np.maximum(e, 0.0)
    c2 = np.sum((v.T @ (q2.T @ dst)) ** 2, axis=1)  # (n - 3,), both coordinates
    scores = np.empty(len(grid))
    for i, lam in enumerate(grid):
        f = lam / (e + lam)  # eigenvalues of I - A on the non-affine subspace
        if noise_var is None:
            scores[i] = n * float(np.sum(f**2 * c2)) / max(float(np.sum(f)) ** 2, 1e-300)
        else:  # tr(A) = n - sum(f) per axis (the 3 affine directions are fitted exactly)
            scores[i] = (float(np.sum(f**2 * c2)) + 2.0 * 2.0 * noise_var * (n - float(np.sum(f))))
            scores[i] /= n
    return float(grid[int(np.argmin(scores))]), scores


def fit_tps(src: np.ndarray, dst: np.ndarray, reg: float | str = 0.0,
            noise_std: float | None = None) -> TPS:
    """Fit the TPS mapping ``src`` to ``dst`` (eq. 24).

    Args:
        src: float (N, 2) control points (x, y), pixels.
        dst: float (N, 2) their targets, pixels.
        reg: regularisation lambda >= 0 added to the kernel diagonal (K + reg I), in
            normalised units (see module docstring); 0 = exact interpolation; ``"gcv"`` =
            chosen by generalised cross-validation (:func:`gcv_reg`; needs >= 5 points,
            else 0); ``"ubre"`` = unbiased risk with the known ``noise_std``. The value used
            is ``TPS.reg``.
        noise_std: per-axis noise standard deviation of ``dst`` in pixels (``reg="ubre"``).

    Returns:
        The fitted :class:`TPS`.

    Raises:
        ValueError: shapes differ or are not (N, 2); non-finite values; reg < 0; fewer
            than 3 distinct points; collinear points (an affine map is undetermined); a
            singular system. The caller can then fall back to a homography / affine.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 2 or src.shape != dst.shape:
        raise ValueError(f"fit_tps needs src and dst of equal shape (N, 2); got {src.shape} "
                         f"and {dst.shape}")
    if not (np.isfinite(src).all() and np.isfinite(dst).all()):
        raise ValueError("fit_tps: src/dst contain NaN or inf")
    rule = reg if isinstance(reg, str) else None
    if rule is not None and rule not in REG_RULES:
        raise ValueError(f"fit_tps: reg must be a number >= 0 or one of {REG_RULES}, got {reg!r}")
    if rule is None and (reg < 0 or not np.isfinite(reg)):
        raise ValueError(f"fit_tps: reg must be a finite number >= 0 or one of {REG_RULES}, "
                         f"got {reg}")
    if rule == "ubre" and not (noise_std is not None and noise_std > 0):
        raise ValueError(f"fit_tps: reg='ubre' needs noise_std > 0 (pixels), got {noise_std}")
    # merge duplicated source points (their targets averaged): they make K singular
    uniq, inverse = np.unique(src, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    if uniq.shape[0] < src.shape[0]:
        counts = np.bincount(inverse, minlength=uniq.shape[0]).astype(np.float64)
        dst = np.stack([np.bincount(inverse, dst[:, c], uniq.shape[0]) for c in range(2)], 1)
        dst /= counts[:, None]
        src = uniq
    n = src.shape[0]
    if n < 3:
        raise ValueError(f"fit_tps needs at least 3 distinct control points, got {n}; "
                         "fall back to a translation/homography")
    mean = src.mean(axis=0)
    centred = src - mean
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[0] <= 0 or sv[1] / sv[0] < 1e-6:
        raise ValueError(f"fit_tps: the {n} control points are collinear (singular values "
                         f"{sv[0]:.3g}, {sv[1]:.3g}); the TPS is undetermined, fall back to a "
                         "homography or similarity")
    scale = float(np.sqrt(np.mean(np.sum(centred**2, axis=1))))
    c = centred / scale
    d = (dst - mean) / scale
    k = tps_kernel(c, c)
    p = np.concatenate([np.ones((n, 1)), c], axis=1)
    if rule is not None:
        nv = None if rule == "gcv" else (float(noise_std) / scale) ** 2
        reg = gcv_reg(k, p, d, noise_var=nv)[0] if n >= 5 else 0.0
    k = k + reg * np.eye(n)
    a = np.zeros((n + 3, n + 3))
    a[:n, :n] = k
    a[:n, n:] = p
    a[n:, :n] = p.T
    b = np.zeros((n + 3, 2))
    b[:n] = d
    try:
        sol = np.linalg.solve(a, b)
    except np.linalg.LinAlgError as exc:
        raise ValueError(f"fit_tps: singular TPS system with {n} points ({exc}); try reg > 0 "
                         "or a homography") from exc
    if not np.isfinite(sol).all():
        raise ValueError("fit_tps: the TPS solve gave non-finite parameters; try reg > 0")
    return TPS(centres=c, weights=sol[:n], affine=sol[n:], mean=mean, scale=scale,
               reg=float(reg))
