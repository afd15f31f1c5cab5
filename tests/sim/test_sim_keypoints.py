"""Mesh keypoints, projection with visibility, occlusion, and depth reprojection between views."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pybullet")

from cyclecorr.sim.assets import builtin_assets, load_obj  # noqa: E402
from cyclecorr.sim.keypoints import OCCLUDED, OUTSIDE, VISIBLE, boundary_distance, mesh_keypoints, visibility  # noqa: E402
from cyclecorr.sim.render import backproject, project  # noqa: E402
from cyclecorr.sim.scene import TabletopSim, quat_to_matrix  # noqa: E402
from cyclecorr.sim.writers.benchmark import KeypointBank, annotate_view  # noqa: E402

H, W = 96, 128
CONF = {"height": H, "width": W, "num_objects": (4, 4), "num_distractors": (0, 0), "camera_distance": (0.4, 0.5)}


def _cube(half: float = 0.05):
    v = np.array([[x, y, z] for x in (-half, half) for y in (-half, half) for z in (-half, half)])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    return v, f


@pytest.fixture(scope="module")
def sim():
    with TabletopSim(builtin_assets(), CONF) as s:
        yield s


def test_mesh_keypoints_deterministic_on_surface_and_split():
    v, f = _cube(0.05)
    a, ba = mesh_keypoints(v, f, 10, seed=3)
    b, bb = mesh_keypoints(v, f, 10, seed=3)
    c, _ = mesh_keypoints(v, f, 10, seed=4)
    assert a.shape == (10, 3) and ba.sum() == 5
    assert np.array_equal(a, b) and np.array_equal(ba, bb)
    assert not np.allclose(a, c)
    # on the cube's surface: one coordinate at +-half
    assert np.allclose(np.abs(a).max(1), 0.05, atol=1e-12)
    # boundary points are near corners/edges, interior ones near face centres
    r = np.linalg.norm(a / 0.05, axis=1)
    assert r[ba].min() > r[~ba].max()
    # spread out: no two keypoints closer than 1 cm on a 10 cm cube
    d = np.linalg.norm(a[:, None] - a[None], axis=-1) + np.eye(10)
    assert d.min() > 0.01


def test_keypoints_of_real_assets_are_distinct_per_object():
    bank = KeypointBank(10)
    pts = {a.name: bank(a)[0] for a in builtin_assets()[:4]}
    names = list(pts)
    assert not np.allclose(pts[names[0]][:3], pts[names[1]][:3])
    for a in builtin_assets()[:4]:
        v, _ = load_obj(a.mesh)
        v = v * np.asarray(a.scale)
        assert (pts[a.name] >= v.min(0) - 1e-9).all() and (pts[a.name] <= v.max(0) + 1e-9).all()


def test_visible_keypoints_land_on_their_mask_and_surface(sim):
    rng = np.random.default_rng(1)
    bank = KeypointBank(10)
    n_visible = n_hidden = 0
    for scene in range(4):
        if scene % 2 == 0:
            sim.new_scene(rng)
        cam = sim.random_camera(rng)
        frame = sim.render(cam)
        world = backproject(frame["depth"].astype(np.float64), cam)
        for ann in annotate_view(sim, cam, frame, bank):
            kps = ann["keypoints"]
            vis = kps[:, 2] == VISIBLE
            n_visible += vis.sum()
            n_hidden += (kps[:, 2] == OCCLUDED).sum()
            col = np.floor(kps[vis, 0] + 0.5).astype(int)
            row = np.floor(kps[vis, 1] + 0.5).astype(int)
            assert (frame["instance"][row, col] == ann["instance_id"]).all()
            # the rendered surface at that pixel is the keypoint itself (within a pixel footprint)
            inst = next(i for i in sim.instances if i.instance_id == ann["instance_id"])
            local, _ = bank(inst.asset)
            kp_world = local[vis] @ quat_to_matrix(inst.quaternion).T + inst.position
            footprint = 1.5 * ann["depth"][vis] / cam.K[0, 0] + 0.004
            assert (np.linalg.norm(world[row, col] - kp_world, axis=1) < footprint).all()
            assert (ann["boundary_distance"][vis] >= 0).all()
    assert n_visible > 10 and n_hidden > 5  # both cases actually occur


def test_occluder_flags_keypoints(sim):
    """A wall between camera and object: none of the object's keypoints stays visible."""
    rng = np.random.default_rng(5)
    bank = KeypointBank(10)
    sim.new_scene(rng)
    inst = next(i for i in sim.instances if i.visible)
    centre = inst.position + np.array([0, 0, 0.03])
    from cyclecorr.sim.render import look_at

    cam = sim.camera(look_at(centre + np.array([0.0, -0.35, 0.25]), centre))
    local, _ = bank(inst.asset)
    world = local @ quat_to_matrix(inst.quaternion).T + inst.position

    def flags():
        frame = sim.render(cam)
        uv, z = project(world, cam)
        return visibility(uv, z, frame["depth"], frame["instance"], inst.instance_id)

    before = flags()
    assert (before == VISIBLE).sum() >= 2
    p = sim.p
    mid = (centre + cam.T_wc[:3, 3]) / 2
    vs = p.createVisualShape(
        p.GEOM_BOX, halfExtents=[0.15, 0.15, 0.002], rgbaColor=[0, 0, 1, 1], physicsClientId=sim.client
    )
    from scipy.spatial.transform import Rotation

    quat = Rotation.from_matrix(cam.T_wc[:3, :3]).as_quat().tolist()  # facing the camera
    body = p.createMultiBody(0, -1, vs, basePosition=mid.tolist(), baseOrientation=quat, physicsClientId=sim.client)
    try:
        after = flags()
    finally:
        p.removeBody(body, physicsClientId=sim.client)
    assert (after == VISIBLE).sum() == 0
    assert ((after == OCCLUDED) == (before != OUTSIDE)).all()  # all in-image points now occluded


