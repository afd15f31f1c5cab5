"""Grasp axis prediction: the paper's downstream task.

A reference image carries, per object, two annotated pixels that define the axis along which a
parallel gripper should close. In a new image both points are found with the descriptors (the
same matching as ``cyclecorr.api.track``); the 2D axis follows, and with a depth image and the
camera intrinsics, a 6D gripper pose in the camera frame.

Reference file (JSON)::

    {"image": "reference.png",                 # relative to the JSON file
     "objects": [{"name": "mug", "points": [[x1, y1], [x2, y2]]}, ...]}

or COCO keypoints (``cyclecorr annotate``'s file): keypoints 1-2, 3-4, ... of each category are
the axes, on the first image where both points are visible (or the one named; ``axes_from_coco``).

Gripper frame (camera coordinates, OpenCV convention: x right, y down, z forward):
``z`` is the approach direction (top-down by default: along the camera's optical axis, i.e.
the camera looks down on the table), ``y`` the closing direction (the grasp axis, made
orthogonal to ``z``), ``x = y cross z``. The position is the back-projected axis centre.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cyclecorr.api import DescriptorModel, as_image_tensor, track
from cyclecorr.data.images import read_raw

CAMERA_Z = np.array([0.0, 0.0, 1.0])  # the default approach direction: the camera's optical axis


@dataclass
class GraspAxis:
    """A 2D grasp axis in image pixels and its confidence.

    ``points`` ``(2, 2)``: the two predicted axis end points (x, y); ``center`` (x, y); ``angle``
    of the axis in degrees in ``[0, 180)`` (x right, y down, so positive angles turn clockwise on
    screen); ``length`` in pixels; ``variance`` ``(2,)`` matching variance of each end point
    (pixels^2); ``confidence`` ``1 / (1 + sqrt(max variance))`` in ``(0, 1]``.
    """

    name: str
    points: np.ndarray
    center: np.ndarray
    angle: float
    length: float
    variance: np.ndarray
    confidence: float
    pose: np.ndarray | None = None  # 4x4 gripper-to-camera transform when depth is given
    width: float | None = None  # metres between the two back-projected end points

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        for key, value in out.items():
            if isinstance(value, np.ndarray):
                out[key] = value.tolist()
        return out


def read_reference(path: str | Path, frame: str | None = None) -> tuple[Path, list[dict[str, Any]]]:
    """Read a grasp reference JSON: returns the reference image path and its objects.

    The file is the reference format above, or COCO keypoints (``cyclecorr annotate``, CVAT, Label
    Studio; :func:`axes_from_coco`)."""
    path = Path(path)
    try:
        ref = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"grasp reference {path} does not exist") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    if isinstance(ref, dict) and {"images", "annotations", "categories"} <= set(ref):
        return axes_from_coco(path, ref, frame)
    if frame is not None:
        raise ValueError(f"{path}: --reference-frame needs a COCO keypoints reference")
    if not isinstance(ref, dict) or "image" not in ref or not isinstance(ref.get("objects"), list):
        raise ValueError(f"{path}: expected {{'image': ..., 'objects': [{{'name', 'points'}}, ...]}}")
    for i, obj in enumerate(ref["objects"]):
        pts = np.asarray(obj.get("points", []), dtype=np.float64)
        if pts.shape != (2, 2):
            raise ValueError(f"{path}: object {i} ({obj.get('name', '?')}) needs exactly two points [[x1, y1], [x2, y2]]")
        obj.setdefault("name", f"object{i}")
    return (path.parent / ref["image"]), ref["objects"]


def axes_from_coco(path: Path, data: dict, frame: str | None = None) -> tuple[Path, list[dict[str, Any]]]:
    """Grasp axes from COCO keypoints: in each category the keypoints 1-2, 3-4, ... are axes (named
    after the category when there are several categories and it has exactly two keypoints, else
    ``first-second`` by keypoint names: ``--names left,right`` of annotate gives ``left-right``), taken
    where both points are visible (``v = 2``) in the reference image: ``frame`` (a ``file_name``
    or its bare name), else the first image with a visible axis. Coordinates: the COCO corner
    origin, 0.5 subtracted (or the file's ``info.pixel_origin``)."""
    from cyclecorr.eval.datasets.coco import labelled_images

    info = data.get("info") if isinstance(data.get("info"), dict) else {}
    shift = 0.0 if info.get("pixel_origin") == "center" else 0.5
    files = dict(zip([e.get("id") for e in data["images"] if isinstance(e, dict) and "file_name" in e],
                     labelled_images(path)))
    categories = {c.get("id"): c for c in data["categories"] if isinstance(c, dict)}
    by_image: dict[Any, list[dict[str, Any]]] = {}
    for ann in data["annotations"]:
        if not isinstance(ann, dict) or ann.get("image_id") not in files:
            continue
        names = categories.get(ann.get("category_id"), {}).get("keypoints") or []
        try:
            kps = np.asarray(ann.get("keypoints", []), dtype=np.float64).reshape(-1, 3)
        except ValueError:
            raise ValueError(f"{path}: annotation {ann.get('id')}: 'keypoints' is not x, y, v triples") from None
        cat = categories.get(ann.get("category_id"), {})
        for k in range(0, len(kps) - 1, 2):
            if kps[k, 2] > 1 and kps[k + 1, 2] > 1:
                label = cat.get("name") if len(kps) == 2 and cat.get("name") and len(categories) > 1 else (
                    f"{names[k]}-{names[k + 1]}" if len(names) == len(kps) else f"axis{k // 2}")
                by_image.setdefault(ann["image_id"], []).append(
                    {"name": str(label), "points": (kps[k : k + 2, :2] - shift).tolist()})
    chosen = None
    for image_id, (file_name, _) in files.items():
        if (frame is None and by_image.get(image_id)) or frame in (file_name, Path(file_name).name):
            chosen = image_id
            break
    if chosen is None:
        what = f"no image {frame!r}" if frame is not None else "no image with both points of an axis visible"
        raise ValueError(f"{path}: {what} (COCO keypoints: keypoints 1-2, 3-4, ... of a category are grasp axes)")
    if not by_image.get(chosen):
        raise ValueError(f"{path}: {files[chosen][0]} has no axis with both points visible")
    return files[chosen][1], by_image[chosen]


def axis_from_points(points: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Centre, angle in degrees ``[0, 180)`` and length of the axis through two points ``(2, 2)``."""
    p = np.asarray(points, dtype=np.float64)
    d = p[1] - p[0]
    angle = math.degrees(math.atan2(d[1], d[0])) % 180.0
    return p.mean(0), angle, float(np.hypot(*d))


def angle_difference(a: float, b: float) -> float:
    """Smallest difference between two axis angles in degrees (axes are symmetric: mod 180)."""
    diff = abs(a - b) % 180.0
    return min(diff, 180.0 - diff)


def backproject(points: np.ndarray, depth: np.ndarray, K: np.ndarray, window: int = 2) -> np.ndarray:
    """Camera coordinates ``(N, 3)`` of pixels ``(N, 2)`` using the median valid depth (metres)
    in a ``(2 window + 1)^2`` neighbourhood (robust to holes and edges). NaN where no valid depth."""
    h, w = depth.shape
    out = np.full((len(points), 3), np.nan)
    for i, (x, y) in enumerate(np.asarray(points)):  # two points per grasp: not a hot loop
        u, v = int(round(x)), int(round(y))
        patch = depth[max(0, v - window) : v + window + 1, max(0, u - window) : u + window + 1]
        valid = patch[np.isfinite(patch) & (patch > 0)]
        if valid.size == 0:
            continue
        z = float(np.median(valid))
        out[i] = [(x - K[0, 2]) * z / K[0, 0], (y - K[1, 2]) * z / K[1, 1], z]
    return out


def gripper_pose(p1: np.ndarray, p2: np.ndarray, approach: np.ndarray = CAMERA_Z) -> np.ndarray:
    """4x4 gripper-to-camera pose: origin at the centre of ``p1``, ``p2`` (camera coordinates),
    ``z`` along ``approach``, ``y`` along the axis made orthogonal to ``z``."""
    z = approach / np.linalg.norm(approach)
    axis = p2 - p1
    y = axis - np.dot(axis, z) * z
    if np.linalg.norm(y) < 1e-9:
        raise ValueError("grasp axis is parallel to the approach direction")
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], axis=1)
    pose[:3, 3] = (p1 + p2) / 2
    return pose


def predict_grasps(
    model: DescriptorModel,
    reference_image: Any,
    objects: list[dict[str, Any]],
    image: Any,
    depth: np.ndarray | None = None,
    intrinsics: np.ndarray | None = None,
    approach: np.ndarray = CAMERA_Z,
) -> list[GraspAxis]:
    """Predict each reference object's grasp axis in ``image`` (one matching call for all points).

    Args:
        objects: ``[{"name": str, "points": [[x1, y1], [x2, y2]]}, ...]`` in reference pixels.
        depth: optional ``(H, W)`` depth of ``image`` in metres (0 or NaN = invalid).
        intrinsics: ``(3, 3)`` camera matrix of ``image``; required with ``depth``.
        approach: approach direction in camera coordinates (default top-down: the optical axis).
    """
    target = as_image_tensor(image, "image")
    if depth is not None:
        depth = np.asarray(depth, dtype=np.float64)
        if depth.shape != tuple(target.shape[-2:]):
            raise ValueError(f"depth image has shape {depth.shape}, but the image is {tuple(target.shape[-2:])}")
        if intrinsics is None:
            raise ValueError("a depth image needs the camera intrinsics (3x3)")
        intrinsics = np.asarray(intrinsics, dtype=np.float64)
        if intrinsics.shape != (3, 3):
            raise ValueError(f"intrinsics must be 3x3, got {intrinsics.shape}")
    if not objects:
        return []
    pts = np.concatenate([np.asarray(o["points"], np.float32) for o in objects])
    res = track(model, reference_image, pts, [target])
    pred, var = res.points[0].numpy().astype(np.float64), res.variance[0].numpy().astype(np.float64)
    grasps = []
    for i, obj in enumerate(objects):
        p, v = pred[2 * i : 2 * i + 2], var[2 * i : 2 * i + 2]
        center, angle, length = axis_from_points(p)
        grasp = GraspAxis(obj["name"], p, center, angle, length, v, float(1.0 / (1.0 + math.sqrt(v.max()))))
        if depth is not None:
            p3 = backproject(p, depth, intrinsics)
            if np.isfinite(p3).all():
                grasp.pose = gripper_pose(p3[0], p3[1], approach)
                grasp.width = float(np.linalg.norm(p3[1] - p3[0]))
        grasps.append(grasp)
    return grasps


def read_intrinsics(path: str | Path) -> np.ndarray:
    """A 3x3 matrix from a text file (9 numbers; the 7-Scenes ``camera-intrinsics.txt`` layout)."""
    try:
        values = np.loadtxt(path, dtype=np.float64).reshape(-1)
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: cannot read intrinsics ({err})") from None
    if values.size != 9:
        raise ValueError(f"{path}: intrinsics need 9 numbers (3x3), found {values.size}")
    return values.reshape(3, 3)


def read_depth(path: str | Path, scale: float = 1000.0) -> np.ndarray:
    """Depth in metres from a 16-bit PNG (``scale`` units per metre, 0 and 65535 invalid) or a
    ``.npy`` float array in metres."""
    path = Path(path)
    if path.suffix == ".npy":
        return np.load(path, allow_pickle=False).astype(np.float64)
    raw = read_raw(path)  # ImageReadError (a ValueError) names the file and the problem
    depth = raw.astype(np.float64) / scale
    depth[(raw == 0) | (raw == 65535)] = 0.0
    return depth


def evaluate_grasps(
    predicted: list[GraspAxis], truth: list[np.ndarray], angle_tolerance: float = 15.0,
    center_tolerance_m: float = 0.01, center_tolerance_px: float = 10.0,
    truth_poses: list[np.ndarray | None] | None = None,
) -> dict[str, Any]:
    """Angle and centre errors of predicted axes against true end points ``(2, 2)`` each.

    Centre errors are in pixels, and in metres where both poses are known (``truth_poses``: true
    4x4 gripper poses, or None). ``success`` counts predictions within the angle tolerance
    (degrees) and the centre tolerance (metres when 3D is available, else pixels)."""
    angle_err, center_px, center_m, success = [], [], [], []
    for i, (g, t) in enumerate(zip(predicted, truth)):
        tc, ta, _ = axis_from_points(t)
        a_err = angle_difference(g.angle, ta)
        c_err = float(np.linalg.norm(g.center - tc))
        angle_err.append(a_err)
        center_px.append(c_err)
        if truth_poses is not None and g.pose is not None and truth_poses[i] is not None:
            m = float(np.linalg.norm(g.pose[:3, 3] - truth_poses[i][:3, 3]))
            center_m.append(m)
            success.append(a_err <= angle_tolerance and m <= center_tolerance_m)
        else:
            success.append(a_err <= angle_tolerance and c_err <= center_tolerance_px)
    pct = lambda v, q: float(np.percentile(v, q)) if len(v) else float("nan")  # noqa: E731
    return {
        "count": len(angle_err),
        "angle_error_deg": {"median": pct(angle_err, 50), "p90": pct(angle_err, 90), "mean": float(np.mean(angle_err)) if angle_err else float("nan")},
        "center_error_px": {"median": pct(center_px, 50), "p90": pct(center_px, 90)},
        "center_error_m": {"median": pct(center_m, 50), "p90": pct(center_m, 90)} if center_m else None,
        "success_rate": float(np.mean(success)) if success else float("nan"),
        "tolerances": {"angle_deg": angle_tolerance, "center_m": center_tolerance_m, "center_px": center_tolerance_px},
    }
