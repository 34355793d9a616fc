"""Open3D's ``PointCloud.estimate_normals`` (hybrid search, covariance, ``FastEigen3x3``) compiled,
operation by operation, over the k-d tree of :mod:`.kdtree`; see docs/design/normals.md."""

from __future__ import annotations

import numpy as np

from .jit import kernel
from .kdtree import point_d2, push_children, tree_depth


@kernel
def _eigvec0(a00, a01, a02, a11, a12, a22, ev):  # noqa: ANN001, ANN202
    """Open3D's ``ComputeEigenvector0`` (EstimateNormals.cpp): the unit eigenvector of the
    symmetric (scaled) matrix for eigenvalue ``ev``, the widest cross product of two rows of
    ``A - ev I``."""
    r0x, r0y, r0z = a00 - ev, a01, a02
    r1x, r1y, r1z = a01, a11 - ev, a12
    r2x, r2y, r2z = a02, a12, a22 - ev
    c01x, c01y, c01z = r0y * r1z - r0z * r1y, r0z * r1x - r0x * r1z, r0x * r1y - r0y * r1x
    c02x, c02y, c02z = r0y * r2z - r0z * r2y, r0z * r2x - r0x * r2z, r0x * r2y - r0y * r2x
    c12x, c12y, c12z = r1y * r2z - r1z * r2y, r1z * r2x - r1x * r2z, r1x * r2y - r1y * r2x
    d0 = (c01x * c01x + c01y * c01y) + c01z * c01z  # Eigen's dot of a Vector3d, left to right
    d1 = (c02x * c02x + c02y * c02y) + c02z * c02z
    d2 = (c12x * c12x + c12y * c12y) + c12z * c12z
    dmax = d0
    imax = 0
    if d1 > dmax:
        dmax = d1
        imax = 1
    if d2 > dmax:
        imax = 2
    if imax == 0:
        s = np.sqrt(d0)
        return c01x / s, c01y / s, c01z / s
    if imax == 1:
        s = np.sqrt(d1)
        return c02x / s, c02y / s, c02z / s
    s = np.sqrt(d2)
    return c12x / s, c12y / s, c12z / s


@kernel
def _unit_pair(a, b):  # noqa: ANN001, ANN202
    """``(a, b) / |(a, b)|`` as ``ComputeEigenvector1`` normalises a row of its 2x2 matrix: divided
    by the larger magnitude first (not both zero), then scaled by ``1 / sqrt(1 + ratio^2)``."""
    if abs(a) >= abs(b):
        b /= a
        a = 1.0 / np.sqrt(1.0 + b * b)
        b *= a
    else:
        a /= b
        b = 1.0 / np.sqrt(1.0 + a * a)
        a *= b
    return a, b


@kernel
def _eigvec1(a00, a01, a02, a11, a12, a22, e0, e1, e2, ev):  # noqa: ANN001, ANN202
    """Open3D's ``ComputeEigenvector1``: the eigenvector for ``ev`` orthogonal to the unit
    eigenvector ``(e0, e1, e2)``, from the 2x2 problem in the plane orthogonal to it."""
    if abs(e0) > abs(e1):
        inv = 1.0 / np.sqrt(e0 * e0 + e2 * e2)
        ux, uy, uz = -e2 * inv, 0.0, e0 * inv
    else:
        inv = 1.0 / np.sqrt(e1 * e1 + e2 * e2)
        ux, uy, uz = 0.0, e2 * inv, -e1 * inv
    vx, vy, vz = e1 * uz - e2 * uy, e2 * ux - e0 * uz, e0 * uy - e1 * ux
    aux = a00 * ux + a01 * uy + a02 * uz
    auy = a01 * ux + a11 * uy + a12 * uz
    auz = a02 * ux + a12 * uy + a22 * uz
    avx = a00 * vx + a01 * vy + a02 * vz
    avy = a01 * vx + a11 * vy + a12 * vz
    avz = a02 * vx + a12 * vy + a22 * vz
    m00 = ux * aux + uy * auy + uz * auz - ev
    m01 = ux * avx + uy * avy + uz * avz
    m11 = vx * avx + vy * avy + vz * avz - ev
    abs00, abs01, abs11 = abs(m00), abs(m01), abs(m11)
    if abs00 >= abs11:
        if max(abs00, abs01) > 0:
            m00, m01 = _unit_pair(m00, m01)
            return m01 * ux - m00 * vx, m01 * uy - m00 * vy, m01 * uz - m00 * vz
        return ux, uy, uz
    if max(abs11, abs01) > 0:
        m11, m01 = _unit_pair(m11, m01)
        return m11 * ux - m01 * vx, m11 * uy - m01 * vy, m11 * uz - m01 * vz
    return ux, uy, uz


