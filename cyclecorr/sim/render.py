"""Cameras and rendering with pybullet's TinyRenderer (CPU, offline): RGB, metric depth, instance ids.

Camera conventions used everywhere in ``cyclecorr.sim``:

* A camera pose ``T_wc`` is a 4x4 camera-to-world matrix in metres, OpenCV camera axes
  (x right, y down, z forward), as in 7-Scenes ``frame-NNNNNN.pose.txt``.
* Intrinsics ``K`` (3x3) follow the project's pixel-centre convention: the camera point
  ``(X, Y, Z)`` lands at pixel ``(x, y) = (fx X/Z + cx, fy Y/Z + cy)`` where ``(0, 0)`` is the
  centre of the top-left pixel, so the image centre is ``((W-1)/2, (H-1)/2)``.

pybullet wants an OpenGL view matrix (x right, y up, z backward) and projection matrix, both flat
in column-major order. TinyRenderer samples pixel column ``i`` at window coordinate ``i`` (not
``i + 0.5``) and row ``r`` (counted from the top) at ``H - 1 - r`` from the bottom; the projection
below folds these offsets in, so that pixel ``(i, r)`` of every output shows the scene point that
``K`` maps to ``(i, r)``. ``tests/sim/test_sim_render.py`` checks this on a rendered marker.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# OpenCV camera axes -> OpenGL camera axes (flip y and z)
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass
class Camera:
    """A pinhole camera: intrinsics ``K`` (3, 3), pose ``T_wc`` (4, 4, OpenCV axes), image size."""

    K: np.ndarray
    T_wc: np.ndarray
    width: int
    height: int
    near: float = 0.02
    far: float = 6.0


@dataclass
class Light:
    """TinyRenderer's single directional light and its shading coefficients."""

    direction: tuple[float, float, float] = (0.3, 0.2, 1.0)  # towards the light, world frame
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.45
    diffuse: float = 0.45
    specular: float = 0.1
    shadow: bool = False


def import_pybullet():
    """``import pybullet`` with a clear message when the optional dependency is missing."""
    try:
        import pybullet
    except ImportError as err:
        raise ImportError("cyclecorr.sim needs pybullet: pip install pybullet") from err
    return pybullet


def intrinsics(width: int, height: int, hfov_deg: float = 60.0) -> np.ndarray:
    """``K`` (3, 3) for a centred principal point and the given horizontal field of view."""
    f = (width / 2.0) / np.tan(np.deg2rad(hfov_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
    """Camera-to-world ``T_wc`` (4, 4), OpenCV axes, for a camera at ``eye`` looking at ``target``
    with image "up" towards ``up`` (default world +z)."""
    up = np.array([0.0, 0.0, 1.0]) if up is None else up
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    if abs(np.dot(z, up)) > 0.999:  # looking straight along ``up``: pick another reference
        up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(z, up)  # x right (y down = -up when level)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def view_matrix(T_wc: np.ndarray) -> list[float]:
    """pybullet view matrix (16 floats, column-major) for an OpenCV camera-to-world pose."""
    V = _CV_TO_GL @ np.linalg.inv(T_wc)
    return V.T.reshape(-1).tolist()


def projection_matrix(K: np.ndarray, width: int, height: int, near: float, far: float) -> list[float]:
    """pybullet projection matrix (16 floats, column-major) for ``K`` in the pixel-centre convention.

    Derivation: with TinyRenderer sampling column ``i`` at NDC ``2 i / W - 1`` and top row ``r``
    at NDC ``1 - 2 (r + 1) / H``, requiring ``x = fx X/Z + cx`` and ``y = fy Y/Z + cy`` gives the
    entries below (OpenGL camera: ``x_gl = X, y_gl = -Y, z_gl = -Z``, ``w_clip = Z``).
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * fx / width
    P[0, 2] = 1.0 - 2.0 * cx / width
    P[1, 1] = 2.0 * fy / height
    P[1, 2] = 2.0 * (cy + 1.0) / height - 1.0
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2.0 * far * near / (far - near)
    P[3, 2] = -1.0
    return P.T.reshape(-1).tolist()


def intrinsics_from_projection(projection: list[float] | np.ndarray, width: int, height: int) -> np.ndarray:
    """``K`` (3, 3) in the pixel-centre convention of a pybullet projection matrix (16 floats,
    column-major, e.g. from ``p.computeProjectionMatrixFOV``), for TinyRenderer images of the
    given size. The inverse of :func:`projection_matrix`. Note that a symmetric frustum gives
    ``cx = W / 2`` and ``cy = H / 2 - 1`` with TinyRenderer, not the image centre."""
    P = np.asarray(projection, dtype=np.float64).reshape(4, 4).T
    fx, fy = P[0, 0] * width / 2.0, P[1, 1] * height / 2.0
    cx = (1.0 - P[0, 2]) * width / 2.0
    cy = (P[1, 2] + 1.0) * height / 2.0 - 1.0
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def gl_depth_to_metric(buffer: np.ndarray, near: float, far: float) -> np.ndarray:
    """OpenGL depth buffer values in ``[0, 1]`` -> z-depth in metres along the optical axis."""
    return far * near / (far - (far - near) * buffer)


def render(client: int, camera: Camera, light: Light | None = None) -> dict[str, np.ndarray]:
    """Render one view with TinyRenderer.

    Returns ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float32 z-depth in metres (0 where nothing
    was hit, i.e. at the far plane) and ``seg`` (H, W) int32 pybullet body ids (-1: background).
    """
    p = import_pybullet()
    light = light or Light()
    W, H = camera.width, camera.height
    _, _, rgba, depth_buf, seg = p.getCameraImage(
        W,
        H,
        viewMatrix=view_matrix(camera.T_wc),
        projectionMatrix=projection_matrix(camera.K, W, H, camera.near, camera.far),
        lightDirection=list(light.direction),
        lightColor=list(light.color),
        lightAmbientCoeff=light.ambient,
        lightDiffuseCoeff=light.diffuse,
        lightSpecularCoeff=light.specular,
        shadow=int(light.shadow),
        renderer=p.ER_TINY_RENDERER,
        physicsClientId=client,
    )
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(H, W, 4)[..., :3].copy()
    buf = np.asarray(depth_buf, dtype=np.float64).reshape(H, W)
    depth = gl_depth_to_metric(buf, camera.near, camera.far).astype(np.float32)
    depth[buf >= 1.0 - 1e-7] = 0.0
    seg = np.asarray(seg, dtype=np.int32).reshape(H, W)
    return {"rgb": rgb, "depth": depth, "seg": seg}


def project(points_w: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """World points ``(N, 3)`` -> pixels ``(N, 2)`` (pixel-centre convention) and z-depth ``(N,)``."""
    pts = np.asarray(points_w, dtype=np.float64)
    T_cw = np.linalg.inv(camera.T_wc)
    pc = pts @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = pc[:, 2]
    safe = np.where(np.abs(z) < 1e-9, 1e-9, z)
    uv = (pc @ camera.K.T)[:, :2] / safe[:, None]
    return uv, z


def backproject(depth: np.ndarray, camera: Camera) -> np.ndarray:
    """Depth image (H, W) in metres -> world points (H, W, 3) (invalid where depth is 0)."""
    H, W = depth.shape
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    pix = np.stack([x, y, np.ones_like(x)], -1) @ np.linalg.inv(camera.K).T
    pc = pix * depth[..., None]
    return pc @ camera.T_wc[:3, :3].T + camera.T_wc[:3, 3]