def test_depth_reprojection_agrees_with_poses_subpixel(sim):
    """Pixels of view A, lifted with A's depth, moved with the known object motion and camera
    poses into view B, land where B's own depth says that surface point is (round trip A->B->A
    error well below a pixel), for the moving objects and the static table alike."""
    rng = np.random.default_rng(2)
    sim.new_scene(rng)
    cam_a = sim.random_camera(rng)
    fa = sim.render(cam_a)
    poses_a = {i.instance_id: i.T_wo for i in sim.instances if i.visible}
    sim.rearrange(rng)  # objects move between the two views
    poses_b = {i.instance_id: i.T_wo for i in sim.instances if i.visible}
    cam_b = sim.random_camera(rng)
    fb = sim.render(cam_b)
    moved = [k for k in poses_a if k in poses_b]
    assert moved

    def motion(ids: np.ndarray, inverse: bool = False) -> np.ndarray:
        """Per-pixel 4x4 world motion: object pose change for object pixels, identity for the table."""
        M = np.broadcast_to(np.eye(4), (*ids.shape, 4, 4)).copy()
        for k in moved:
            T = poses_b[k] @ np.linalg.inv(poses_a[k])
            M[ids == k] = np.linalg.inv(T) if inverse else T
        return M

    ys, xs = np.mgrid[0:H, 0:W]
    ids_a = fa["instance"]
    keep = (
        (fa["depth"] > 0) & ((ids_a == 0) | np.isin(ids_a, moved)) & (ys > 1) & (ys < H - 2) & (xs > 1) & (xs < W - 2)
    )
    Xa = backproject(fa["depth"].astype(np.float64), cam_a)[keep]
    Ma = motion(ids_a[keep])
    Xb = np.einsum("nij,nj->ni", Ma[:, :3, :3], Xa) + Ma[:, :3, 3]
    uv_b, z_b = project(Xb, cam_b)
    col, row = np.floor(uv_b[:, 0] + 0.5).astype(int), np.floor(uv_b[:, 1] + 0.5).astype(int)
    inside = (col >= 1) & (col < W - 1) & (row >= 1) & (row < H - 1)
    col, row = col.clip(0, W - 1), row.clip(0, H - 1)
    # visible in B (depth test) and on a smooth patch of the same surface (3x3 neighbourhood)
    ok = inside & (np.abs(fb["depth"][row, col] - z_b) < 0.004 + 0.01 * z_b) & (fb["instance"][row, col] == ids_a[keep])
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            r2, c2 = (row + dy).clip(0, H - 1), (col + dx).clip(0, W - 1)
            ok &= (fb["instance"][r2, c2] == ids_a[keep]) & (np.abs(fb["depth"][r2, c2] - fb["depth"][row, col]) < 0.01)
    assert ok.sum() > 200, ok.sum()
    # B's depth, interpolated bilinearly at the predicted point, back to 3D and back into A
    u, v = uv_b[ok, 0], uv_b[ok, 1]
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    du, dv = u - u0, v - v0
    db = fb["depth"].astype(np.float64)
    d = (
        db[v0, u0] * (1 - du) * (1 - dv)
        + db[v0, u0 + 1] * du * (1 - dv)
        + db[v0 + 1, u0] * (1 - du) * dv
        + db[v0 + 1, u0 + 1] * du * dv
    )
    rays = np.stack([u, v, np.ones_like(u)], 1) @ np.linalg.inv(cam_b.K).T
    Xb_meas = (rays * d[:, None]) @ cam_b.T_wc[:3, :3].T + cam_b.T_wc[:3, 3]
    Mi = motion(ids_a[keep][ok], inverse=True)
    Xa_back = np.einsum("nij,nj->ni", Mi[:, :3, :3], Xb_meas) + Mi[:, :3, 3]
    uv_a, _ = project(Xa_back, cam_a)
    start = np.stack([xs[keep][ok], ys[keep][ok]], 1)
    err = np.linalg.norm(uv_a - start, axis=1)
    # measured here: median 0.001 px; the naive half-pixel convention (pixel centres at +0.5 in
    # the projection matrix) gives 0.13 px median and 0.45 mm, and fails both checks
    assert np.median(err) < 0.03, np.median(err)
    assert np.quantile(err, 0.9) < 0.1, np.quantile(err, 0.9)
    # 3D agreement of the two depth maps at corresponding points
    assert np.median(np.linalg.norm(Xb_meas - Xb[ok], axis=1)) < 1e-4