@kernel
def _smallest_eigvec(a00, a01, a02, a11, a12, a22, e_out, e1, e_far, out_is_ev2):  # noqa: ANN001, ANN202
    """The end of ``FastEigen3x3``: the eigenvector of the smallest of the eigenvalues ``e_out``
    (ev2 where det >= 0, else ev0: its vector by :func:`_eigvec0`), ``e1`` (ev1: :func:`_eigvec1`)
    and ``e_far`` (the cross product of the other two, in index order: evec1 x evec2 or evec0 x
    evec1, as ``out_is_ev2``)."""
    x0, x1, x2 = _eigvec0(a00, a01, a02, a11, a12, a22, e_out)
    if e_out < e_far and e_out < e1:
        return x0, x1, x2
    y0, y1, y2 = _eigvec1(a00, a01, a02, a11, a12, a22, x0, x1, x2, e1)
    if e1 < e_far and e1 < e_out:
        return y0, y1, y2
    if out_is_ev2:
        return y1 * x2 - y2 * x1, y2 * x0 - y0 * x2, y0 * x1 - y1 * x0  # evec1 x evec2
    return x1 * y2 - x2 * y1, x2 * y0 - x0 * y2, x0 * y1 - x1 * y0  # evec0 x evec1


@kernel
def fast_eigen3x3(c00, c01, c02, c11, c12, c22):  # noqa: ANN001, ANN202
    """Open3D's ``FastEigen3x3`` (EstimateNormals.cpp; Eberly's "robust eigensolver for 3x3
    symmetric matrices"): the eigenvector of the smallest eigenvalue of the covariance, (0, 0, 0)
    for a zero matrix. The same operations in the same order."""
    m = max(c00, c01, c02, c11, c12, c22)  # Eigen's maxCoeff over the 9 (symmetric) entries
    if m == 0:
        return 0.0, 0.0, 0.0
    a00, a01, a02, a11, a12, a22 = c00 / m, c01 / m, c02 / m, c11 / m, c12 / m, c22 / m
    norm = (a01 * a01 + a02 * a02) + a12 * a12
    if norm > 0:
        q = ((a00 + a11) + a22) / 3.0
        b00, b11, b22 = a00 - q, a11 - q, a22 - q
        p = np.sqrt((((b00 * b00 + b11 * b11) + b22 * b22) + norm * 2.0) / 6.0)
        k00 = b11 * b22 - a12 * a12
        k01 = a01 * b22 - a12 * a02
        k02 = a01 * a12 - b11 * a02
        det = ((b00 * k00 - a01 * k01) + a02 * k02) / ((p * p) * p)
        half_det = min(max(det * 0.5, -1.0), 1.0)
        angle = np.arccos(half_det) / 3.0
        beta2 = np.cos(angle) * 2.0
        beta0 = np.cos(angle + 2.09439510239319549) * 2.0
        beta1 = -(beta0 + beta2)
        ev0, ev1, ev2 = q + p * beta0, q + p * beta1, q + p * beta2
        if half_det >= 0:
            return _smallest_eigvec(a00, a01, a02, a11, a12, a22, ev2, ev1, ev0, True)
        return _smallest_eigvec(a00, a01, a02, a11, a12, a22, ev0, ev1, ev2, False)
    d00, d11, d22 = a00 * m, a11 * m, a22 * m  # Open3D scales back before comparing
    if d00 < d11 and d00 < d22:
        return 1.0, 0.0, 0.0
    if d11 < d00 and d11 < d22:
        return 0.0, 1.0, 0.0
    return 0.0, 0.0, 1.0



