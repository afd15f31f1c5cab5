"""Random tabletop scenes in a pybullet client: table, walls, textured objects, distractors, light.

A :class:`TabletopSim` owns one ``p.DIRECT`` client. ``new_scene(rng)`` builds a scene (table and
wall textures, a subset of the objects at random resting poses, distractors, a light);
``rearrange(rng)`` moves the objects of the current scene to new poses without rebuilding;
``random_camera(rng)`` samples a view of the table. Everything random is drawn from the
``numpy.random.Generator`` the caller passes, so a seed fixes the whole output.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cyclecorr.conf import merge_conf
from cyclecorr.data.sim_layout import FIRST_DISTRACTOR_ID
from cyclecorr.sim.assets import (
    ObjectAsset,
    distractor_meshes,
    load_obj,
    procedural_texture,
    texture_images,
)
from cyclecorr.sim.render import Camera, Light, import_pybullet, intrinsics, look_at, render

default_conf = {
    "width": 320,
    "height": 240,
    "hfov": 60.0,  # horizontal field of view, degrees
    "num_objects": (3, 6),  # objects per scene (inclusive range)
    "num_distractors": (0, 3),
    "place_radius": 0.2,  # objects are placed within this radius (m) of the table centre
    # or, when set, in this rectangle [half_x, half_y] (m) around the table centre: each object's
    # centre lies inside it shrunk by half the object's radius (most of every object inside it)
    "place_box": None,
    # every object of the scene on the table in every arrangement (placement retried up to
    # arrange_tries times; an error when they do not fit): the paper's recording, all objects shuffled
    "all_objects": False,
    "arrange_tries": 50,
    "min_gap": 0.005,  # free space between the bounding circles of two objects (m)
    "camera_distance": (0.4, 0.8),  # m from the look-at target
    "camera_elevation": (25.0, 75.0),  # degrees above the table plane
    "target_jitter": 0.05,  # m, look-at point jitter around the table centre
    "random_light": True,
    "shadow_prob": 0.2,
    "procedural_texture_prob": 0.5,  # else a texture image from the installed packages
    "walls": True,
    "object_scale": 1.0,  # global scale of all objects (the top-down regime uses < 1)
    "hide_z": -20.0,  # where unused objects are parked (below the floor, out of every view)
}

TABLE_HALF = 0.5  # table is 1 m x 1 m, its top at z = 0


@dataclass
class Instance:
    """A placed object: its asset, pybullet body id, instance id (1..n) and world pose."""

    asset: ObjectAsset
    body: int
    instance_id: int
    position: np.ndarray  # (3,)
    quaternion: np.ndarray  # (4,) x, y, z, w
    visible: bool = True  # False when parked out of view (subset of objects this frame)

    @property
    def T_wo(self) -> np.ndarray:
        """Object-to-world 4x4 (the mesh frame; mesh scale is applied inside that frame)."""
        T = np.eye(4)
        T[:3, :3] = quat_to_matrix(self.quaternion)
        T[:3, 3] = self.position
        return T


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a unit quaternion ``(x, y, z, w)``."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of quaternions ``(x, y, z, w)`` (apply b, then a)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def yaw_quat(angle: float) -> np.ndarray:
    return np.array([0.0, 0.0, np.sin(angle / 2), np.cos(angle / 2)])


class TabletopSim:
    """Builds and renders random tabletop scenes of the given objects (one pybullet client)."""

    def __init__(self, assets: list[ObjectAsset], conf: dict | None = None):
        if not assets:
            raise ValueError("the simulator needs at least one object asset")
        self.p = p = import_pybullet()
        self.conf = merge_conf(default_conf, conf or {})
        self.assets = list(assets)
        self.client = p.connect(p.DIRECT)
        self._tmp = tempfile.TemporaryDirectory(prefix="cyclecorr-sim-")
        self._ntex = 0
        self._mesh_cache: dict[Path, np.ndarray] = {}
        self._small_cache: dict[Path, Path] = {}
        self._images = texture_images()
        self._distractors = distractor_meshes()
        self.instances: list[Instance] = []
        self.distractor_bodies: list[int] = []
        self.background_bodies: list[int] = []
        self.light = Light()
        self.K = intrinsics(self.conf["width"], self.conf["height"], self.conf["hfov"])

    # -- lifetime ---------------------------------------------------------------------------
    def close(self) -> None:
        if self.client is not None:
            self.p.disconnect(physicsClientId=self.client)
            self.client = None
        self._tmp.cleanup()

    def __enter__(self) -> TabletopSim:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- building blocks --------------------------------------------------------------------
    def _vertices(self, asset: ObjectAsset) -> np.ndarray:
        """Scaled mesh vertices (V, 3) in the object frame (cached)."""
        if asset.mesh not in self._mesh_cache:
            self._mesh_cache[asset.mesh] = load_obj(asset.mesh)[0]
        return self._mesh_cache[asset.mesh] * np.asarray(asset.scale) * self.conf["object_scale"]

    def _texture(self, rng: np.random.Generator) -> int:
        """A random table/wall texture id: procedural, or an image from the packages."""
        p = self.p
        if self._images and rng.uniform() > self.conf["procedural_texture_prob"]:
            path = self._small(self._images[rng.integers(len(self._images))])
        else:
            from PIL import Image

            path = Path(self._tmp.name) / f"tex{self._ntex}.png"
            self._ntex += 1
            Image.fromarray(procedural_texture(rng, 512)).save(path, compress_level=1)
        return p.loadTexture(str(path), physicsClientId=self.client)

    def _small(self, path: Path, max_side: int = 512) -> Path:
        """A copy of a texture image at most ``max_side`` pixels wide (loads much faster)."""
        if path not in self._small_cache:
            from PIL import Image

            img = Image.open(path).convert("RGB")
            img.thumbnail((max_side, max_side))
            out = Path(self._tmp.name) / f"img{len(self._small_cache)}.png"
            img.save(out, compress_level=1)
            self._small_cache[path] = out
        return self._small_cache[path]

    def _box(self, half, pos, tex: int | None, rgba=(1, 1, 1, 1)) -> int:
        p = self.p
        vs = p.createVisualShape(p.GEOM_BOX, halfExtents=list(half), rgbaColor=list(rgba), physicsClientId=self.client)
        body = p.createMultiBody(0, -1, vs, basePosition=list(pos), physicsClientId=self.client)
        if tex is not None:
            p.changeVisualShape(body, -1, textureUniqueId=tex, physicsClientId=self.client)
        return body

    def _add_object(self, asset: ObjectAsset, instance_id: int) -> Instance:
        p = self.p
        scale = (np.asarray(asset.scale) * self.conf["object_scale"]).tolist()
        vs = p.createVisualShape(p.GEOM_MESH, fileName=str(asset.mesh), meshScale=scale, physicsClientId=self.client)
        if vs < 0:
            raise ValueError(f"{asset.mesh}: pybullet could not load this mesh")
        pos = np.array([0.0, 0.0, self.conf["hide_z"]])
        body = p.createMultiBody(0, -1, vs, basePosition=pos.tolist(), physicsClientId=self.client)
        if asset.texture is not None:
            tex = p.loadTexture(str(self._small(asset.texture)), physicsClientId=self.client)
            p.changeVisualShape(body, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1], physicsClientId=self.client)
        return Instance(asset, body, instance_id, pos, np.array([0.0, 0.0, 0.0, 1.0]), visible=False)

    def _add_distractor(self, rng: np.random.Generator) -> int:
        p = self.p
        rgba = [*rng.uniform(0.1, 1.0, 3).tolist(), 1.0]
        if self._distractors and rng.uniform() < 0.6:
            mesh = self._distractors[rng.integers(len(self._distractors))]
            s = float(rng.uniform(0.008, 0.014)) * self.conf["object_scale"]
            vs = p.createVisualShape(
                p.GEOM_MESH, fileName=str(mesh), meshScale=[s, s, s], rgbaColor=rgba, physicsClientId=self.client
            )
            verts = load_obj(mesh)[0] * s
        else:  # a textured box or cylinder
            half = rng.uniform(0.015, 0.05, 3) * self.conf["object_scale"]
            if rng.uniform() < 0.5:
                vs = p.createVisualShape(
                    p.GEOM_BOX, halfExtents=half.tolist(), rgbaColor=rgba, physicsClientId=self.client
                )
                verts = np.array(np.meshgrid(*[[-h, h] for h in half])).reshape(3, -1).T
            else:
                r, h = float(half[0]), float(2 * half[2])
                vs = p.createVisualShape(
                    p.GEOM_CYLINDER, radius=r, length=h, rgbaColor=rgba, physicsClientId=self.client
                )
                verts = np.array([[x, y, z] for x in (-r, r) for y in (-r, r) for z in (-h / 2, h / 2)])
        body = p.createMultiBody(0, -1, vs, basePosition=[0, 0, self.conf["hide_z"]], physicsClientId=self.client)
        self._distractor_verts[body] = verts
        return body

    # -- scenes -----------------------------------------------------------------------------
    def new_scene(self, rng: np.random.Generator, objects: list[int] | None = None) -> None:
        """Build a new scene: textures, light, the objects (all assets, or the given indices) and
        distractors, then place a random subset (see :meth:`rearrange`)."""
        p, c = self.p, self.conf
        p.resetSimulation(physicsClientId=self.client)
        self._distractor_verts: dict[int, np.ndarray] = {}
        self.background_bodies = [self._box((TABLE_HALF, TABLE_HALF, 0.02), (0, 0, -0.02), self._texture(rng))]
        if c["walls"]:
            floor_z, dist, height = -0.75, 1.6, 1.6
            self.background_bodies.append(
                self._box((dist + 0.05, dist + 0.05, 0.01), (0, 0, floor_z - 0.01), self._texture(rng))
            )
            wall_tex = self._texture(rng)
            for k in range(4):
                ang = k * np.pi / 2
                pos = (dist * np.cos(ang), dist * np.sin(ang), floor_z + height)
                half = (0.01, dist, height) if k % 2 == 0 else (dist, 0.01, height)
                self.background_bodies.append(self._box(half, pos, wall_tex))
        indices = range(len(self.assets)) if objects is None else objects
        self.instances = [self._add_object(self.assets[i], k + 1) for k, i in enumerate(indices)]
        lo, hi = c["num_distractors"]
        self.distractor_bodies = [self._add_distractor(rng) for _ in range(int(rng.integers(lo, hi + 1)))]
        self.light = self.random_light(rng) if c["random_light"] else Light()
        self.rearrange(rng)

    def random_light(self, rng: np.random.Generator) -> Light:
        elev, azim = np.deg2rad(rng.uniform(30, 90)), rng.uniform(0, 2 * np.pi)
        direction = (np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev))
        return Light(
            direction=tuple(float(d) for d in direction),
            color=tuple(float(x) for x in 1.0 - rng.uniform(0.0, 0.25, 3)),
            ambient=float(rng.uniform(0.35, 0.7)),
            diffuse=float(rng.uniform(0.35, 0.75)),
            specular=float(rng.uniform(0.0, 0.3)),
            shadow=bool(rng.uniform() < self.conf["shadow_prob"]),
        )

    def rearrange(self, rng: np.random.Generator, num_objects: tuple[int, int] | None = None) -> None:
        """New random resting poses for a random subset of the scene's objects and distractors;
        the others are parked out of view. Objects do not intersect (bounding circles, unless
        ``min_gap`` < 0). With ``all_objects`` every object is placed (the arrangement is redrawn
        until all fit)."""
        p, c = self.p, self.conf
        lo, hi = (len(self.instances),) * 2 if c["all_objects"] else (num_objects or c["num_objects"])
        n = int(rng.integers(min(lo, len(self.instances)), min(hi, len(self.instances)) + 1))
        chosen = set(rng.choice(len(self.instances), size=n, replace=False).tolist())
        hidden = np.array([0.0, 0.0, c["hide_z"]])
        for _ in range(c["arrange_tries"] if c["all_objects"] else 1):
            placed: list[tuple[np.ndarray, float]] = []  # (centre xy, radius)
            poses = [
                self._place(rng, self._vertices(inst.asset), inst.asset.rest_poses, placed) if k in chosen else None
                for k, inst in enumerate(self.instances)
            ]
            if not c["all_objects"] or all(pose is not None for pose in poses):
                break
        else:
            raise ValueError(
                f"{len(self.instances)} objects do not fit in the placement area in {c['arrange_tries']} tries: "
                "use fewer or smaller objects (object_scale) or a larger place_box / place_radius"
            )
        for inst, pose in zip(self.instances, poses, strict=True):
            inst.visible = pose is not None
            inst.position, inst.quaternion = pose if pose is not None else (hidden.copy(), np.array([0.0, 0, 0, 1]))
            p.resetBasePositionAndOrientation(
                inst.body, inst.position.tolist(), inst.quaternion.tolist(), physicsClientId=self.client
            )
        for body in self.distractor_bodies:
            pose = self._place(rng, self._distractor_verts[body], ((0.0, 0.0, 0.0, 1.0),), placed)
            pos, q = pose if pose is not None else (hidden, np.array([0.0, 0, 0, 1]))
            p.resetBasePositionAndOrientation(body, pos.tolist(), q.tolist(), physicsClientId=self.client)

    def _place(self, rng, verts, rest_poses, placed, tries: int = 60):
        """A resting pose (position, quaternion) on the table not overlapping ``placed`` (or None)."""
        q = quat_mul(yaw_quat(rng.uniform(0, 2 * np.pi)), np.asarray(rest_poses[rng.integers(len(rest_poses))]))
        v = verts @ quat_to_matrix(q).T
        lo, hi = v.min(0), v.max(0)
        centre = (lo[:2] + hi[:2]) / 2
        radius = float(np.linalg.norm(v[:, :2] - centre, axis=1).max())
        box = self.conf["place_box"]
        if box is not None and not np.isfinite(radius):
            return None  # a broken mesh (one of pybullet_data's random meshes has NaN vertices)
        for _ in range(tries):
            if box is None:
                r = self.conf["place_radius"] * np.sqrt(rng.uniform())
                a = rng.uniform(0, 2 * np.pi)
                xy = np.array([r * np.cos(a), r * np.sin(a)])
            else:
                half = np.maximum(np.asarray(box, dtype=np.float64) - radius / 2, 0.0)
                xy = rng.uniform(-half, half)
            if all(np.linalg.norm(xy - c) >= radius + rc + self.conf["min_gap"] for c, rc in placed):
                placed.append((xy, radius))
                return np.array([xy[0] - centre[0], xy[1] - centre[1], -lo[2] + 1e-4]), q
        return None

    # -- cameras and rendering --------------------------------------------------------------
    def random_camera(self, rng: np.random.Generator) -> Camera:
        """A camera on a sphere around a jittered point of the table, looking at it."""
        c = self.conf
        d = rng.uniform(*c["camera_distance"])
        elev = np.deg2rad(rng.uniform(*c["camera_elevation"]))
        azim = rng.uniform(0, 2 * np.pi)
        target = np.array([*rng.uniform(-1, 1, 2) * c["target_jitter"], 0.0])
        eye = target + d * np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
        return self.camera(look_at(eye, target))

    def camera(self, T_wc: np.ndarray) -> Camera:
        return Camera(self.K.copy(), np.asarray(T_wc, dtype=np.float64), self.conf["width"], self.conf["height"])

    def render(self, camera: Camera) -> dict[str, np.ndarray]:
        """RGB, depth and ``instance`` (H, W) int32: 0 background, ``instance_id`` of each object,
        1000 + k for distractor k; also ``seg`` (raw pybullet body ids)."""
        out = render(self.client, camera, self.light)
        seg = out["seg"]
        bodies = [i.body for i in self.instances] + self.distractor_bodies
        lut = np.zeros(max([int(seg.max()), *bodies]) + 2, dtype=np.int32)  # body id + 1 -> instance id
        for inst in self.instances:
            lut[inst.body + 1] = inst.instance_id
        for k, body in enumerate(self.distractor_bodies):
            lut[body + 1] = FIRST_DISTRACTOR_ID + k
        out["instance"] = lut[seg + 1]
        return out

    def object_poses(self) -> list[dict]:
        """JSON-ready description of the placed objects (instance id, name, mesh, scale, pose)."""
        return [
            {
                "instance_id": inst.instance_id,
                "name": inst.asset.name,
                "mesh": str(inst.asset.mesh),
                "mesh_scale": [float(s) * self.conf["object_scale"] for s in inst.asset.scale],
                "T_world_object": inst.T_wo.tolist(),
            }
            for inst in self.instances
            if inst.visible
        ]
