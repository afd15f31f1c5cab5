"""Rendering conventions: intrinsics in the pixel-centre convention, metric depth, camera axes."""

from __future__ import annotations

import numpy as np
import pytest

p = pytest.importorskip("pybullet")

from cyclecorr.sim.render import (  # noqa: E402
    Camera,
    backproject,
    gl_depth_to_metric,
    intrinsics,
    intrinsics_from_projection,
    look_at,
    project,
    projection_matrix,
    render,
)  # noqa: E402
from cyclecorr.sim.scene import quat_to_matrix  # noqa: E402

H, W = 96, 128


def matrix_to_quat(R: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat().tolist()  # x, y, z, w


@pytest.fixture()
def client():
    c = p.connect(p.DIRECT)
    yield c
    p.disconnect(c)


def _box(client, half, pos, quat=(0, 0, 0, 1), rgba=(1, 0, 0, 1)) -> int:
    vs = p.createVisualShape(p.GEOM_BOX, halfExtents=list(half), rgbaColor=list(rgba), physicsClientId=client)
    return p.createMultiBody(0, -1, vs, basePosition=list(pos), baseOrientation=list(quat), physicsClientId=client)


def test_marker_lands_on_projected_pixel(client):
    """A small square facing the camera: its mask centroid is where K projects its centre.

    The camera is tilted and its principal point off-centre, so a wrong axis flip, transposed
    matrix or half-pixel offset would all show (a half-pixel error is 0.5 here; we allow 0.1
    on the mean over 20 markers).
    """
    K = intrinsics(W, H, 60.0)
    K[0, 2] += 3.3
    K[1, 2] -= 2.1
    T_wc = look_at(np.array([0.3, -0.4, 0.5]), np.array([0.0, 0.05, 0.0]))
    cam = Camera(K, T_wc, W, H)
    R = T_wc[:3, :3]
    rng = np.random.default_rng(0)
    marker = _box(client, (0.031, 0.043, 0.0005), (0, 0, 0), matrix_to_quat(R))
    errors = []
    for _ in range(20):
        # a point in front of the camera, at a random pixel and depth
        uv = rng.uniform([20, 20], [W - 21, H - 21])
        z = rng.uniform(0.5, 0.8)
        X = T_wc[:3, :3] @ (np.linalg.inv(K) @ np.r_[uv, 1.0] * z) + T_wc[:3, 3]
        p.resetBasePositionAndOrientation(marker, X.tolist(), matrix_to_quat(R), physicsClientId=client)
        out = render(client, cam)
        rows, cols = np.nonzero(out["seg"] == marker)
        assert len(rows) > 10
        projected, depth = project(X[None], cam)
        errors.append([cols.mean() - projected[0, 0], rows.mean() - projected[0, 1]])
        # the marker's front face is 0.5 mm closer than its centre
        assert np.median(out["depth"][rows, cols]) == pytest.approx(depth[0] - 0.0005, abs=1e-3)
    errors = np.asarray(errors)
    assert np.abs(errors.mean(0)).max() < 0.1, errors.mean(0)
    assert np.abs(errors).max() < 0.55, errors  # edge rounding: up to 0.5 per marker


def test_camera_axes_and_pose(client):
    """OpenCV axes: the look-at target projects to the principal point, +x right, +y down."""
    K = intrinsics(W, H)
    T_wc = look_at(np.array([0.0, -0.6, 0.4]), np.zeros(3))
    cam = Camera(K, T_wc, W, H)
    assert np.allclose(T_wc[:3, :3] @ T_wc[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(T_wc[:3, :3]) == pytest.approx(1.0)
    uv, z = project(np.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [0.0, 0.0, 0.05]]), cam)
    assert uv[0] == pytest.approx(K[:2, 2])
    assert uv[1, 0] > uv[0, 0] + 5  # world +x is to the right for this camera
    assert uv[2, 1] < uv[0, 1] - 5  # world up (+z) is up in the image (smaller y)
    assert z[0] == pytest.approx(np.sqrt(0.6**2 + 0.4**2))


def test_metric_depth_on_tilted_plane(client):
    """Back-projected depth of a tilted plane lies on that plane (sub-millimetre)."""
    normal = np.array([0.2, -0.3, 1.0])
    normal /= np.linalg.norm(normal)
    R = np.linalg.svd(np.eye(3) - np.outer(normal, normal))[0]
    R = np.stack([R[:, 0], np.cross(normal, R[:, 0]), normal], 1)  # z axis = plane normal
    centre = np.array([0.02, 0.01, 0.0])
    _box(client, (0.5, 0.5, 0.001), centre - 0.001 * normal, matrix_to_quat(R), rgba=(0.5, 0.5, 0.5, 1))
    cam = Camera(intrinsics(W, H), look_at(np.array([0.1, -0.3, 0.5]), centre), W, H)
    out = render(client, cam)
    assert (out["depth"] > 0).all()
    pts = backproject(out["depth"].astype(np.float64), cam)
    residual = (pts - centre) @ normal
    assert np.abs(residual).max() < 1e-3, np.abs(residual).max()


def test_gl_depth_conversion():
    near, far = 0.05, 5.0
    z = np.array([0.05, 0.3, 1.0, 4.9])
    buffer = (far + near - 2 * far * near / z) / (far - near) * 0.5 + 0.5  # OpenGL depth of z
    assert gl_depth_to_metric(buffer, near, far) == pytest.approx(z, rel=1e-9)


def test_quaternion_matrix_matches_pybullet():
    q = np.array([0.1, -0.4, 0.3, 0.8])
    q /= np.linalg.norm(q)
    R_pb = np.array(p.getMatrixFromQuaternion(q.tolist())).reshape(3, 3)
    assert quat_to_matrix(q) == pytest.approx(R_pb, abs=1e-9)


def test_intrinsics_from_projection():
    K = intrinsics(W, H, 50.0)
    K[0, 2] += 2.5
    assert intrinsics_from_projection(projection_matrix(K, W, H, 0.02, 6.0), W, H) == pytest.approx(K)
    # pybullet's own symmetric frustum: fy from the vertical fov, principal point (W/2, H/2 - 1)
    P = p.computeProjectionMatrixFOV(fov=45.0, aspect=W / H, nearVal=0.02, farVal=6.0)
    K2 = intrinsics_from_projection(P, W, H)
    assert K2[1, 1] == pytest.approx(H / 2 / np.tan(np.deg2rad(22.5)))
    assert K2[0, 0] == pytest.approx(K2[1, 1])
    assert K2[:2, 2] == pytest.approx([W / 2, H / 2 - 1])
