"""Rotation and log-scale averaging on the pair graph of the canonical-frame stage:
each view's canonical angle and scale from the pair similarities
(:func:`average_similarities`), keeping the identity wherever the pairs do not need a turn."""

from __future__ import annotations

import math

import numpy as np

from sadnet_sfm.sroi.canonical_types import (
    Canonical,
    CanonicalConfig,
    PairSimilarity,
    wrap_deg,
)


def _union_find(n: int):
    """(parent list, find) of a disjoint-set forest over n nodes (path halving)."""
    parent = list(range(n))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    return parent, find


def _components(n: int, edges: list[PairSimilarity]) -> np.ndarray:
    """Connected-component label (the smallest member) of each of n nodes."""
    parent, find = _union_find(n)

    for e in edges:
        ri, rj = find(e.i), find(e.j)
        if ri != rj:
            parent[max(ri, rj)] = min(ri, rj)
    return np.array([find(a) for a in range(n)])


def _tree_angles(n: int, edges: list[PairSimilarity]) -> np.ndarray:
    """Angles propagated along the maximum spanning forest by inliers (Kruskal)."""
    parent, find = _union_find(n)

    adj: list[list[tuple[int, float]]] = [[] for _ in range(n)]
    for e in sorted(edges, key=lambda e: -e.num_inliers):
        ri, rj = find(e.i), find(e.j)
        if ri != rj:
            parent[ri] = rj
            adj[e.i].append((e.j, -e.angle_deg))  # phi_j = phi_i - theta_ij
            adj[e.j].append((e.i, e.angle_deg))  # phi_i = phi_j + theta_ij
    phi = np.zeros(n)
    seen = np.zeros(n, bool)
    for root in range(n):
        if seen[root]:
            continue
        seen[root] = True
        stack = [root]
        while stack:
            a = stack.pop()
            for b, d in adj[a]:
                if not seen[b]:
                    seen[b] = True
                    phi[b] = phi[a] + d
                    stack.append(b)
    return phi


def _greedy_angles(n: int, nbrs: list, comp: np.ndarray, window_deg: float = 15.0
                   ) -> np.ndarray:
    """Angles grown like an incremental reconstruction: from the node with the most pair
    weight, repeatedly place the node whose pairs to the placed ones agree the most (the
    largest inlier weight within ``window_deg`` of a common prediction phi_b + theta), at
    the weighted circular mean of the agreeing predictions. One wrong pair cannot place a
    node on its own."""
    phi = np.zeros(n)
    placed = np.zeros(n, bool)
    total = np.array([sum(e[3] for e in nbrs[a]) for a in range(n)])
    for root in np.unique(comp):
        members = np.flatnonzero(comp == root)
        start = int(members[np.argmax(total[members])])
        placed[start] = True
        while True:
            best = None
            for a in members[~placed[members]]:
                preds = [(phi[b] + th, w) for b, th, _, w in nbrs[a] if placed[b]]
                if not preds:
                    continue
                p = np.array([x for x, _ in preds])
                w = np.array([x for _, x in preds])
                close = np.abs(wrap_deg(p[:, None] - p[None, :])) < window_deg  # (k, k)
                support = close @ w
                k = int(np.argmax(support))
                if best is None or support[k] > best[0]:
                    sel = close[k]
                    rad = np.radians(wrap_deg(p[sel] - p[k]))
                    mean = p[k] + math.degrees(math.atan2((w[sel] * np.sin(rad)).sum(),
                                                          (w[sel] * np.cos(rad)).sum()))
                    best = (support[k], int(a), mean)
            if best is None:
                break
            phi[best[1]] = best[2]
            placed[best[1]] = True
    return phi


