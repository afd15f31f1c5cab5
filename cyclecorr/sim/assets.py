"""Object meshes and textures for the simulator: built-in sets from installed packages, user folders.

Built-in objects come from two packages that install offline from PyPI:

* ``robosuite`` (MIT licence): six textured grocery objects (bread, can, cereal box, lemon, milk
  carton, bottle) from ``robosuite/models/assets/objects/meshes`` and their PNG textures; also the
  wood, plaster and tile textures used for tables and walls. Only the files are read, the package
  is never imported (install it with ``pip install --no-deps robosuite``: its physics dependencies
  are not needed here).
* ``pybullet_data`` (installed with ``pybullet``; zlib licence, the duck from the COLLADA sample
  models): duck, soccer ball, jenga block, domino, a labelled toy block, a ball with a letter
  grid texture, a small tray; and the untextured ``random_urdfs`` meshes used as distractors.
  These seven alone (without robosuite) already give the six-plus objects a benchmark needs.

Meshes are read with a small OBJ reader (vertices and faces only; pybullet reads the OBJ itself for
rendering, including its UV coordinates).
"""

from __future__ import annotations

import importlib.util
import logging
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ObjectAsset:
    """One textured object: its OBJ mesh, texture image and the scale that makes it metres."""

    name: str
    mesh: Path
    texture: Path | None
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    source: str = "user"  # package or folder it came from (for the docs / metadata)
    licence: str = "unknown"
    # Upright resting orientations (quaternions x, y, z, w) applied before a random yaw.
    rest_poses: tuple[tuple[float, float, float, float], ...] = field(default=((0.0, 0.0, 0.0, 1.0),))

    @property
    def seed(self) -> int:
        """A stable per-object integer (keypoints and colours derived from it are deterministic)."""
        return zlib.crc32(self.name.encode())


# Quaternions for "as modelled", "on its side (about x)", "on its side (about y)".
_Q_UP = (0.0, 0.0, 0.0, 1.0)
_Q_SIDE_X = (float(np.sin(np.pi / 4)), 0.0, 0.0, float(np.cos(np.pi / 4)))
_Q_SIDE_Y = (0.0, float(np.sin(np.pi / 4)), 0.0, float(np.cos(np.pi / 4)))

# name: (mesh file, texture file, scale, rest poses); scales as in robosuite's MJCF files.
_ROBOSUITE = {
    "bread": ("bread.obj", "bread.png", (0.8, 0.8, 0.8), (_Q_UP, _Q_SIDE_X)),
    "can": ("can.obj", "soda.png", (1.0, 1.0, 1.0), (_Q_UP, _Q_SIDE_X)),
    "cereal": ("cereal.obj", "cereal.png", (1.0, 1.0, 1.0), (_Q_UP, _Q_SIDE_X, _Q_SIDE_Y)),
    "lemon": ("lemon.obj", "lemon.png", (1.5, 1.0, 1.0), (_Q_UP, _Q_SIDE_Y)),
    "milk": ("milk.obj", "ceramic.png", (0.9, 0.9, 0.9), (_Q_UP, _Q_SIDE_X)),
    "bottle": ("bottle.obj", "glass.png", (1.0, 1.0, 1.0), (_Q_UP, _Q_SIDE_X)),
}
# name: (mesh, texture, scale, rest poses) relative to the pybullet_data folder.
_PYBULLET = {
    "duck": ("duck.obj", "duckCM.png", (0.05, 0.05, 0.05), (_Q_SIDE_X,)),  # modelled y-up
    "soccerball": ("soccerball.obj", "colors16.png", (0.07, 0.07, 0.07), (_Q_UP, _Q_SIDE_X)),
    "jenga": ("jenga/jenga.obj", "jenga/jenga.png", (0.15, 0.05, 0.03), (_Q_UP, _Q_SIDE_X)),
    "domino": ("domino/domino.obj", "domino/domino.jpg", (2.0, 2.0, 2.0), (_Q_UP, _Q_SIDE_X)),
    "block": ("cube.obj", "cube.png", (0.05, 0.05, 0.05), (_Q_UP, _Q_SIDE_X, _Q_SIDE_Y)),
    "gridball": ("sphere_smooth.obj", "tex256.png", (0.035, 0.035, 0.035), (_Q_UP, _Q_SIDE_X)),
    "tray": ("tray/tray_textured2.obj", "tray/tray.jpg", (0.1, 0.1, 0.1), (_Q_UP,)),
}


