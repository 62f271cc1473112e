"""Pose-alignment geometry for :mod:`sadnet_sfm.sfm.evaluate` (pure numpy).

- :func:`umeyama_sim3` / :func:`align_sim3`: similarity ``dst ~ s R src + t`` (Umeyama
  1991) of the camera centres, optionally robust (RANSAC over triplets, then refits on
  the inliers);
- :func:`align_rotation_aware`: Sim(3) from the rotations (robust rotation mean) and then
  the centres (LMedS);
- :func:`relative_pose_errors`, :func:`pose_auc`: relative rotation / translation-direction
  errors of every camera pair and the pose AUC (no alignment);
- :func:`rotation_median`, :func:`pairwise_rotation_deg`: rotation averaging helpers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Sim3:
    """``x_dst = scale * R @ x_src + t``; ``inliers`` (N,) bool of the fit's points."""

    scale: float
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)
    inliers: np.ndarray  # bool (N,)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform points (N, 3) -> (N, 3)."""
        return self.scale * np.asarray(points, dtype=np.float64) @ self.R.T + self.t


def _umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = float((xs**2).sum() / len(src))
    if var_s <= 1e-18:
        raise ValueError("Sim(3) alignment: all source points coincide")
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / var_s)
    t = mu_d - s * R @ mu_s
    return s, R, t


def align_sim3(
    src: np.ndarray,
    dst: np.ndarray,
    robust: bool = True,
    threshold: float | None = None,
    iterations: int = 500,
    seed: int = 0,
) -> Sim3:
    """Sim(3) ``dst ~ s R src + t`` with the inlier set.

    Args:
        src, dst: float (N, 3), N >= 3 corresponding points (e.g. camera centres).
        robust: RANSAC over random triplets (all triplets when N is small), then two
            refits on the inliers; else plain least squares (all inliers).
        threshold: inlier distance in ``dst`` units; default 0.1 x the median distance of
            ``dst`` to its centroid (10 % of the scene radius).
        iterations: number of random triplets.
        seed: RNG seed (the result is deterministic).

    Raises:
        ValueError: shapes differ, fewer than 3 points, or degenerate points.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"Sim(3): src {src.shape} and dst {dst.shape} must both be (N, 3)")
    n = len(src)
    if n < 3:
        raise ValueError(f"Sim(3) alignment needs >= 3 point pairs, got {n}")
    if not robust or n == 3:
        s, R, t = _umeyama(src, dst)
        return Sim3(s, R, t, np.ones(n, dtype=bool))
    if threshold is None:
        threshold = 0.1 * float(np.median(np.linalg.norm(dst - dst.mean(axis=0), axis=1)))
    rng = np.random.default_rng(seed)
    if n <= 20:
        from itertools import combinations

        samples = np.array(list(combinations(range(n), 3)))
    else:
        samples = np.stack([rng.choice(n, 3, replace=False) for _ in range(iterations)])
    best_inl, best_cost = None, np.inf
    for idx in samples:
        try:
            s, R, t = _umeyama(src[idx], dst[idx])
        except ValueError:
            continue
        if not np.isfinite(s) or s <= 0:
            continue
        res = np.linalg.norm(s * src @ R.T + t - dst, axis=1)
        cost = np.minimum(res, threshold).sum()  # MSAC cost
        if cost < best_cost:
            best_cost, best_inl = cost, res < threshold
    if best_inl is None or best_inl.sum() < 3:
        s, R, t = _umeyama(src, dst)
        return Sim3(s, R, t, np.ones(n, dtype=bool))
    inl = best_inl
    for _ in range(3):
        s, R, t = _umeyama(src[inl], dst[inl])
        res = np.linalg.norm(s * src @ R.T + t - dst, axis=1)
        new = res < threshold
        if new.sum() < 3 or np.array_equal(new, inl):
            break
        inl = new
    return Sim3(s, R, t, inl)


def umeyama_sim3(
    src: np.ndarray, dst: np.ndarray, robust: bool = False, threshold: float | None = None
) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity ``(s, R (3, 3), t (3,))`` with ``dst ~ s R src + t`` (Umeyama 1991).

    ``robust=True`` fits on the RANSAC inliers (see :func:`align_sim3`).
    """
    sim = align_sim3(src, dst, robust=robust, threshold=threshold)
    return sim.scale, sim.R, sim.t


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees (atan2 form: accurate near 0 and 180)."""
    c = (np.trace(R) - 1.0) / 2.0
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return float(np.degrees(np.arctan2(0.5 * np.linalg.norm(w), c)))


def _angles_to_deg(R: np.ndarray, Qs: np.ndarray) -> np.ndarray:
    """Angles (N,) in degrees of ``R^T Q_i`` for R (3, 3), Qs (N, 3, 3)."""
    return np.array([rotation_angle_deg(R.T @ Q) for Q in Qs])


def _project_so3(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def pairwise_rotation_deg(Qs: np.ndarray) -> np.ndarray:
    """Geodesic distances (N, N) in degrees between rotations Qs (N, 3, 3): the angle of
    ``Q_i^T Q_j`` (from quaternions, in the atan2 form: accurate near 0)."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(np.asarray(Qs, dtype=np.float64)).as_quat()  # (N, 4) x y z w
    v, w = q[:, :3], q[:, 3]
    # q_i^* q_j: scalar w_i w_j + v_i . v_j, vector w_i v_j - w_j v_i - v_i x v_j
    scal = w[:, None] * w[None, :] + v @ v.T
    vec = (w[:, None, None] * v[None, :, :] - w[None, :, None] * v[:, None, :]
           - np.cross(v[:, None, :], v[None, :, :]))
    return np.degrees(2.0 * np.arctan2(np.linalg.norm(vec, axis=2), np.abs(scal)))