def _spectral_angles(n: int, edges: list[PairSimilarity], comp: np.ndarray) -> np.ndarray:
    """Leading eigenvector of the normalised Hermitian matrix w_ij exp(i theta_ij) of each
    connected component (spectral synchronisation)."""
    phi = np.zeros(n)
    for root in np.unique(comp):
        idx = np.flatnonzero(comp == root)
        if len(idx) < 2:
            continue
        pos = {int(a): k for k, a in enumerate(idx)}
        H = np.zeros((len(idx), len(idx)), np.complex128)
        for e in edges:
            if e.i in pos:
                z = e.num_inliers * np.exp(1j * math.radians(e.angle_deg))
                H[pos[e.i], pos[e.j]] += z
                H[pos[e.j], pos[e.i]] += np.conj(z)
        d = np.abs(H).sum(1)
        _, vecs = np.linalg.eigh(H / np.sqrt(np.outer(d, d)))
        phi[idx] = np.degrees(np.angle(vecs[:, -1]))
    return phi


def average_similarities(n: int, edges: list[PairSimilarity],
                         conf: CanonicalConfig = CanonicalConfig(),
                         iterations: int = 10) -> list[Canonical]:
    """Canonical (angle, scale) of each of ``n`` images from the pair similarities.

    Warping image i by its canonical similarity A_i = sigma_i R(phi_i) brings every pair to
    A_j M_ij A_i^-1 ~ identity, i.e. phi_i = phi_j + theta_ij and log sigma_i = log sigma_j
    + log s_ij. Angles: three initialisations (greedy growth, maximum spanning tree,
    spectral synchronisation), each refined by inlier-weighted Gauss-Seidel updates that
    ignore pairs whose residual exceeds 45, 30, then 15 deg; the one most pair weight
    agrees with (residual < ``tolerance_deg``) is kept. Log scales: weighted least squares,
    refined the same way. Per connected component the gauge puts the most images within
    ``snap_deg`` of 0 and ``snap_scale`` of 1; angles within ``snap_deg`` of a multiple of
    90 deg are snapped, scales below ``snap_scale`` set to 1 (never below 1); then
    :func:`_keep_identity` decides which views stay unturned. Images without a pair keep
    the identity.

    Returns:
        n :class:`Canonical`.
    """
    comp = _components(n, edges)
    nbrs: list[list[tuple[int, float, float, float]]] = [[] for _ in range(n)]
    for e in edges:
        ls = math.log(e.scale)
        nbrs[e.i].append((e.j, e.angle_deg, ls, float(e.num_inliers)))
        nbrs[e.j].append((e.i, -e.angle_deg, -ls, float(e.num_inliers)))
    # both initialisations, each refined; keep the one more pairs agree with (the tree
    # follows the strongest pairs, the spectral one is not led astray by one wrong pair)
    best = None
    for init in (_greedy_angles(n, nbrs, comp), _tree_angles(n, edges),
                 _spectral_angles(n, edges, comp)):
        cand = _refine(init, nbrs, 1, ((45.0, True), (30.0, True), (15.0, True)), iterations)
        score = _agreeing_weight(cand, edges, conf.tolerance_deg)
        if best is None or score > best[0]:
            best = (score, cand)
    phi = best[1] if best is not None else np.zeros(n)
    logs = _refine(_least_squares_logs(n, edges, comp), nbrs, 2,
                   ((0.5, False), (0.3, False), (0.2, False)), iterations)
    snap_l = math.log(conf.snap_scale)
    for root in np.unique(comp):
        idx = np.flatnonzero(comp == root)
        phi[idx] = wrap_deg(phi[idx] + _gauge(-phi[idx], phi[idx], conf.snap_deg, True))
        logs[idx] = logs[idx] + _gauge(-logs[idx], logs[idx], snap_l, False)
    max_l = math.log(conf.max_scale)
    ang_b = np.zeros(n)
    log_b = np.zeros(n)
    for a in range(n):
        ang = float(wrap_deg(phi[a]))
        q = 90.0 * round(ang / 90.0)
        ang_b[a] = float(wrap_deg(q)) % 360.0 if abs(ang - q) < conf.snap_deg else ang
        # only ever enlarged: a view showing the object larger than its neighbours keeps
        # its detail (and its neighbours are enlarged towards it where they need it)
        la = float(np.clip(logs[a], 0.0, max_l))
        log_b[a] = 0.0 if la < snap_l else la
    ang_out = _keep_identity(ang_b, nbrs, edges, 1, conf.tolerance_deg, True,
                             conf.upright_fraction)
    log_out = _keep_identity(log_b, nbrs, edges, 2, math.log(conf.tolerance_scale), False,
                             conf.upright_fraction)
    return [Canonical(float(wrap_deg(a)) if a % 360.0 else 0.0, math.exp(la) if la else 1.0)
            for a, la in zip(ang_out, log_out, strict=True)]