@kernel
def _hybrid_search(perm, dims, splits, ordered, leaf, qt, r2, max_nn, st_i, st_o, bd, bi, bt):  # noqa: ANN001
    """Open3D's ``SearchHybrid`` for the tree point ``ordered[qt]``: its ``max_nn`` nearest tree
    points with squared distance ``((0 + dx^2) + dy^2) + dz^2`` strictly below ``r2``, ascending,
    equal distances in index order. Fills ``bd`` (squared distances), ``bi`` (point indices) and
    ``bt`` (positions in ``ordered``); returns their count. ``st_i``, ``st_o``: the stack.

    Near child first; a node is pruned when the squared distance to its box (per-axis offsets,
    summed like the distances, so never above a point's distance) exceeds the ``max_nn``-th best
    (``r2`` until ``max_nn`` are found).
    """
    m = ordered.shape[0]
    qx, qy, qz = ordered[qt, 0], ordered[qt, 1], ordered[qt, 2]
    cnt = 0
    st_i[0, 0], st_i[0, 1], st_i[0, 2] = 0, 0, m
    st_o[0, 0], st_o[0, 1], st_o[0, 2] = 0.0, 0.0, 0.0
    sp = 1
    while sp > 0:
        sp -= 1
        worst = bd[cnt - 1] if cnt == max_nn else r2
        # A lower bound on the sum below, rounded the same way (so never above it).
        if (st_o[sp, 0] + st_o[sp, 1]) + st_o[sp, 2] > worst:
            continue
        node, lo, hi = st_i[sp, 0], st_i[sp, 1], st_i[sp, 2]
        if hi - lo <= leaf:
            for t in range(lo, hi):
                d2 = point_d2(ordered, t, qx, qy, qz)
                if not d2 < r2:
                    continue
                j = perm[t]
                if cnt == max_nn and (d2 > bd[cnt - 1] or (d2 == bd[cnt - 1] and j > bi[cnt - 1])):
                    continue
                k = cnt if cnt < max_nn else max_nn - 1  # insert, dropping the last if full
                while k > 0 and (bd[k - 1] > d2 or (bd[k - 1] == d2 and bi[k - 1] > j)):
                    bd[k] = bd[k - 1]
                    bi[k] = bi[k - 1]
                    bt[k] = bt[k - 1]
                    k -= 1
                bd[k] = d2
                bi[k] = j
                bt[k] = t
                if cnt < max_nn:
                    cnt += 1
            continue
        dim = dims[node]
        diff = (qx if dim == 0 else qy if dim == 1 else qz) - splits[node]
        mid = (lo + hi) // 2
        o0, o1, o2 = st_o[sp, 0], st_o[sp, 1], st_o[sp, 2]
        push_children(st_i, sp, node, lo, mid, hi, diff < 0.0)
        st_o[sp + 1, 0], st_o[sp + 1, 1], st_o[sp + 1, 2] = o0, o1, o2
        st_o[sp, dim] = max(st_o[sp, dim], diff * diff)
        sp += 2
    return cnt


@kernel
def _pca_normal(ordered, bt, cnt):  # noqa: ANN001
    """Open3D's normal of the ``cnt`` neighbours ``ordered[bt[:cnt]]``: the cumulants ``x, y, z,
    xx, xy, xz, yy, yz, zz`` summed in that order, each divided by the count, then
    ``E[ab] - E[a] E[b]`` (``utility::ComputeCovariance``) and :func:`fast_eigen3x3`; (0, 0, 1)
    for fewer than 3 neighbours or a zero covariance, as in ``EstimateNormals``."""
    if cnt < 3:
        return 0.0, 0.0, 1.0
    s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = s8 = 0.0
    for k in range(cnt):
        t = bt[k]
        x, y, z = ordered[t, 0], ordered[t, 1], ordered[t, 2]
        s0 += x
        s1 += y
        s2 += z
        s3 += x * x
        s4 += x * y
        s5 += x * z
        s6 += y * y
        s7 += y * z
        s8 += z * z
    c = float(cnt)
    s0, s1, s2, s3, s4, s5, s6, s7, s8 = (s0 / c, s1 / c, s2 / c, s3 / c, s4 / c, s5 / c,
                                          s6 / c, s7 / c, s8 / c)
    nx, ny, nz = fast_eigen3x3(s3 - s0 * s0, s4 - s0 * s1, s5 - s0 * s2,
                               s6 - s1 * s1, s7 - s1 * s2, s8 - s2 * s2)
    if nx == 0.0 and ny == 0.0 and nz == 0.0:
        return 0.0, 0.0, 1.0
    return nx, ny, nz


@kernel
def normals(perm, dims, splits, ordered, leaf, radius, max_nn):  # noqa: ANN001
    """``estimate_normals(KDTreeSearchParamHybrid(radius, max_nn))`` on a cloud without normals,
    over its :func:`~.kdtree.kd_build` tree ``(perm, dims, splits, ordered)``: (M, 3) float64,
    row i for point i of the cloud, not oriented (the sign ``FastEigen3x3`` leaves). Queries in
    tree order (neighbours share paths and cache lines)."""
    m = ordered.shape[0]
    out = np.empty((m, 3), np.float64)
    depth = tree_depth(m, leaf)
    st_i = np.empty((depth + 2, 3), np.int64)
    st_o = np.empty((depth + 2, 3), np.float64)  # squared offsets of q from the node's box, by axis
    bd = np.empty(max_nn + 1, np.float64)  # the best squared distances, ascending
    bi = np.empty(max_nn + 1, np.int64)  # their points (original indices, for ties)
    bt = np.empty(max_nn + 1, np.int64)  # their positions in ``ordered``
    for qt in range(m):
        cnt = _hybrid_search(perm, dims, splits, ordered, leaf, qt, radius * radius, max_nn,
                             st_i, st_o, bd, bi, bt)
        i = perm[qt]
        out[i, 0], out[i, 1], out[i, 2] = _pca_normal(ordered, bt, cnt)
    return out
