"""A textured plane seen by a moving pinhole camera: exact RGB-D frames and the plane-induced
homography between two of them (shared by the RGB-D tests of data and eval)."""

import math

import numpy as np

H, W, F = 120, 160, 200.0
K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
N_W = np.array([0.1, -0.2, -1.0]) / np.linalg.norm([0.1, -0.2, -1.0])  # world plane n . X = D_W
D_W = -2.0


def camera(i: int) -> np.ndarray:
    """Camera-to-world pose of frame ``i``: sliding right and turning slowly."""
    a = math.radians(0.6 * i)
    T = np.eye(4)
    T[:3, :3] = [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
    T[:3, 3] = [0.02 * i, -0.005 * i, 0.01 * i]
    return T


def render(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth (metres) and colour of the textured plane seen from camera-to-world pose ``T``."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    R, t = T[:3, :3], T[:3, 3]
    depth = (D_W - N_W @ t) / (rays @ (R.T @ N_W))
    X = (rays * depth[..., None]) @ R.T + t
    freq = np.array([[7.0, 3.0, 0.0], [-4.0, 6.0, 0.0], [5.0, 5.0, 1.0]])
    return depth, 0.5 + 0.4 * np.sin(2 * np.pi * X @ freq.T)


def plane_homography(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """``K (R + t n_a^T / d_a) K^-1`` with ``[R | t] = T_b^-1 T_a`` and the plane in camera a."""
    rel = np.linalg.inv(T_b) @ T_a
    n_a, d_a = T_a[:3, :3].T @ N_W, D_W - N_W @ T_a[:3, 3]
    return K @ (rel[:3, :3] + np.outer(rel[:3, 3], n_a) / d_a) @ np.linalg.inv(K)
