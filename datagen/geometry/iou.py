"""Overlap measures: 2D IoU / GIoU of XYXY boxes and exact 3D IoU of oriented cuboids.

2D boxes are XYXY in pixels, treated as continuous rectangles (area = (x2 - x1) * (y2 - y1), no
"+1"). 3D boxes follow boxes.py: center (..., 3) m, dims (W, H, L) (..., 3) m, R (..., 3, 3)
with the box's local axes as columns, any rotation (not only yaw).

The 3D intersection is exact: the intersection of two cuboids is a convex polytope whose surface
is made of A's faces clipped to B and B's faces clipped to A (Sutherland–Hodgman, one half-space
at a time, vectorised over all face polygons of all pairs). Its volume follows from the divergence
theorem, V = 1/3 * sum_f (n_f . p_f) * area_f, with n_f the outward normal of face f and p_f any
point on it. Faces that lie in the same plane are resolved by a tolerance tie-break so a shared
face is counted exactly once and faces that only touch count for nothing.
"""

from __future__ import annotations

import numpy as np

from datagen.geometry.boxes import box_corners, local_extents

__all__ = [
    "box_volume",
    "giou_2d",
    "intersection_area_2d",
    "intersection_volume_3d",
    "iou_2d",
    "iou_2d_matrix",
    "iou_3d",
    "iou_3d_matrix",
]

# Faces in the order of the half-spaces built by _box_planes: -x, -y, -z, +x, +y, +z over local
# axes. Each quad's corners (Omni3D order) run around the face, which Sutherland–Hodgman needs.
_FACES = np.array([[0, 3, 7, 4], [0, 1, 5, 4], [0, 1, 2, 3], [1, 2, 6, 5], [3, 2, 6, 7], [4, 5, 6, 7]])
# Relative tolerance (times the pair's size) for deciding that a point lies on a plane.
_REL_EPS = 1e-10
# Pairs per vectorised batch: bounds the working set (12 polygons x <= 10 vertices per pair).
_CHUNK = 4096


# ----------------------------------------------------------------------------------------- 2D


def _area_2d(b: np.ndarray) -> np.ndarray:
    # np.maximum, not np.clip: the same values at a fraction of the call overhead (the optimisers
    # call these on a few boxes at a time, thousands of times per object).
    return np.maximum(b[..., 2] - b[..., 0], 0.0) * np.maximum(b[..., 3] - b[..., 1], 0.0)


def intersection_area_2d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Area of the overlap of XYXY boxes. a (..., 4), b (..., 4) px, broadcasting -> (...) px^2."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    wh = np.maximum(np.minimum(a[..., 2:], b[..., 2:]) - np.maximum(a[..., :2], b[..., :2]), 0.0)
    return wh[..., 0] * wh[..., 1]


def iou_2d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of XYXY boxes. a (..., 4), b (..., 4) px, broadcasting -> (...). 0 where the union is 0."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    inter = intersection_area_2d(a, b)
    union = _area_2d(a) + _area_2d(b) - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(union > 0, inter / union, 0.0)


