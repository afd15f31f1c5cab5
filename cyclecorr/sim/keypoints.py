"""Keypoints defined on object meshes, their projection into images and a depth-test visibility flag.

Each object gets ``num`` keypoints on its surface, fixed by the object's name (same points in every
scene and run). Half are *boundary* keypoints: surface points far out in the object's normalised
bounding box (corners, rims, tips), which lie on or near the silhouette from most viewpoints. The
other half are *interior* keypoints: surface points near the middle of the faces of that box, which
project inside the object's outline from most viewpoints. Within each group the points are spread
by farthest-point sampling. Per image, the true distance of each keypoint to the silhouette is also
reported (``boundary_distance``), so an evaluation can stratify by what the image actually shows.

Visibility codes follow COCO: 2 visible, 1 inside the image but occluded (or self-occluded, i.e.
on the far side), 0 outside the image (or behind the camera).
"""

from __future__ import annotations

import numpy as np

from cyclecorr.geometry.homography import inside_image_np

VISIBLE, OCCLUDED, OUTSIDE = 2, 1, 0


def sample_surface(verts: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points ``(n, 3)`` drawn uniformly by area on the triangle mesh ``verts (V, 3)``, ``faces (F, 3)``."""
    tri = verts[faces]  # F, 3, 3
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if not np.isfinite(area).all() or area.sum() <= 0:
        raise ValueError("mesh has no surface area to sample keypoints on")
    idx = rng.choice(len(faces), size=n, p=area / area.sum())
    u, v = rng.uniform(size=(2, n))
    flip = u + v > 1  # fold the unit square onto the triangle
    u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
    t = tri[idx]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def farthest_points(points: np.ndarray, k: int, start: int) -> np.ndarray:
    """Indices of ``k`` points of ``(N, 3)`` picked by farthest-point sampling from ``start``."""
    k = min(k, len(points))
    chosen = [start]
    dist = np.linalg.norm(points - points[start], axis=1)
    for _ in range(k - 1):  # k is ~5: one vectorised distance update per pick
        nxt = int(dist.argmax())
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(points - points[nxt], axis=1))
    return np.asarray(chosen)


def mesh_keypoints(
    verts: np.ndarray, faces: np.ndarray, num: int = 10, seed: int = 0, samples: int = 4000
) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints on a mesh: ``points (num, 3)`` in the mesh frame and ``boundary (num,)`` bool.

    The first ``ceil(num / 2)`` are boundary keypoints, the rest interior (see module docstring).
    Deterministic for a given mesh, ``num`` and ``seed``.
    """
    if num < 2:
        raise ValueError(f"need at least 2 keypoints per object (one boundary, one interior), got {num}")
    rng = np.random.default_rng(seed)
    pts = sample_surface(verts, faces, samples, rng)
    lo, hi = verts.min(0), verts.max(0)
    centre, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, 1e-9)
    r = np.linalg.norm((pts - centre) / half, axis=1)  # 1 at face centres of the box, sqrt(3) at corners
    n_b = (num + 1) // 2
    outer = np.nonzero(r >= np.quantile(r, 0.85))[0]
    inner = np.nonzero(r <= np.quantile(r, 0.25))[0]
    b = outer[farthest_points(pts[outer], n_b, int(r[outer].argmax()))]
    i = inner[farthest_points(pts[inner], num - n_b, int(r[inner].argmin()))]
    points = np.concatenate([pts[b], pts[i]])
    boundary = np.arange(len(points)) < len(b)
    return points, boundary


def keypoint_names(num: int) -> list[str]:
    """COCO keypoint names: ``boundary_0..``, then ``interior_0..``."""
    n_b = (num + 1) // 2
    return [f"boundary_{k}" for k in range(n_b)] + [f"interior_{k}" for k in range(num - n_b)]


def visibility(
    uv: np.ndarray,
    z: np.ndarray,
    depth: np.ndarray,
    instance: np.ndarray,
    instance_id: int,
    abs_tol: float = 0.004,
    rel_tol: float = 0.01,
) -> np.ndarray:
    """Depth-test visibility of projected keypoints.

    Args:
        uv: ``(N, 2)`` pixel positions (pixel-centre convention); z: ``(N,)`` depth along the axis.
        depth: ``(H, W)`` rendered z-depth in metres; instance: ``(H, W)`` instance ids.
        instance_id: id of the object the keypoints belong to.
    Returns:
        ``(N,)`` int: 2 visible (the nearest pixel shows this object at the keypoint's depth,
        within ``abs_tol + rel_tol * z`` metres), 1 in the image but hidden, 0 outside the image.
    """
    H, W = depth.shape
    inside = (z > 0) & inside_image_np(uv, (H, W))
    col = np.clip(np.rint(uv[:, 0]), 0, W - 1).astype(int)
    row = np.clip(np.rint(uv[:, 1]), 0, H - 1).astype(int)
    same = (instance[row, col] == instance_id) & (np.abs(depth[row, col] - z) <= abs_tol + rel_tol * z)
    return np.where(inside, np.where(same, VISIBLE, OCCLUDED), OUTSIDE).astype(np.int64)


def boundary_distance(uv: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Distance in pixels from each keypoint ``(N, 2)`` to the silhouette of ``mask (H, W)`` bool
    (at the nearest pixel; NaN outside the image). 0 means on the outermost ring of mask pixels."""
    import cv2

    H, W = mask.shape
    m = np.pad(mask.astype(np.uint8), 1)  # a mask touching the border still has a boundary there
    inside = cv2.distanceTransform(m, cv2.DIST_L2, 5)[1:-1, 1:-1]
    outside = cv2.distanceTransform(1 - m, cv2.DIST_L2, 5)[1:-1, 1:-1]
    dist = np.where(mask, inside - 1.0, outside)  # pixels of the mask's outer ring get 0
    col, row = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
    ok = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    out = np.full(len(uv), np.nan)
    out[ok] = dist[row[ok], col[ok]]
    return out
