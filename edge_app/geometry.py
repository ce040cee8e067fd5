"""Small rigid-geometry helpers (metres, OpenCV camera axes, `a_T_b` transforms)."""
from __future__ import annotations

import numpy as np


def invert_T(a_T_b: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform (b_T_a)."""
    R = a_T_b[:3, :3]
    t = a_T_b[:3, 3]
    b_T_a = np.eye(4)
    b_T_a[:3, :3] = R.T
    b_T_a[:3, 3] = -R.T @ t
    return b_T_a


def scale_baselines(world_T_cur: np.ndarray, world_T_src_n44: np.ndarray, factor: float) -> np.ndarray:
    """The source poses with their positions relative to the current camera times `factor`, their
    orientations kept: the sources as a pose estimate with a scale error would give them (a cost
    volume built with them agrees with the true depth times `factor`)."""
    cur_T_src = invert_T(world_T_cur) @ np.asarray(world_T_src_n44, np.float64)
    cur_T_src[..., :3, 3] *= factor
    return world_T_cur @ cur_T_src


def rotation_angle_deg(R_33: np.ndarray) -> float:
    """Angle (degrees) of a rotation matrix."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R_33) - 1) / 2, -1.0, 1.0))))


def skew(t_3: np.ndarray) -> np.ndarray:
    """[t]x: skew(t) @ v = t x v."""
    t = np.asarray(t_3, np.float64)
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def quat_xyzw_to_R(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix from a unit quaternion (x, y, z, w), normalised first."""
    x, y, z, w = np.asarray(q_xyzw, dtype=np.float64) / np.linalg.norm(q_xyzw)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def R_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation matrix."""
    m = np.asarray(R, dtype=np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def slerp_T(a_T_b0: np.ndarray, a_T_b1: np.ndarray, alpha: float) -> np.ndarray:
    """Interpolate two rigid transforms: slerp on rotation, linear on translation (alpha in [0,1])."""
    q0 = R_to_quat_xyzw(a_T_b0[:3, :3])
    q1 = R_to_quat_xyzw(a_T_b1[:3, :3])
    dot = float(np.dot(q0, q1))
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + alpha * (q1 - q0)
    else:
        theta = np.arccos(np.clip(dot, -1, 1))
        q = (np.sin((1 - alpha) * theta) * q0 + np.sin(alpha * theta) * q1) / np.sin(theta)
    T = np.eye(4)
    T[:3, :3] = quat_xyzw_to_R(q)
    T[:3, 3] = (1 - alpha) * a_T_b0[:3, 3] + alpha * a_T_b1[:3, 3]
    return T


def rotation_about(axis_xyz: np.ndarray, angle_rad: float) -> np.ndarray:
    """3x3 rotation by `angle_rad` about `axis_xyz` (Rodrigues)."""
    axis = np.asarray(axis_xyz, dtype=np.float64)
    n = np.linalg.norm(axis)
    if n == 0:
        return np.eye(3)
    k = axis / n
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * Kx + (1 - np.cos(angle_rad)) * (Kx @ Kx)


def backproject_depth(depth_hw: np.ndarray, K_33: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (N,3, metres) of the valid (>0, finite) depth pixels, and their
    flat pixel indices into the HxW image."""
    h, w = depth_hw.shape
    idx = np.flatnonzero((depth_hw > 0) & np.isfinite(depth_hw))
    v, u = np.divmod(idx, w)
    z = depth_hw.reshape(-1)[idx].astype(np.float64)
    x = (u - K_33[0, 2]) * z / K_33[0, 0]
    y = (v - K_33[1, 2]) * z / K_33[1, 1]
    return np.stack([x, y, z], axis=1), idx


def transform_points(a_T_b: np.ndarray, pts_b_n3: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to N,3 points."""
    return pts_b_n3 @ a_T_b[:3, :3].T + a_T_b[:3, 3]


def project_camera(K_33: np.ndarray, pts_cam_n3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) and depths (N,) of points already in the camera's frame (metres, OpenCV axes)."""
    uv = pts_cam_n3 @ np.asarray(K_33).T
    return uv[:, :2] / np.where(np.abs(uv[:, 2:]) > 1e-9, uv[:, 2:], 1e-9), pts_cam_n3[:, 2]


def project_to_depth(pts_cam_n3: np.ndarray, K_33: np.ndarray, size_wh: tuple[int, int]) -> np.ndarray:
    """Z-buffered depth image (float32 metres, 0 = empty) of camera-frame points, each point
    rounded to its nearest pixel and the nearest point kept per pixel."""
    w, h = size_wh
    z = pts_cam_n3[:, 2]
    front = z > 1e-6
    p = pts_cam_n3[front]
    z = z[front]
    u = np.rint(p[:, 0] / z * K_33[0, 0] + K_33[0, 2]).astype(np.int64)
    v = np.rint(p[:, 1] / z * K_33[1, 1] + K_33[1, 2]).astype(np.int64)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    flat = v[inside] * w + u[inside]
    buf = np.full(h * w, np.inf)
    np.minimum.at(buf, flat, z[inside])
    buf[~np.isfinite(buf)] = 0.0
    return buf.reshape(h, w).astype(np.float32)


def warp_depth(depth_src_hw: np.ndarray, K_src_33: np.ndarray, world_T_src: np.ndarray,
               K_dst_33: np.ndarray, world_T_dst: np.ndarray, size_dst_wh: tuple[int, int]) -> np.ndarray:
    """Render the source depth map into the destination camera (z-buffered, metres)."""
    pts_src, _ = backproject_depth(depth_src_hw, K_src_33)
    dst_T_src = invert_T(world_T_dst) @ world_T_src
    return project_to_depth(transform_points(dst_T_src, pts_src), K_dst_33, size_dst_wh)
