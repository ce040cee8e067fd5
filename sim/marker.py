"""A printed ArUco marker placed in a recorded or simulated scene (for the marker anchor,
`edge_app.marker`): its pose on a visible surface and its image painted into frames.

The marker is drawn with the projective map of its plane (K [r1 r2 t]) and hidden where the
frame's ground-truth depth shows something in front of it, so a replay sees it as a camera
would see a marker stuck on that surface."""
from __future__ import annotations

import copy

import cv2
import numpy as np

from edge_app.geometry import invert_T

QUIET_ZONE = 0.25   # white margin around the black square, as a fraction of its side


def marker_texture(dictionary: str = "DICT_4X4_50", marker_id: int = 0, side_px: int = 240) -> np.ndarray:
    """Grey image of the marker with its white quiet zone (uint8, square)."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    img = cv2.aruco.generateImageMarker(d, marker_id, side_px)
    b = int(round(QUIET_ZONE * side_px))
    return cv2.copyMakeBorder(img, b, b, b, b, cv2.BORDER_CONSTANT, value=255)


def place_on_surface(depth_hw: np.ndarray, K_33: np.ndarray, world_T_cam: np.ndarray,
                     uv=None, patch_px: int = 9) -> np.ndarray:
    """`world_T_marker` of a marker stuck on the surface seen at pixel `uv` (default: the image
    centre), its face towards the camera and its up (y) along the camera's up (-y) as far as
    the surface allows. Normal from a plane fit to the depth patch around `uv`."""
    h, w = depth_hw.shape
    u0, v0 = (w // 2, h // 2) if uv is None else uv
    r = patch_px // 2
    vs, us = np.mgrid[v0 - r:v0 + r + 1, u0 - r:u0 + r + 1]
    z = depth_hw[vs, us].astype(np.float64)
    ok = z > 0
    if ok.sum() < 6:
        raise ValueError(f"no depth around pixel {(u0, v0)} to place the marker on")
    pts = np.stack([(us - K_33[0, 2]) * z / K_33[0, 0], (vs - K_33[1, 2]) * z / K_33[1, 1], z], -1)[ok]
    c = pts.mean(0)
    n = np.linalg.svd(pts - c)[2][-1]
    if n @ c > 0:
        n = -n                               # face the camera
    up = np.array([0.0, -1.0, 0.0])
    y = up - (up @ n) * n
    y /= np.linalg.norm(y)
    x = np.cross(y, n)
    cam_T_marker = np.eye(4)
    cam_T_marker[:3, :3] = np.stack([x, y, n], 1)
    cam_T_marker[:3, 3] = c
    return np.asarray(world_T_cam, np.float64) @ cam_T_marker


def find_marker_spot(frames, depth_range_m=(1.2, 2.2), patch_px: int = 15, step_px: int = 16):
    """(frame index, (u, v)) of the first flat patch in the central third of a frame's pixels,
    facing the camera within 40 deg, at a distance in `depth_range_m`: a place a marker of a
    few tens of cm is seen well from (and from the frames around it)."""
    for i, f in enumerate(frames):
        if f.depth_hw is None or not f.has_valid_pose:
            continue
        d, K = f.depth_hw, np.asarray(f.K_33, np.float64)
        h, w = d.shape
        r = patch_px // 2
        cand = [(u, v) for v in range(r + step_px, h - r - step_px, step_px)
                for u in range(r + step_px, w - r - step_px, step_px)]
        cand.sort(key=lambda p: (p[0] - w / 2) ** 2 + (p[1] - h / 2) ** 2)   # central spots first
        for u, v in cand[:max(1, len(cand) // 3)]:
            z = d[v - r:v + r + 1, u - r:u + r + 1].astype(np.float64)
            if not ((z > depth_range_m[0]) & (z < depth_range_m[1])).all():
                continue
            vs, us = np.mgrid[v - r:v + r + 1, u - r:u + r + 1]
            pts = np.stack([(us - K[0, 2]) * z / K[0, 0], (vs - K[1, 2]) * z / K[1, 1], z], -1).reshape(-1, 3)
            c = pts.mean(0)
            _, sv, vt = np.linalg.svd(pts - c)
            flat = sv[-1] / np.sqrt(len(pts)) < 0.003
            if flat and abs(vt[-1] @ c) / np.linalg.norm(c) > np.cos(np.radians(40)):
                return i, (u, v)
    raise ValueError(f"no flat patch at {depth_range_m} m in {len(frames)} frames to put a marker on")


def paint_marker(frame, world_T_marker: np.ndarray, size_m: float, texture: np.ndarray,
                 occlusion_margin_m: float = 0.03):
    """A copy of `frame` (needs rgb, K, a valid pose; depth for occlusion) with the marker
    drawn in. `size_m`: side of the black square."""
    out = copy.copy(frame)
    cam_T_marker = invert_T(np.asarray(frame.world_T_cam, np.float64)) @ world_T_marker
    n_px = texture.shape[0]
    side_total = size_m * (1 + 2 * QUIET_ZONE)
    m_per_px = side_total / n_px
    # texture pixel (x right, y down) -> marker plane (X right, Y up), metres
    A = np.array([[m_per_px, 0, -side_total / 2 + m_per_px / 2],
                  [0, -m_per_px, side_total / 2 - m_per_px / 2],
                  [0, 0, 1]])
    R, t = cam_T_marker[:3, :3], cam_T_marker[:3, 3]
    if t[2] <= 0:
        return out
    H = np.asarray(frame.K_33, np.float64) @ np.column_stack([R[:, 0], R[:, 1], t]) @ A
    h, w = frame.rgb_hw3.shape[:2]
    warped = cv2.warpPerspective(texture, H, (w, h), flags=cv2.INTER_AREA, borderValue=0)
    mask = cv2.warpPerspective(np.full_like(texture, 255), H, (w, h), flags=cv2.INTER_NEAREST, borderValue=0) > 0
    # depth of the marker plane along each pixel's ray; hide it behind nearer surfaces
    if frame.depth_hw is not None and mask.any():
        K = np.asarray(frame.K_33, np.float64)
        vs, us = np.nonzero(mask)
        rays = np.stack([(us - K[0, 2]) / K[0, 0], (vs - K[1, 2]) / K[1, 1], np.ones(len(us))], 1)
        n = R[:, 2]
        z_marker = (n @ t) / np.maximum(rays @ n, 1e-9)
        d = cv2.resize(frame.depth_hw, (w, h), interpolation=cv2.INTER_NEAREST)[vs, us]
        hidden = (d > 0) & (d < z_marker - occlusion_margin_m)
        mask[vs[hidden], us[hidden]] = False
    rgb = frame.rgb_hw3.copy()
    rgb[mask] = warped[mask][:, None]
    out.rgb_hw3 = rgb
    return out