def package_dir(name: str) -> Path | None:
    """Folder of an installed package, found without importing it (None when not installed)."""
    spec = importlib.util.find_spec(name)
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(next(iter(spec.submodule_search_locations)))


def robosuite_assets() -> list[ObjectAsset]:
    """The six robosuite grocery objects ([] when robosuite is not installed)."""
    root = package_dir("robosuite")
    if root is None:
        return []
    meshes = root / "models" / "assets" / "objects" / "meshes"
    textures = root / "models" / "assets" / "textures"
    out = []
    for name, (mesh, tex, scale, poses) in _ROBOSUITE.items():
        if (meshes / mesh).is_file() and (textures / tex).is_file():
            out.append(ObjectAsset(name, meshes / mesh, textures / tex, scale, "robosuite", "MIT", poses))
    return out


def pybullet_assets() -> list[ObjectAsset]:
    """Textured objects from pybullet_data (always present with pybullet)."""
    root = package_dir("pybullet_data")
    if root is None:
        return []
    out = []
    for name, (mesh, tex, scale, poses) in _PYBULLET.items():
        if (root / mesh).is_file():
            licence = "SCEA Shared Source 1.0 (COLLADA sample)" if name == "duck" else "zlib (Bullet)"
            out.append(ObjectAsset(name, root / mesh, root / tex, scale, "pybullet_data", licence, poses))
    return out


def builtin_assets() -> list[ObjectAsset]:
    """All built-in textured objects: robosuite's (if installed) then pybullet_data's."""
    return robosuite_assets() + pybullet_assets()


def distractor_meshes(limit: int = 200) -> list[Path]:
    """Untextured random meshes (pybullet_data/random_urdfs) used as distractors."""
    root = package_dir("pybullet_data")
    if root is None:
        return []
    return sorted((root / "random_urdfs").glob("*/*.obj"))[:limit]


def _mtl_texture(obj: Path) -> Path | None:
    """The first ``map_Kd`` image named by the OBJ's material library, if any."""
    text = obj.read_text(errors="replace")
    for lib in re.findall(r"^mtllib\s+(.+)$", text, flags=re.MULTILINE):
        mtl = obj.parent / lib.strip()
        if mtl.is_file():
            for tex in re.findall(r"^\s*map_Kd\s+(.+)$", mtl.read_text(errors="replace"), flags=re.MULTILINE):
                path = mtl.parent / tex.strip().split()[-1]
                if path.is_file():
                    return path
    return None