def rotation_median(Qs: np.ndarray, iterations: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """Robust mean of rotations Qs (N, 3, 3), N >= 1: the geodesic L1 median (Weiszfeld
    IRLS on SO(3), Hartley et al. 2011, started at the medoid), then the chordal L2 mean
    of the inliers (angle to the median < 3 x 1.4826 x the median angle).

    Returns:
        (R (3, 3), inliers bool (N,)).
    """
    from scipy.spatial.transform import Rotation

    Qs = np.asarray(Qs, dtype=np.float64)
    if Qs.ndim != 3 or Qs.shape[1:] != (3, 3) or len(Qs) == 0:
        raise ValueError(f"rotation_median: expected rotations (N, 3, 3), N >= 1, got "
                         f"{Qs.shape}")
    R = Qs[int(np.argmin(pairwise_rotation_deg(Qs).sum(axis=1)))]
    for _ in range(iterations):
        v = Rotation.from_matrix(np.einsum("ba,nbc->nac", R, Qs)).as_rotvec()  # log(R^T Q)
        norm = np.linalg.norm(v, axis=1)
        use = norm > 1e-12  # modified Weiszfeld: a sample at the estimate has no direction
        if not use.any():
            break
        step = (v[use] / norm[use, None]).sum(axis=0) / (1.0 / norm[use]).sum()
        R = R @ Rotation.from_rotvec(step).as_matrix()
        if np.linalg.norm(step) < 1e-12:
            break
    err = _angles_to_deg(R, Qs)
    inliers = err <= max(3.0 * 1.4826 * float(np.median(err)), 1e-9)
    return _project_so3(Qs[inliers].sum(axis=0)), inliers


def _scale_translation(x: np.ndarray, y: np.ndarray) -> tuple[float, np.ndarray]:
    """Least-squares ``y ~ s x + t`` (x, y (N, 3), rotation already applied to x)."""
    mx, my = x.mean(axis=0), y.mean(axis=0)
    den = float(((x - mx) ** 2).sum())
    if den <= 1e-18:
        raise ValueError("alignment: all estimated camera centres coincide")
    s = float(((x - mx) * (y - my)).sum() / den)
    return s, my - s * mx


def align_rotation_aware(
    R_est: np.ndarray,
    c_est: np.ndarray,
    R_ref: np.ndarray,
    c_ref: np.ndarray,
    threshold: float,
    max_pairs: int = 2000,
    seed: int = 0,
) -> tuple[Sim3, np.ndarray]:
    """Sim(3) estimated world -> reference world from the cameras' rotations and centres.

    The rotation is :func:`rotation_median` of ``R_ref_i^T R_est_i`` (a camera's rotation
    in the reference world is ``R_est R^T``); with it fixed, scale and translation come
    from the centres: least median of squares over pairs of cameras (all pairs, or
    ``max_pairs`` random ones), then least squares on the cameras within ``threshold``
    (or within 2.5 robust sigmas of the LMedS fit when that is larger), three times.

    Args:
        R_est, R_ref: world-to-camera rotations (N, 3, 3); c_est, c_ref: centres (N, 3);
            N >= 2 with distinct estimated centres.
        threshold: centre inlier distance in reference units.

    Returns:
        (Sim3 whose ``inliers`` are the centre inliers, rotation inliers bool (N,)).
    """
    R_est, R_ref = np.asarray(R_est, np.float64), np.asarray(R_ref, np.float64)
    c_est, c_ref = np.asarray(c_est, np.float64), np.asarray(c_ref, np.float64)
    n = len(c_est)
    if n < 2 or R_est.shape != (n, 3, 3) or R_ref.shape != (n, 3, 3) or c_ref.shape != (n, 3):
        raise ValueError(f"alignment: need N >= 2 matching rotations (N, 3, 3) and centres "
                         f"(N, 3), got {R_est.shape}, {c_est.shape}, {R_ref.shape}, "
                         f"{c_ref.shape}")
    R, rot_inliers = rotation_median(np.einsum("nba,nbc->nac", R_ref, R_est))
    x, y = c_est @ R.T, c_ref
    i, j = np.triu_indices(n, 1)
    if len(i) > max_pairs:
        pick = np.random.default_rng(seed).choice(len(i), max_pairs, replace=False)
        i, j = i[pick], j[pick]
    dx, dy = x[i] - x[j], y[i] - y[j]
    den = (dx**2).sum(axis=1)
    ok = den > 1e-18
    if not ok.any():
        raise ValueError("alignment: all estimated camera centres coincide")
    i, j, dx, dy, den = i[ok], j[ok], dx[ok], dy[ok], den[ok]
    s = (dx * dy).sum(axis=1) / den  # (K,)
    t = 0.5 * (y[i] + y[j] - s[:, None] * (x[i] + x[j]))  # (K, 3)
    res = np.linalg.norm(s[:, None, None] * x[None] + t[:, None] - y[None], axis=2)  # (K, N)
    med = np.median(res, axis=1)
    med[s <= 0] = np.inf
    best = int(np.argmin(med))
    scale, trans = float(s[best]), t[best]
    tol = max(threshold, 2.5 * 1.4826 * float(med[best])) if np.isfinite(med[best]) else np.inf
    inl = np.linalg.norm(scale * x + trans - y, axis=1) < tol
    for _ in range(3):
        if inl.sum() < 2:
            inl = np.ones(n, dtype=bool)
        scale, trans = _scale_translation(x[inl], y[inl])
        new = np.linalg.norm(scale * x + trans - y, axis=1) < tol
        if new.sum() < 2 or np.array_equal(new, inl):
            break
        inl = new
    return Sim3(scale, R, trans, inl), rot_inliers


POSE_AUC_THRESHOLDS_DEG = (1.0, 2.0, 5.0, 10.0)


def pose_auc(errors: np.ndarray, thresholds: tuple[float, ...] = POSE_AUC_THRESHOLDS_DEG
             ) -> list[float]:
    """Pose AUC: the area under the recall-vs-error curve from 0 to each threshold,
    divided by the threshold (in [0, 1]), as SuperGlue / LightGlue compute it: the
    curve runs through (0, 0) and (e_k, k / P) for the P errors sorted, linearly between.

    Args:
        errors: (P,) errors in degrees, ``inf`` for a pair that was not estimated (it
            counts in P, never recalled).
        thresholds: positive, in degrees.

    Returns:
        one AUC per threshold (NaN when ``errors`` is empty).
    """
    e = np.sort(np.asarray(errors, dtype=np.float64).ravel())
    if np.isnan(e).any():
        raise ValueError("pose_auc: errors contain NaN (give inf for a failed pair)")
    if len(e) == 0:
        return [float("nan")] * len(thresholds)
    recall = np.concatenate([[0.0], np.arange(1, len(e) + 1) / len(e)])
    e = np.concatenate([[0.0], e])
    out = []
    for thr in thresholds:
        if thr <= 0:
            raise ValueError(f"pose_auc: thresholds must be positive, got {thr}")
        k = int(np.searchsorted(e, thr))  # e[:k] < thr, k >= 1
        x = np.concatenate([e[:k], [thr]])
        r = np.concatenate([recall[:k], [recall[k - 1]]])
        out.append(float(np.sum(np.diff(x) * 0.5 * (r[1:] + r[:-1])) / thr))
    return out


def relative_pose_errors(
    R_est: np.ndarray, c_est: np.ndarray, R_ref: np.ndarray, c_ref: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Errors of the relative poses of all camera pairs, no alignment (invariant to any
    similarity applied to either set of cameras).

    For the pair (i, j), i < j: the rotation error is the angle of
    ``(R_ref_j R_ref_i^T)^T R_est_j R_est_i^T``; the translation-direction error is the
    angle between ``R_j (c_i - c_j)`` (the translation of cam_j_from_cam_i) of the
    estimate and of the reference. A pair whose reference centres coincide has no
    direction: NaN; whose estimated centres coincide (and reference ones do not): 90 deg.

    Args:
        R_est, R_ref: world-to-camera rotations (N, 3, 3); c_est, c_ref: centres (N, 3).

    Returns:
        (rotation_deg (N, N), translation_deg (N, N)): only the upper triangle (i < j)
        is filled, the rest is NaN.
    """
    R_est, R_ref = np.asarray(R_est, np.float64), np.asarray(R_ref, np.float64)
    c_est, c_ref = np.asarray(c_est, np.float64), np.asarray(c_ref, np.float64)
    n = len(R_est)
    rot = pairwise_rotation_deg(np.einsum("nba,nbc->nac", R_ref, R_est)) if n else np.zeros(
        (0, 0))

    def directions(R: np.ndarray, c: np.ndarray) -> np.ndarray:  # (N, N, 3): R_j (c_i - c_j)
        return np.einsum("jab,ijb->ija", R, c[:, None, :] - c[None, :, :])

    d_est, d_ref = directions(R_est, c_est), directions(R_ref, c_ref)
    cross = np.linalg.norm(np.cross(d_est, d_ref), axis=2)
    trans = np.degrees(np.arctan2(cross, (d_est * d_ref).sum(axis=2)))
    n_est, n_ref = np.linalg.norm(d_est, axis=2), np.linalg.norm(d_ref, axis=2)
    scale_ref = max(float(np.abs(c_ref).max()) if n else 0.0, 1.0)
    scale_est = max(float(np.abs(c_est).max()) if n else 0.0, 1.0)
    trans[n_est <= 1e-12 * scale_est] = 90.0
    trans[n_ref <= 1e-12 * scale_ref] = np.nan
    upper = np.triu(np.ones((n, n), dtype=bool), 1)
    rot = np.where(upper, rot, np.nan)
    trans = np.where(upper, trans, np.nan)
    return rot, trans