def _refine(values: np.ndarray, nbrs: list, col: int, windows: tuple, iterations: int
            ) -> np.ndarray:
    """Inlier-weighted Gauss-Seidel updates of angles (circular) or log scales: each node
    moves to the weighted mean of its neighbours' predictions whose residual is inside
    the window, for each window in turn."""
    x = np.array(values, np.float64)
    arrays = [(np.array([e[0] for e in lst], int), np.array([e[col] for e in lst]),
               np.array([e[3] for e in lst])) if lst else None for lst in nbrs]
    for window, circular in windows:
        for _ in range(iterations):
            for a in range(len(x)):
                if arrays[a] is None:
                    continue
                b, rel, w = arrays[a]
                r = x[b] + rel - x[a]
                if circular:
                    r = wrap_deg(r)
                ok = np.abs(r) < window
                if not ok.any():
                    continue
                if circular:
                    rad = np.radians(r[ok])
                    x[a] += math.degrees(math.atan2((w[ok] * np.sin(rad)).sum(),
                                                    (w[ok] * np.cos(rad)).sum()))
                else:
                    x[a] += float((w[ok] * r[ok]).sum() / w[ok].sum())
    return x


def _agreeing_weight(phi: np.ndarray, edges: list[PairSimilarity], tol: float) -> float:
    """Inliers of the pairs whose residual phi_j + theta_ij - phi_i is below ``tol``."""
    return float(sum(e.num_inliers for e in edges
                     if abs(wrap_deg(phi[e.j] + e.angle_deg - phi[e.i])) < tol))


def _least_squares_logs(n: int, edges: list[PairSimilarity], comp: np.ndarray) -> np.ndarray:
    """Weighted least-squares log scales (l_i - l_j = log s_ij), 0 at each component's
    first node."""
    logs = np.zeros(n)
    if not edges:
        return logs
    rows = len(edges) + len(np.unique(comp))
    A = np.zeros((rows, n))
    y = np.zeros(rows)
    for k, e in enumerate(edges):
        w = math.sqrt(e.num_inliers)
        A[k, e.i], A[k, e.j], y[k] = w, -w, w * math.log(e.scale)
    for k, root in enumerate(np.unique(comp)):
        A[len(edges) + k, root] = 1.0
    logs[:] = np.linalg.lstsq(A, y, rcond=None)[0]
    return logs


def _keep_identity(values: np.ndarray, nbrs: list, edges: list[PairSimilarity], col: int,
                   tol: float, circular: bool, upright_fraction: float) -> np.ndarray:
    """Which views keep the identity. When the identity already satisfies all but
    ``upright_fraction`` of the pair weight, the set is upright: no view is turned (views
    from above on a hemisphere, whose apparent angles disagree, keep the features of
    ``orientation="upright"``), and only single views most of whose pairs disagree with
    the identity are rescaled (:func:`_keep_identity_images`); otherwise groups of views
    are turned / rescaled (:func:`_keep_identity_groups`)."""
    if not edges:
        return np.zeros_like(values)
    rel = np.array([e.angle_deg if col == 1 else math.log(e.scale) for e in edges])
    w = np.array([e.num_inliers for e in edges], np.float64)
    r = np.abs(wrap_deg(rel)) if circular else np.abs(rel)
    if w[r >= tol].sum() < upright_fraction * w.sum():
        if circular:  # an upright set: no view is turned (features as with "upright")
            return np.zeros_like(values)
        return _keep_identity_images(values, nbrs, col, tol, circular)
    return _keep_identity_groups(values, nbrs, col, tol, circular)