def test_reprojection_module_agrees(sim):
    """cyclecorr.geometry.reproject (static scene) gives the same points as our projection."""
    torch = pytest.importorskip("torch")
    reproject = pytest.importorskip("cyclecorr.geometry.reproject")
    rng = np.random.default_rng(4)
    sim.new_scene(rng)
    cam_a, cam_b = sim.random_camera(rng), sim.random_camera(rng)
    fa = sim.render(cam_a)
    pts = np.stack(np.meshgrid(np.arange(4, W, 8), np.arange(4, H, 8)), -1).reshape(-1, 2).astype(np.float64)
    Xa = backproject(fa["depth"].astype(np.float64), cam_a)[pts[:, 1].astype(int), pts[:, 0].astype(int)]
    expected, _ = project(Xa, cam_b)
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float64)[None]  # noqa: E731
    got, valid = reproject.reproject_points(
        t(pts), t(fa["depth"]), t(cam_a.K), t(cam_a.T_wc), t(cam_b.K), t(cam_b.T_wc)
    )
    valid = valid[0].numpy()
    assert valid.sum() > len(pts) // 4
    assert np.abs(got[0].numpy()[valid] - expected[valid]).max() < 1e-6


def test_boundary_distance():
    mask = np.zeros((20, 20), bool)
    mask[5:15, 5:15] = True
    d = boundary_distance(np.array([[5.0, 10.0], [10.0, 10.0], [2.0, 10.0], [30.0, 1.0]]), mask)
    assert d[0] == pytest.approx(0.0)
    assert d[1] > 3.5
    assert d[2] == pytest.approx(3.0, abs=0.1)
    assert np.isnan(d[3])