def folder_assets(folder: str | Path, target_size: float = 0.15) -> list[ObjectAsset]:
    """Every ``*.obj`` in ``folder`` (recursively) as an object.

    The texture is the material's ``map_Kd`` image or an image with the mesh's stem next to it.
    Meshes whose largest extent is not between 2 cm and 50 cm are taken to be in other units and
    scaled so that their largest extent is ``target_size`` metres.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"objects folder {folder} does not exist")
    objs = sorted(folder.rglob("*.obj"))
    if not objs:
        raise ValueError(f"objects folder {folder} holds no .obj mesh")
    out, problems = [], []
    for obj in objs:
        try:
            verts, _ = load_obj(obj)
        except ValueError as err:  # a broken mesh is skipped and reported, the others are used
            problems.append(str(err))
            continue
        extent = float((verts.max(0) - verts.min(0)).max())
        s = 1.0 if 0.02 <= extent <= 0.5 else target_size / max(extent, 1e-9)
        tex = _mtl_texture(obj)
        if tex is None:
            tex = next((obj.with_suffix(sfx) for sfx in IMAGE_SUFFIXES if obj.with_suffix(sfx).is_file()), None)
        if tex is not None and not _readable_image(tex):
            problems.append(f"{tex}: unreadable texture image (mesh {obj.name} drawn without texture)")
            tex = None
        rel = obj.relative_to(folder).with_suffix("")
        out.append(ObjectAsset(str(rel).replace("/", "_"), obj, tex, (s, s, s), str(folder), "user", (_Q_UP,)))
    for problem in problems:
        logger.warning("skipped: %s", problem)
    if not out:
        raise ValueError(f"objects folder {folder}: no usable mesh ({len(problems)} skipped: {'; '.join(problems)})")
    if problems:
        logger.warning("%s: %d of %d meshes usable, %d problem(s)", folder, len(out), len(objs), len(problems))
    return out


def _readable_image(path: Path) -> bool:
    from PIL import Image

    try:
        with Image.open(path) as img:
            img.load()
        return True
    except (OSError, ValueError, Image.DecompressionBombError):
        return False


def load_obj(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(V, 3)`` float64 and triangles ``(F, 3)`` int64 of a Wavefront OBJ file.

    Polygons are fan-triangulated; texture and normal indices are ignored.
    """
    path = Path(path)
    verts: list[list[float]] = []
    faces: list[list[int]] = []
    try:
        for line in path.read_text(errors="replace").splitlines():
            if line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("f "):
                idx = [int(tok.split("/")[0]) for tok in line.split()[1:]]
                idx = [i - 1 if i > 0 else len(verts) + i for i in idx]  # OBJ is 1-based; <0 is relative
                faces.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
    except (ValueError, IndexError) as err:
        raise ValueError(f"{path}: not a readable OBJ mesh ({err})") from err
    if not verts or not faces:
        raise ValueError(f"{path}: OBJ mesh has no vertices or no faces")
    v = np.asarray(verts, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"{path}: OBJ face refers to a vertex that does not exist")
    return v, f


def texture_images() -> list[Path]:
    """Table / wall texture images shipped by the installed packages (may be empty)."""
    out: list[Path] = []
    root = package_dir("robosuite")
    if root is not None:
        tex = root / "models" / "assets" / "textures"
        skip = {"bread", "can", "cereal", "lemon", "soda", "glass", "ceramic"}  # object textures
        out += [p for p in sorted(tex.glob("*.png")) if p.stem not in skip]
    root = package_dir("pybullet_data")
    if root is not None:
        out += [
            p
            for p in (root / "table" / "table.png", root / "tray" / "tray.jpg", root / "checker_grid.jpg")
            if p.is_file()
        ]
    return out


def procedural_texture(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """A random texture ``(size, size, 3)`` uint8: checkers, stripes or smooth colour noise."""
    kind = rng.integers(3)
    c0, c1 = rng.uniform(0, 1, 3), rng.uniform(0, 1, 3)
    y, x = np.mgrid[0:size, 0:size] / size
    if kind == 0:
        n = rng.integers(4, 17)
        t = ((np.floor(x * n) + np.floor(y * n)) % 2)[..., None]
    elif kind == 1:
        ang, n = rng.uniform(0, np.pi), rng.uniform(3, 20)
        t = (0.5 + 0.5 * np.sin(2 * np.pi * n * (x * np.cos(ang) + y * np.sin(ang))))[..., None]
    else:
        # sum of a few random low-frequency waves: smooth blobs
        t = np.zeros((size, size))
        for _ in range(6):
            fx, fy, ph = rng.uniform(1, 8), rng.uniform(1, 8), rng.uniform(0, 2 * np.pi)
            t += np.sin(2 * np.pi * (fx * x + fy * y) + ph)
        t = ((t - t.min()) / (np.ptp(t) + 1e-9))[..., None]
    img = c0 * (1 - t) + c1 * t
    img = img + rng.normal(0, 0.03, img.shape)  # fine grain so surfaces are not flat
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)