def _keep_identity_images(values: np.ndarray, nbrs: list, col: int, tol: float,
                          circular: bool, sweeps: int = 50) -> np.ndarray:
    """Per view, the identity (0) or its averaged value: the identity unless most of its
    pair weight (inliers) disagrees with it (residual >= ``tol``) and the averaged value
    agrees with more, given the neighbours' current choices (iterated conditional modes
    from all-identity)."""
    cur = np.zeros_like(values)
    for _ in range(sweeps):
        changed = False
        for a in range(len(values)):
            if values[a] == 0.0 or not nbrs[a]:
                continue
            b = np.array([e[0] for e in nbrs[a]], int)
            rel = np.array([e[col] for e in nbrs[a]])
            w = np.array([e[3] for e in nbrs[a]])

            def agree(c: float, b=b, rel=rel, w=w) -> float:
                r = cur[b] + rel - c
                r = np.abs(wrap_deg(r)) if circular else np.abs(r)
                return float(w[r < tol].sum())

            keep = agree(0.0)
            choice = values[a] if keep < 0.5 * w.sum() and agree(values[a]) > keep else 0.0
            if choice != cur[a]:
                cur[a], changed = choice, True
        if not changed:
            break
    return cur


def _keep_identity_groups(values: np.ndarray, nbrs: list, col: int, tol: float,
                          circular: bool, rounds: int = 2) -> np.ndarray:
    """The averaged values, with groups of views set back to the identity (0) where that
    does not cost the majority of their pairs to the other views.

    A group is a connected set of non-identity views (through pairs consistent at their
    averaged values). It keeps its averaged values only if that makes more than half the
    inlier weight of its pairs to views outside the group agree (residual < ``tol``) that
    the identity does not already satisfy. An upright set thus stays unwarped where
    angles drift along chains of views or a wide-baseline pair shows a large apparent
    rotation, while a group of views rotated together (even one linked to the rest by a
    single pair) is turned."""
    n = len(values)
    cur = np.array(values, np.float64)

    def residual(x: np.ndarray, a: int, b: int, rel: float) -> float:
        r = x[b] + rel - x[a]
        return float(abs(wrap_deg(r)) if circular else abs(r))

    for _ in range(rounds):
        moved = [a for a in range(n) if cur[a] != 0.0]
        group = {a: a for a in moved}

        def find(a: int, group: dict[int, int] = group) -> int:
            while group[a] != a:
                group[a] = group[group[a]]
                a = group[a]
            return a

        for a in moved:
            for b, *rest in nbrs[a]:
                if b in group and residual(cur, a, b, rest[col - 1]) < tol:
                    group[find(a)] = find(b)
        members: dict[int, list[int]] = {}
        for a in moved:
            members.setdefault(find(a), []).append(a)
        changed = False
        for g in members.values():
            inside = set(g)
            ident = cur.copy()
            ident[g] = 0.0
            gain = boundary = 0.0
            for a in g:
                for b, *rest in nbrs[a]:
                    rel, w = rest[col - 1], rest[2]
                    if b in inside:
                        if b > a:  # internal pairs, once
                            gain += w * ((residual(cur, a, b, rel) < tol)
                                         - (residual(ident, a, b, rel) < tol))
                        continue
                    boundary += w
                    gain += w * ((residual(cur, a, b, rel) < tol)
                                 - (residual(ident, a, b, rel) < tol))
            if gain <= 0.5 * boundary:
                cur[g] = 0.0
                changed = True
        if not changed:
            break
    return cur


def _gauge(candidates: np.ndarray, values: np.ndarray, tol: float, circular: bool) -> float:
    """The offset g among ``candidates`` that puts the most ``values + g`` within ``tol`` of
    0 (ties: the smallest sum of |values + g| over those)."""
    best, best_key = 0.0, None
    for g in candidates:
        r = values + g
        r = np.abs(wrap_deg(r)) if circular else np.abs(r)
        close = r < tol
        key = (int(close.sum()), -float(r[close].sum()))
        if best_key is None or key > best_key:
            best, best_key = float(g), key
    if best_key is not None:  # refine: centre the close ones on 0
        r = values + best
        r = wrap_deg(r) if circular else r
        close = np.abs(r) < tol
        best -= float(np.median(r[close]))
    return best