def giou_2d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Generalised IoU (Rezatofighi et al. 2019) of XYXY boxes, in [-1, 1].

    a (..., 4), b (..., 4) px, broadcasting -> (...). 0 where the enclosing box has no area.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    inter = intersection_area_2d(a, b)
    union = _area_2d(a) + _area_2d(b) - inter
    hull_wh = np.maximum(np.maximum(a[..., 2:], b[..., 2:]) - np.minimum(a[..., :2], b[..., :2]), 0.0)
    hull = hull_wh[..., 0] * hull_wh[..., 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = np.where(union > 0, inter / union, 0.0)
        return np.where(hull > 0, iou - (hull - union) / hull, 0.0)


def iou_2d_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """All-pairs IoU of XYXY boxes: a (N, 4), b (M, 4) px -> (N, M)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    return iou_2d(a[:, None, :], b[None, :, :])


# ----------------------------------------------------------------------------------------- 3D


def box_volume(dims: np.ndarray) -> np.ndarray:
    """Volume of boxes: dims (..., 3) = (W, H, L) m -> (...) m^3."""
    return np.prod(np.asarray(dims, dtype=np.float64), axis=-1)


def _box_planes(center: np.ndarray, dims: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Half-spaces of boxes: (P, 3), (P, 3), (P, 3, 3) -> normals (P, 6, 3), offsets (P, 6).

    A point x is inside when normals . x <= offsets; normals are outward, ordered -x,-y,-z,+x,+y,+z
    over the local axes (matching _FACES).
    """
    half = 0.5 * local_extents(dims)  # (P, 3) along local x, y, z
    axes = np.swapaxes(R, -1, -2)  # rows are the local axes in the camera frame
    normals = np.concatenate([-axes, axes], axis=1)
    offsets = np.einsum("pkj,pj->pk", normals, center) + np.concatenate([half, half], axis=1)
    return normals, offsets


def _clip_polygons(
    verts: np.ndarray, count: np.ndarray, normals: np.ndarray, offsets: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Sutherland–Hodgman: clip Q convex polygons by K half-spaces each, in turn.

    verts (Q, V, 3): the first count (Q,) rows are the vertices in cyclic order and every later
    row repeats vertex 0 (so slot i + 1 is always the successor of slot i), V > count.
    normals (Q, K, 3), offsets (Q, K) (inside: n . x <= offset). Returns the clipped (verts,
    count) in the same layout; polygons left with fewer than 3 vertices get count 0.
    """
    for k in range(normals.shape[1]):
        V = verts.shape[1]
        d = np.einsum("qvj,qj->qv", verts, normals[:, k]) - offsets[:, k, None]
        valid = np.arange(V) < count[:, None]
        out_any = np.any((d > 0) & valid, axis=1)
        in_any = np.any((d <= 0) & valid, axis=1)
        count = np.where(in_any, count, 0)
        # Only polygons that the plane actually cuts need work; the rest are kept or dropped whole.
        sel = np.flatnonzero(out_any & in_any)
        if sel.size == 0:
            continue
        cnt = count[sel]
        w = int(cnt.max())
        vs, ds = verts[sel, : w + 1], d[sel, : w + 1]
        cur, nxt, dc, dn = vs[:, :w], vs[:, 1:], ds[:, :w], ds[:, 1:]
        ok = np.arange(w) < cnt[:, None]
        inside = dc <= 0
        keep = inside & ok
        cross = (inside != (dn <= 0)) & ok
        n_emit = keep.astype(np.int64) + cross
        pos = np.cumsum(n_emit, axis=1) - n_emit
        new_cnt = n_emit.sum(axis=1)
        width = max(V, int(new_cnt.max()) + 1)
        out = np.empty((sel.size, width, 3))
        flat = out.reshape(-1, 3)
        base = (np.arange(sel.size) * width)[:, None]
        flat[(base + pos)[keep]] = cur[keep]
        a, b = dc[cross], dn[cross]
        t = a / (a - b)  # a and b have opposite signs (or one is 0), so no 0/0
        vc = cur[cross]
        flat[(base + pos + keep)[cross]] = vc + t[:, None] * (nxt[cross] - vc)
        out = np.where(np.arange(width)[None, :, None] < new_cnt[:, None, None], out, out[:, :1])
        if width > V:  # only for numerically non-convex input: more cuts than a convex polygon has
            verts = np.concatenate([verts, np.repeat(verts[:, :1], width - V, axis=1)], axis=1)
        verts[sel] = out
        count[sel] = np.where(new_cnt >= 3, new_cnt, 0)
    return verts, count


def _polygon_areas(verts: np.ndarray, count: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Areas (Q,) of planar polygons with unit normals (Q, 3), verts in the layout of _clip_polygons."""
    # Slots past count repeat the fan's apex, so their fan triangles have zero area.
    e = verts[:, 1:] - verts[:, :1]
    vec_area = 0.5 * np.cross(e[:, :-1], e[:, 1:]).sum(axis=1)
    return np.where(count >= 3, np.abs(np.einsum("qj,qj->q", vec_area, normals)), 0.0)


def _orthonormalize(R: np.ndarray) -> np.ndarray:
    """A proper rotation (P, 3, 3) close to R, by Gram–Schmidt on its columns.

    Rotations that went through float32 are off by ~1e-7; the clipping needs the faces to lie on
    the planes to far better than that, and a flipped third column is the same cuboid anyway.
    """
    x = R[..., :, 0] / np.linalg.norm(R[..., :, 0], axis=-1, keepdims=True)
    y = R[..., :, 1] - np.sum(R[..., :, 1] * x, -1, keepdims=True) * x
    y = y / np.linalg.norm(y, axis=-1, keepdims=True)
    return np.stack([x, y, np.cross(x, y)], -1)


def _intersection_volume_chunk(
    ca: np.ndarray, da: np.ndarray, Ra: np.ndarray, cb: np.ndarray, db: np.ndarray, Rb: np.ndarray
) -> np.ndarray:
    """Exact intersection volumes of P aligned pairs (all inputs batched (P, ...)) -> (P,) m^3."""
    P = ca.shape[0]
    Ra, Rb = _orthonormalize(Ra), _orthonormalize(Rb)
    # Work relative to A's centre: smaller coordinates, smaller rounding in the plane tests.
    cb = cb - ca
    ca = np.zeros_like(ca)
    na, oa = _box_planes(ca, da, Ra)
    nb, ob = _box_planes(cb, db, Rb)
    size = np.linalg.norm(da, axis=-1) + np.linalg.norm(db, axis=-1) + np.linalg.norm(cb, axis=-1)
    eps = _REL_EPS * size  # (P,)

    # Tie-break for coplanar faces: A's face is kept on B's plane when the two face the same way
    # (tolerance +eps) and B's face is then dropped (-eps), so a shared face counts once; faces
    # facing opposite ways (boxes touching) are dropped on both sides. For non-parallel planes the
    # shift only moves the cut by eps.
    same = np.einsum("pfj,pkj->pfk", na, nb) > 0.5  # (P, 6 A-faces, 6 B-planes)
    tol_a = np.where(same, eps[:, None, None], -eps[:, None, None])
    tol_b = np.broadcast_to(-eps[:, None, None], (P, 6, 6))
    off_a = ob[:, None, :] + tol_a  # A's faces clipped by B's planes
    off_b = oa[:, None, :] + tol_b  # B's faces clipped by A's planes

    corners_a = box_corners(ca, da, Ra)[:, _FACES]  # (P, 6, 4, 3)
    corners_b = box_corners(cb, db, Rb)[:, _FACES]
    verts = np.concatenate([corners_a, corners_b], axis=1).reshape(P * 12, 4, 3)
    planes_n = np.concatenate(
        [np.broadcast_to(nb[:, None], (P, 6, 6, 3)), np.broadcast_to(na[:, None], (P, 6, 6, 3))], axis=1
    ).reshape(P * 12, 6, 3)
    planes_o = np.concatenate([off_a, off_b], axis=1).reshape(P * 12, 6)
    face_n = np.concatenate([na, nb], axis=1).reshape(P * 12, 3)
    face_h = np.concatenate([oa, ob], axis=1).reshape(P * 12)  # n_f . p_f, origin at A's centre

    # Room for the 4 + 6 vertices a quad can reach after 6 cuts, padded with vertex 0.
    verts = np.concatenate([verts, np.repeat(verts[:, :1], 7, axis=1)], axis=1)
    count = np.full(P * 12, 4)
    verts, count = _clip_polygons(verts, count, planes_n, planes_o)
    areas = _polygon_areas(verts, count, face_n)
    vol = (face_h * areas).reshape(P, 12).sum(axis=1) / 3.0
    return np.clip(vol, 0.0, np.minimum(box_volume(da), box_volume(db)))


def _flatten_pairs(*arrays: np.ndarray) -> tuple[tuple[np.ndarray, ...], tuple[int, ...]]:
    ca, da, Ra, cb, db, Rb = (np.asarray(x, dtype=np.float64) for x in arrays)
    lead = np.broadcast_shapes(
        ca.shape[:-1], da.shape[:-1], Ra.shape[:-2], cb.shape[:-1], db.shape[:-1], Rb.shape[:-2]
    )
    out = []
    for x, tail in ((ca, 1), (da, 1), (Ra, 2), (cb, 1), (db, 1), (Rb, 2)):
        shape = lead + x.shape[x.ndim - tail :]
        out.append(np.broadcast_to(x, shape).reshape((-1,) + x.shape[x.ndim - tail :]))
    return tuple(out), lead


def intersection_volume_3d(
    center_a: np.ndarray,
    dims_a: np.ndarray,
    R_a: np.ndarray,
    center_b: np.ndarray,
    dims_b: np.ndarray,
    R_b: np.ndarray,
) -> np.ndarray:
    """Exact intersection volume of aligned pairs of oriented cuboids.

    center_* (..., 3) m, dims_* (..., 3) = (W, H, L) m, R_* (..., 3, 3), leading dims broadcast
    -> (...) m^3. Boxes that only touch (shared face, edge or corner) give 0.
    """
    (ca, da, Ra, cb, db, Rb), lead = _flatten_pairs(center_a, dims_a, R_a, center_b, dims_b, R_b)
    vol = np.zeros(ca.shape[0])
    # Bounding spheres: most pairs in a matching problem are far apart and need no clipping.
    reach = 0.5 * (np.linalg.norm(da, axis=-1) + np.linalg.norm(db, axis=-1))
    cand = np.flatnonzero(
        (np.linalg.norm(cb - ca, axis=-1) < reach) & (box_volume(da) > 0) & (box_volume(db) > 0)
    )
    for s in range(0, cand.size, _CHUNK):
        i = cand[s : s + _CHUNK]
        vol[i] = _intersection_volume_chunk(ca[i], da[i], Ra[i], cb[i], db[i], Rb[i])
    return vol.reshape(lead)


def iou_3d(
    center_a: np.ndarray,
    dims_a: np.ndarray,
    R_a: np.ndarray,
    center_b: np.ndarray,
    dims_b: np.ndarray,
    R_b: np.ndarray,
) -> np.ndarray:
    """Exact 3D IoU of aligned pairs of oriented cuboids (any rotation).

    center_* (N, 3) m, dims_* (N, 3) = (W, H, L) m, R_* (N, 3, 3) in one common frame (leading
    dims broadcast generally) -> (N,) in [0, 1]. 0 where the union has no volume.
    """
    inter = intersection_volume_3d(center_a, dims_a, R_a, center_b, dims_b, R_b)
    union = box_volume(dims_a) + box_volume(dims_b) - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.clip(np.where(union > 0, inter / union, 0.0), 0.0, 1.0)


def iou_3d_matrix(
    center_a: np.ndarray,
    dims_a: np.ndarray,
    R_a: np.ndarray,
    center_b: np.ndarray,
    dims_b: np.ndarray,
    R_b: np.ndarray,
) -> np.ndarray:
    """All-pairs exact 3D IoU: boxes a (N, 3), (N, 3), (N, 3, 3) and b (M, ...) -> (N, M).

    Only pairs whose bounding spheres overlap are clipped, so sparse scenes cost little more than
    the N x M distance matrix.
    """
    ca = np.asarray(center_a, dtype=np.float64).reshape(-1, 3)
    da = np.asarray(dims_a, dtype=np.float64).reshape(-1, 3)
    Ra = np.asarray(R_a, dtype=np.float64).reshape(-1, 3, 3)
    cb = np.asarray(center_b, dtype=np.float64).reshape(-1, 3)
    db = np.asarray(dims_b, dtype=np.float64).reshape(-1, 3)
    Rb = np.asarray(R_b, dtype=np.float64).reshape(-1, 3, 3)
    out = np.zeros((ca.shape[0], cb.shape[0]))
    if out.size == 0:
        return out
    ra = 0.5 * np.linalg.norm(da, axis=-1)
    rb = 0.5 * np.linalg.norm(db, axis=-1)
    # Row blocks keep the N x M x 3 difference array small for large N x M.
    step = max(1, (1 << 20) // cb.shape[0])
    for s in range(0, ca.shape[0], step):
        dist = np.linalg.norm(ca[s : s + step, None, :] - cb[None, :, :], axis=-1)
        i, j = np.nonzero(dist < ra[s : s + step, None] + rb[None, :])
        if i.size:
            i = i + s
            out[i, j] = iou_3d(ca[i], da[i], Ra[i], cb[j], db[j], Rb[j])
    return out
