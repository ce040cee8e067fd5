"""Procedural synthetic indoor scenes rendered with Open3D ray casting (CPU), written in the
project's own sequence format with exact ground-truth depth, poses and intrinsics.

    stats = generate_scene("out/room_0007", seed=7, frames=300)

World frame (the room's frame): metres, right-handed, **z up**; the floor is the plane z = 0 and
the room occupies x in [0, Lx], y in [0, Ly], z in [0, H]. Poses are `world_T_cam` (camera to
world) with OpenCV camera axes (x right, y down, z forward). Intrinsics: fx = fy = 525 * W / 640,
cx = (W - 1) / 2, cy = (H - 1) / 2 (pixel centres at integer coordinates; the field of view of a
Kinect / OAK colour camera). Depth is z-depth in metres (float32; stored by the writer as uint16
millimetres), exact up to that quantisation: the camera rays are generated with a camera-frame z
component of 1, so the ray caster's hit distance *is* the z-depth.

What a scene holds: a box room (3-8 m per horizontal side, 2.4-3.2 m high) with skirting
boards, a door, posters/paintings and windows on the walls, ceiling lamps; furniture against the
walls (cabinets, open shelves with books, sofas) and free-standing (tables with legs, round
tables, chairs, pillars, bins, plant pots), clutter on furniture tops and on the floor (boxes,
cylinders, spheres). Surfaces carry real-photo textures from a folder (see
`default_textures_dir`) or procedural textures (`sim.textures`), tiled at world scale with
mirrored repeat and mip-mapped by pixel footprint.

Shading: per-vertex baked lighting (ambient x ambient occlusion + 1-3 point lights with ray-cast
shadows and a soft unshadowed fill light), interpolated across triangles (with `inset_bake`,
generator 1.2, without the dark creases that 1.0 and 1.1 bake along edges where surfaces meet);
a camera model with auto-exposure, vignetting, gamma 2, white balance and, with `noise=True`,
gaussian pixel noise and slight exposure / white-balance / gamma variation. Depth never gets
noise.

Camera path: handheld-like. Viewpoints are drawn in free space (>= 0.45 m from walls and
furniture footprints in plan, camera height 0.8-2.0 m), each looking at a surface 0.5-4 m away;
legs between viewpoints follow a clearance-aware grid path, eased in time and smoothed, with
small hand shake and a few degrees of roll; about every 100-200 frames the path returns to an
earlier viewpoint and view direction (a revisit). Every leg is checked with a low-resolution
render: the median depth in view must lie in 0.5-4 m for most frames, else the viewpoint is
drawn again. With `look_around` > 0 (generator 1.1) some legs instead turn to a
new view from almost the same spot (panning), from their own random stream.

Everything is deterministic per seed (numpy `default_rng` streams derived from the seed; Open3D's
ray casting is deterministic; files are written in order by one background thread).

Cost at 640x480 on this project's 2-core CPU machines: ~70 ms of CPU per frame, of which the
full-image Open3D ray cast (both cores, holds the GIL) is ~45, the numpy/OpenCV shading ~11
and the JPEG + 16-bit PNG encoding and writing ~12 (a background thread); about 1-2 s of
set-up per scene (texture atlas, light baking, path planning). That is 20-23 frames/s end to
end on an idle machine (`stats["fps_rendered"]`), less when other jobs share the cores.
"""
from __future__ import annotations

import heapq
import json
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from edge_app.alloc import release_memory, tune_allocator
from edge_app.datasets.own import SequenceWriter
from edge_app.frame import Frame

from . import textures as tex

GENERATOR = "edge-app-procedural-room"
GENERATOR_VERSION = "1.3"  # 1.1: look-around legs (look_around = 0 gives the 1.0 paths);
#                            1.2: inset light baking (inset_bake = False gives the 1.0/1.1 images);
#                            1.3: view_median_m and kitchen (None / False give the 1.0-1.2 rooms)

BAKE_LIFT_M = 4e-3             # light-baking rays start this far off the surface (and, inset, inward)
TILE = 512                     # texture tile size (level 0 of the mip pyramid)
MIP_LEVELS = 6                 # 512 .. 16
LOG2_TILE = 9
MESH_CELL_M = 0.3              # max edge of the quads large surfaces are split into (light baking)
PLAN_CELL_M = 0.05             # occupancy grid cell for placement and path planning
CAM_CLEARANCE_PLAN_M = 0.45    # plan-view clearance the path planner keeps
CAM_CLEARANCE_MIN_M = 0.30     # 3D clearance every camera position is checked against
CAM_Z_RANGE_M = (0.8, 2.0)
VIEW_DEPTH_RANGE_M = (0.5, 4.0)
VIEW_MEDIAN_M = (VIEW_DEPTH_RANGE_M[0] + 0.1, VIEW_DEPTH_RANGE_M[1] - 0.5)  # a view's median depth


def default_textures_dir() -> Optional[Path]:
    """The texture folder used when `textures_dir=None`: $EDGE_APP_TEXTURES when set, else
    `<repo>/../shared/data/textures/permissive` when it exists, else None (procedural only).
    `<repo>` is the folder holding the `sim` package."""
    env = tex.texture_env_dir()
    if env is not None:
        return env
    repo = Path(__file__).resolve().parent.parent
    cand = repo.parent / "shared" / "data" / "textures" / "permissive"
    return cand if cand.is_dir() else None


def _ray_grid(K_33: np.ndarray, size_wh: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame ray components x(u) = (u - cx) / fx and y(v) = (v - cy) / fy (z = 1)."""
    w, h = size_wh
    xs = ((np.arange(w) - K_33[0, 2]) / K_33[0, 0]).astype(np.float32)
    ys = ((np.arange(h) - K_33[1, 2]) / K_33[1, 1]).astype(np.float32)
    return xs, ys


def default_K(size_wh: tuple[int, int]) -> np.ndarray:
    """Intrinsics of the simulated camera for an image of `size_wh` (pixels, centres at
    integer coordinates)."""
    w, h = size_wh
    f = 525.0 * w / 640.0
    return np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])


# ------------------------------------------------------------------------------------------
# geometry: triangle soups with per-corner normals and texture coordinates

@dataclass
class Material:
    """A texture with a tint. `repeat_m` > 0: world-scale texture coordinates, one texture
    repeat per `repeat_m` metres; 0: the texture is stretched once over each face."""
    name: str
    texture: str
    tint: tuple[float, float, float]
    repeat_m: float
    emissive: float = 0.0
    spec: Optional[tex.TextureSpec] = None
    mean_rgb: tuple[float, float, float] = (0.5, 0.5, 0.5)


class _Soup:
    """Accumulates triangles (each with its own 3 corners, corner normals and uvs)."""

    def __init__(self) -> None:
        self.tris: list[np.ndarray] = []    # (n,3,3) corners, metres
        self.nrm: list[np.ndarray] = []     # (n,3,3) corner normals (shading)
        self.uv: list[np.ndarray] = []      # (n,3,2) texture coordinates (repeats)
        self.tpm: list[np.ndarray] = []     # (n,) texels per metre at mip level 0
        self.mat: list[np.ndarray] = []     # (n,) material index
        self.obj: list[np.ndarray] = []     # (n,) object index

    def _push(self, tris, nrm, uv, tpm, mat, obj):
        n = len(tris)
        self.tris.append(np.asarray(tris, np.float64).reshape(n, 3, 3))
        self.nrm.append(np.asarray(nrm, np.float64).reshape(n, 3, 3))
        self.uv.append(np.asarray(uv, np.float64).reshape(n, 3, 2))
        self.tpm.append(np.broadcast_to(np.asarray(tpm, np.float64), (n,)).copy())
        self.mat.append(np.full(n, mat, np.int32))
        self.obj.append(np.full(n, obj, np.int32))

    def quad(self, o, eu, ev, facing, mat: int, obj: int, materials: list[Material],
             uv_offset=(0.0, 0.0), cell: Optional[float] = None) -> None:
        """Planar quad o + a*eu + b*ev (a, b in [0,1]) split into a grid of cells <= `cell`;
        triangles wound so that their normal points along `facing`. Texture u runs along eu,
        v along ev (put ev downward on vertical faces so pictures stand upright)."""
        o, eu, ev, facing = (np.asarray(x, np.float64) for x in (o, eu, ev, facing))
        cell = MESH_CELL_M if cell is None else cell
        lu, lv = float(np.linalg.norm(eu)), float(np.linalg.norm(ev))
        if lu < 1e-6 or lv < 1e-6:
            return
        nu, nv = max(1, int(math.ceil(lu / cell - 1e-9))), max(1, int(math.ceil(lv / cell - 1e-9)))
        a = np.linspace(0, 1, nu + 1)
        b = np.linspace(0, 1, nv + 1)
        P = o[None, None, :] + a[:, None, None] * eu[None, None, :] + b[None, :, None] * ev[None, None, :]
        m = materials[mat]
        if m.repeat_m > 0:
            U = np.stack(np.broadcast_arrays(a[:, None] * lu / m.repeat_m + uv_offset[0],
                                             b[None, :] * lv / m.repeat_m + uv_offset[1]), -1)
            tpm = TILE / m.repeat_m
        else:
            U = np.stack(np.broadcast_arrays(a[:, None] + 0 * b[None, :], 0 * a[:, None] + b[None, :]), -1)
            tpm = TILE / max(math.sqrt(lu * lv), 1e-3)
        p00, p10, p11, p01 = P[:-1, :-1], P[1:, :-1], P[1:, 1:], P[:-1, 1:]
        u00, u10, u11, u01 = U[:-1, :-1], U[1:, :-1], U[1:, 1:], U[:-1, 1:]
        n = np.cross(eu, ev)
        n /= np.linalg.norm(n)
        if np.dot(n, facing) >= 0:
            t1, t2 = (p00, p10, p11), (p00, p11, p01)
            w1, w2 = (u00, u10, u11), (u00, u11, u01)
        else:
            n = -n
            t1, t2 = (p00, p11, p10), (p00, p01, p11)
            w1, w2 = (u00, u11, u10), (u00, u01, u11)
        tris = np.concatenate([np.stack(t1, -2).reshape(-1, 3, 3), np.stack(t2, -2).reshape(-1, 3, 3)])
        uvs = np.concatenate([np.stack(w1, -2).reshape(-1, 3, 2), np.stack(w2, -2).reshape(-1, 3, 2)])
        self._push(tris, np.broadcast_to(n, tris.shape), uvs, tpm, mat, obj)

    def box(self, center, size, yaw: float, mat: int, obj: int, materials: list[Material],
            inward: bool = False, bottom: bool = False, rng: Optional[np.random.Generator] = None,
            front_mat: Optional[int] = None, cell: Optional[float] = None) -> None:
        """Box centred at `center` with extents `size` (x, y, z in the box frame), rotated by
        `yaw` about world z. Local +y is the "front" (gets `front_mat` when given)."""
        c = np.asarray(center, np.float64)
        hx, hy, hz = (0.5 * float(s) for s in size)
        ax = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        ay = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
        az = np.array([0.0, 0.0, 1.0])
        s = -1.0 if inward else 1.0
        off = (lambda: tuple(rng.uniform(0, 1, 2))) if rng is not None else (lambda: (0.0, 0.0))
        faces = [
            (c + hx * ax - hy * ay + hz * az, 2 * hy * ay, -2 * hz * az, s * ax, mat),
            (c - hx * ax + hy * ay + hz * az, -2 * hy * ay, -2 * hz * az, -s * ax, mat),
            (c + hx * ax + hy * ay + hz * az, -2 * hx * ax, -2 * hz * az, s * ay,
             mat if front_mat is None else front_mat),
            (c - hx * ax - hy * ay + hz * az, 2 * hx * ax, -2 * hz * az, -s * ay, mat),
            (c - hx * ax - hy * ay + hz * az, 2 * hx * ax, 2 * hy * ay, s * az, mat),
        ]
        if bottom:
            faces.append((c - hx * ax - hy * ay - hz * az, 2 * hx * ax, 2 * hy * ay, -s * az, mat))
        for o, eu, ev, facing, m in faces:
            self.quad(o, eu, ev, facing, m, obj, materials, uv_offset=off(), cell=cell)

    def cylinder(self, base, radius: float, height: float, mat: int, obj: int,
                 materials: list[Material], top: bool = True, bottom: bool = False,
                 segments: Optional[int] = None, cap_mat: Optional[int] = None) -> None:
        """Vertical cylinder standing on `base` (x, y, z of the bottom centre), smooth side
        normals, planar caps."""
        b = np.asarray(base, np.float64)
        seg = segments or int(np.clip(round(2 * math.pi * radius / 0.06), 12, 48))
        nh = max(1, int(math.ceil(height / MESH_CELL_M)))
        th = np.linspace(0, 2 * math.pi, seg + 1)
        zs = np.linspace(0, height, nh + 1)
        ring = np.stack([np.cos(th), np.sin(th), np.zeros_like(th)], -1)          # (seg+1,3)
        P = b[None, None, :] + radius * ring[:, None, :] + zs[None, :, None] * np.array([0, 0, 1.0])
        N = np.broadcast_to(ring[:, None, :], P.shape)
        m = materials[mat]
        if m.repeat_m > 0:
            U = np.stack(np.broadcast_arrays(th[:, None] * radius / m.repeat_m,
                                             (height - zs[None, :]) / m.repeat_m), -1)
            tpm = TILE / m.repeat_m
        else:
            U = np.stack(np.broadcast_arrays(th[:, None] / (2 * math.pi), 1.0 - zs[None, :] / height), -1)
            tpm = TILE / max(math.sqrt(2 * math.pi * radius * height), 1e-3)
        sl = [(slice(None, -1), slice(None, -1)), (slice(1, None), slice(None, -1)),
              (slice(1, None), slice(1, None)), (slice(None, -1), slice(1, None))]
        q = [(P[i, j], N[i, j], U[i, j]) for i, j in sl]
        # outward winding: (p00, p10, p11) has normal (ring tangent) x (z) = outward
        for idx in ((0, 1, 2), (0, 2, 3)):
            tris = np.stack([q[k][0] for k in idx], -2).reshape(-1, 3, 3)
            nrm = np.stack([q[k][1] for k in idx], -2).reshape(-1, 3, 3)
            uvs = np.stack([q[k][2] for k in idx], -2).reshape(-1, 3, 2)
            self._push(tris, nrm, uvs, tpm, mat, obj)
        cm = mat if cap_mat is None else cap_mat
        for z, up in ((height, 1.0), (0.0, -1.0)):
            if (up > 0 and not top) or (up < 0 and not bottom):
                continue
            self._disc(b + np.array([0, 0, z]), radius, up, th, cm, obj, materials)

    def _disc(self, c, radius, up, th, mat, obj, materials):
        rings = max(1, int(math.ceil(radius / MESH_CELL_M)))
        rs = np.linspace(0, radius, rings + 1)
        ring = np.stack([np.cos(th), np.sin(th), np.zeros_like(th)], -1)
        P = c[None, None, :] + rs[None, :, None] * ring[:, None, :]                # (seg+1, rings+1, 3)
        m = materials[mat]
        scale = (1.0 / m.repeat_m) if m.repeat_m > 0 else 1.0 / (2 * radius)
        U = (P[..., :2] - c[:2]) * scale + (0.5 if m.repeat_m <= 0 else 0.0)
        U = U * np.array([1.0, -1.0])
        tpm = TILE * scale
        p00, p10, p11, p01 = P[:-1, :-1], P[1:, :-1], P[1:, 1:], P[:-1, 1:]
        u00, u10, u11, u01 = U[:-1, :-1], U[1:, :-1], U[1:, 1:], U[:-1, 1:]
        # normal of (p00, p01, p11): radial x tangent = +z for counter-clockwise th
        if up > 0:
            t1, t2, w1, w2 = (p00, p01, p11), (p00, p11, p10), (u00, u01, u11), (u00, u11, u10)
        else:
            t1, t2, w1, w2 = (p00, p11, p01), (p00, p10, p11), (u00, u11, u01), (u00, u10, u11)
        tris = np.concatenate([np.stack(t1, -2).reshape(-1, 3, 3), np.stack(t2, -2).reshape(-1, 3, 3)])
        uvs = np.concatenate([np.stack(w1, -2).reshape(-1, 3, 2), np.stack(w2, -2).reshape(-1, 3, 2)])
        # drop the degenerate triangles of the centre ring
        e1 = tris[:, 1] - tris[:, 0]
        e2 = tris[:, 2] - tris[:, 0]
        keep = np.linalg.norm(np.cross(e1, e2), axis=1) > 1e-12
        n = np.array([0, 0, up], np.float64)
        self._push(tris[keep], np.broadcast_to(n, tris[keep].shape), uvs[keep], tpm, mat, obj)

    def sphere(self, center, radius: float, mat: int, obj: int, materials: list[Material]) -> None:
        c = np.asarray(center, np.float64)
        seg = int(np.clip(round(2 * math.pi * radius / 0.05), 12, 40))
        rings = max(6, seg // 2)
        th = np.linspace(0, 2 * math.pi, seg + 1)
        ph = np.linspace(0, math.pi, rings + 1)
        d = np.stack([np.sin(ph)[None, :] * np.cos(th)[:, None], np.sin(ph)[None, :] * np.sin(th)[:, None],
                      np.broadcast_to(np.cos(ph)[None, :], (seg + 1, rings + 1))], -1)
        P = c + radius * d
        m = materials[mat]
        if m.repeat_m > 0:
            U = np.stack(np.broadcast_arrays(th[:, None] * radius / m.repeat_m, ph[None, :] * radius / m.repeat_m), -1)
            tpm = TILE / m.repeat_m
        else:
            U = np.stack(np.broadcast_arrays(th[:, None] / (2 * math.pi), ph[None, :] / math.pi), -1)
            tpm = TILE / (2 * math.pi * radius)
        p00, p10, p11, p01 = P[:-1, :-1], P[1:, :-1], P[1:, 1:], P[:-1, 1:]
        n00, n10, n11, n01 = d[:-1, :-1], d[1:, :-1], d[1:, 1:], d[:-1, 1:]
        u00, u10, u11, u01 = U[:-1, :-1], U[1:, :-1], U[1:, 1:], U[:-1, 1:]
        # (p00, p01, p11): d_phi x d_theta points outward
        tris = np.concatenate([np.stack((p00, p01, p11), -2).reshape(-1, 3, 3),
                               np.stack((p00, p11, p10), -2).reshape(-1, 3, 3)])
        nrm = np.concatenate([np.stack((n00, n01, n11), -2).reshape(-1, 3, 3),
                              np.stack((n00, n11, n10), -2).reshape(-1, 3, 3)])
        uvs = np.concatenate([np.stack((u00, u01, u11), -2).reshape(-1, 3, 2),
                              np.stack((u00, u11, u10), -2).reshape(-1, 3, 2)])
        e = np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
        keep = e > 1e-12
        self._push(tris[keep], nrm[keep], uvs[keep], tpm, mat, obj)

    def arrays(self):
        return (np.concatenate(self.tris), np.concatenate(self.nrm), np.concatenate(self.uv),
                np.concatenate(self.tpm), np.concatenate(self.mat), np.concatenate(self.obj))


# ------------------------------------------------------------------------------------------
# scene layout

@dataclass
class _Layout:
    room: tuple[float, float, float]
    materials: list[Material] = field(default_factory=list)
    objects: list[dict] = field(default_factory=list)
    lights: list[dict] = field(default_factory=list)
    ambient: float = 0.25
    fill: dict = field(default_factory=dict)
    plan: Optional["_Plan"] = None            # plan-view occupancy: obstacles for the camera
    soup: _Soup = field(default_factory=_Soup)


class _Palette:
    """Creates materials from the texture library, reusing textures sensibly."""

    def __init__(self, lib: tex.TextureLibrary, rng: np.random.Generator, materials: list[Material]):
        self.lib, self.rng, self.materials = lib, rng, materials

    def new(self, category: str, repeat: tuple[float, float], tint_amount: float = 0.12,
            name: str = "", spec: Optional[tex.TextureSpec] = None, tint=None,
            emissive: float = 0.0) -> int:
        rng = self.rng
        if spec is None:
            choices = self.lib.of(category) or self.lib.specs
            spec = choices[int(rng.integers(len(choices)))]
        if tint is None:
            tint = tuple(float(x) for x in np.clip(1.0 + rng.uniform(-tint_amount, tint_amount, 3)
                                                   * np.array([1.0, 0.8, 1.0]), 0.5, 1.3))
        rep = float(rng.uniform(*repeat)) if repeat[1] > 0 else 0.0
        self.materials.append(Material(name=name or f"{category}{len(self.materials)}", texture=spec.name,
                                       tint=tint, repeat_m=rep, emissive=emissive, spec=spec))
        return len(self.materials) - 1

    def pick(self, ids: list[int]) -> int:
        return ids[int(self.rng.integers(len(ids)))]


def _rect_corners(cx, cy, sx, sy, yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    pts = np.array([[-sx / 2, -sy / 2], [sx / 2, -sy / 2], [sx / 2, sy / 2], [-sx / 2, sy / 2]])
    R = np.array([[c, -s], [s, c]])
    return pts @ R.T + np.array([cx, cy])


class _Plan:
    """Plan-view occupancy grid (metres -> cells of PLAN_CELL_M)."""

    def __init__(self, lx: float, ly: float):
        self.lx, self.ly = lx, ly
        self.nx, self.ny = int(math.ceil(lx / PLAN_CELL_M)), int(math.ceil(ly / PLAN_CELL_M))
        self.occ = np.zeros((self.ny, self.nx), np.uint8)        # camera obstacles
        self.keepout = np.zeros((self.ny, self.nx), np.uint8)    # free space kept for doors

    def _inside(self, lo_x, lo_y, hi_x, hi_y) -> bool:
        e = 0.02     # away from the walls (and their skirting boards)
        return lo_x >= e and lo_y >= e and hi_x <= self.lx - e and hi_y <= self.ly - e

    def mask_rect(self, cx, cy, sx, sy, yaw, margin=0.0) -> np.ndarray:
        """Cells covered by a rectangle (grown by `margin`); empty when the rectangle itself
        is not inside the room."""
        m = np.zeros((self.ny, self.nx), np.uint8)
        c = _rect_corners(cx, cy, sx, sy, yaw)
        if not self._inside(*c.min(0), *c.max(0)):
            return m
        pts = _rect_corners(cx, cy, sx + 2 * margin, sy + 2 * margin, yaw) / PLAN_CELL_M - 0.5
        cv2.fillPoly(m, [np.round(pts * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
        return m

    def mask_circle(self, cx, cy, r, margin=0.0) -> np.ndarray:
        m = np.zeros((self.ny, self.nx), np.uint8)
        if not self._inside(cx - r, cy - r, cx + r, cy + r):
            return m
        c = (int(round((cx / PLAN_CELL_M - 0.5) * 16)), int(round((cy / PLAN_CELL_M - 0.5) * 16)))
        cv2.circle(m, c, int(round((r + margin) / PLAN_CELL_M * 16)), 1, -1, lineType=cv2.LINE_8, shift=4)
        return m

    def fits(self, m: np.ndarray, keepout: bool = True) -> bool:
        if m.sum() == 0:
            return False
        busy = self.occ | (self.keepout if keepout else 0)
        return not np.any(busy & m)

    def occupy(self, m: np.ndarray, free_min_m2: float) -> bool:
        """Mark cells `m` occupied unless that leaves the camera's free space (the largest region
        with the planner's clearance) under `free_min_m2`; True when marked."""
        before = self.occ.copy()
        self.occ |= m
        if self.free_component(CAM_CLEARANCE_PLAN_M).sum() * PLAN_CELL_M ** 2 < free_min_m2:
            self.occ = before
            return False
        return True

    def clearance_m(self) -> np.ndarray:
        """Distance (metres) of every cell centre to the nearest obstacle or wall."""
        free = (1 - self.occ).astype(np.uint8)
        free = np.pad(free, 1)          # the border is wall
        d = cv2.distanceTransform(free, cv2.DIST_L2, 5)[1:-1, 1:-1]
        return d * PLAN_CELL_M

    def free_component(self, clearance: float) -> np.ndarray:
        ok = (self.clearance_m() >= clearance).astype(np.uint8)
        n, lab, st, _ = cv2.connectedComponentsWithStats(ok, connectivity=8)
        if n <= 1:
            return np.zeros_like(ok, bool)
        k = 1 + int(np.argmax(st[1:, cv2.CC_STAT_AREA]))
        return lab == k


def _build_layout(rng: np.random.Generator, lib: tex.TextureLibrary,
                  kitchen_rng: Optional[np.random.Generator] = None) -> _Layout:
    """The room: shell, door, furniture, clutter, lights. With `kitchen_rng` the room also gets
    kitchen runs (`kitchen_units`), drawn from that stream alone, so that a room without them is
    the same room draw for draw as before they existed."""
    lx, ly = (float(v) for v in rng.uniform(3.0, 8.0, 2))
    H = float(rng.uniform(2.4, 3.2))
    L = _Layout(room=(lx, ly, H))
    mats = L.materials
    pal = _Palette(lib, rng, mats)
    soup = L.soup
    plan = _Plan(lx, ly)

    # --- palette --------------------------------------------------------------------------
    m_floor = pal.new("floor", (0.6, 1.6), 0.1, "floor")
    m_wall = pal.new("wall", (0.8, 2.0), 0.15, "wall")
    m_wall2 = pal.new("wall", (0.8, 2.0), 0.2, "accent_wall") if rng.random() < 0.5 else m_wall
    m_ceil = pal.new("ceiling", (0.8, 2.0), 0.05, "ceiling")
    m_skirt = pal.new("furniture", (0.5, 1.0), 0.1, "skirting")
    m_furn = [pal.new("furniture", (0.4, 1.2), 0.2, f"furniture{i}") for i in range(int(rng.integers(3, 7)))]
    m_soft = [pal.new("floor" if rng.random() < 0.3 else "furniture", (0.3, 0.8), 0.3, f"soft{i}")
              for i in range(2)]
    m_clut = [pal.new("clutter", (0.0, 0.0), 0.15, f"clutter{i}") for i in range(int(rng.integers(5, 11)))]
    m_clut_tiled = [pal.new("clutter", (0.2, 0.6), 0.2, f"clutter_tiled{i}") for i in range(3)]
    posters = lib.of("poster")
    m_lamp = pal.new("ceiling", (0.0, 0.0), 0.0, "lamp", tint=(1.0, 1.0, 1.0), emissive=2.5)

    objects = L.objects

    def add_obj(kind, **info) -> int:
        objects.append({"id": len(objects), "kind": kind, **{k: _jsonable(v) for k, v in info.items()}})
        return len(objects) - 1

    # --- room shell (normals point into the room) ------------------------------------------
    o_room = add_obj("room", size=[lx, ly, H])
    soup.quad((0, ly, 0), (lx, 0, 0), (0, -ly, 0), (0, 0, 1), m_floor, o_room, mats, tuple(rng.uniform(0, 1, 2)))
    soup.quad((0, 0, H), (lx, 0, 0), (0, ly, 0), (0, 0, -1), m_ceil, o_room, mats, tuple(rng.uniform(0, 1, 2)))
    walls = [  # origin, tangent, inward normal, length
        (np.array([0.0, 0.0]), np.array([1.0, 0.0]), np.array([0.0, 1.0]), lx),
        (np.array([lx, 0.0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), ly),
        (np.array([lx, ly]), np.array([-1.0, 0.0]), np.array([0.0, -1.0]), lx),
        (np.array([0.0, ly]), np.array([0.0, -1.0]), np.array([1.0, 0.0]), ly),
    ]
    accent = int(rng.integers(4))
    for wi, (o, t, n, wl) in enumerate(walls):
        m = m_wall2 if wi == accent else m_wall
        # seen from inside: u along the tangent, v downward
        soup.quad((o[0], o[1], H), (t[0] * wl, t[1] * wl, 0), (0, 0, -H), (n[0], n[1], 0), m, o_room, mats,
                  tuple(rng.uniform(0, 1, 2)))
    # skirting boards
    sk_h, sk_d = float(rng.uniform(0.05, 0.12)), 0.015
    for wi, (o, t, n, wl) in enumerate(walls):
        c = o + t * wl / 2 + n * sk_d / 2
        yaw = math.atan2(t[1], t[0])
        soup.box((c[0], c[1], sk_h / 2), (wl - 2 * sk_d, sk_d, sk_h), yaw, m_skirt, o_room, mats, rng=rng)

    wall_used: list[list[tuple[float, float, float]]] = [[] for _ in walls]   # (s0, s1, top_z)

    def wall_free(wi, s0, s1, z0, z1, gap=0.05):
        for a, b, zb, zt in wall_used[wi]:
            if s0 < b + gap and s1 > a - gap and z0 < zt + gap and z1 > zb - gap:
                return False
        return True

    # --- door -----------------------------------------------------------------------------
    door_specs = lib.of("door")
    if rng.random() < 0.85:
        wi = int(rng.integers(4))
        o, t, n, wl = walls[wi]
        dw, dh = float(rng.uniform(0.8, 0.95)), float(min(rng.uniform(2.0, 2.15), H - 0.2))
        if wl > dw + 0.6:
            s = float(rng.uniform(0.3 + dw / 2, wl - 0.3 - dw / 2))
            spec = door_specs[int(rng.integers(len(door_specs)))] if door_specs else None
            m_door = pal.new("door", (0.0, 0.0), 0.05, "door", spec=spec)
            c = o + t * s + n * 0.02
            od = add_obj("door", wall=wi, center=[c[0], c[1], dh / 2], size=[dw, 0.04, dh])
            soup.box((c[0], c[1], dh / 2), (dw, 0.04, dh), math.atan2(t[1], t[0]), m_furn[0], od, mats,
                     front_mat=m_door, rng=rng)
            wall_used[wi].append((s - dw / 2 - 0.1, s + dw / 2 + 0.1, 0.0, H))
            ko = o + t * s + n * 0.62       # keep 1.2 m in front of the door free of furniture
            plan.keepout |= plan.mask_rect(ko[0], ko[1], dw + 0.3, 1.16, math.atan2(t[1], t[0]))

    # --- furniture against the walls ------------------------------------------------------
    def place_against_wall(kind, width, depth, height, tries=12):
        for _ in range(tries):
            wi = int(rng.integers(4))
            o, t, n, wl = walls[wi]
            if wl < width + 0.1:
                continue
            s = float(rng.uniform(width / 2 + 0.02, wl - width / 2 - 0.02))
            if not wall_free(wi, s - width / 2, s + width / 2, 0.0, height):
                continue
            gap = float(rng.uniform(0.01, 0.05)) + sk_d
            c = o + t * s + n * (gap + depth / 2)
            yaw = math.atan2(t[1], t[0])
            m = plan.mask_rect(c[0], c[1], width, depth, yaw, margin=0.02)
            if not plan.fits(m):
                continue
            plan.occ |= plan.mask_rect(c[0], c[1], width, depth, yaw)
            wall_used[wi].append((s - width / 2, s + width / 2, 0.0, height))
            return wi, c, yaw
        return None

    tops: list[dict] = []   # surfaces clutter can stand on: centre, size, yaw, z
    # the camera's free space (planner clearance) must keep this much area (m^2)
    min_free_area = 0.30 * max((lx - 2 * CAM_CLEARANCE_PLAN_M) * (ly - 2 * CAM_CLEARANCE_PLAN_M), 0.5)

    def fronts(kr, c, yaw, w, d, z0, h, mat, oi):
        """Door fronts with a small handle each across a cabinet's front (local +y)."""
        fx = np.array([math.cos(yaw), math.sin(yaw)])
        fy = np.array([-math.sin(yaw), math.cos(yaw)])
        nf = max(1, int(round(w / kr.uniform(0.4, 0.6))))
        handle = m_clut[int(kr.integers(len(m_clut)))]
        for k in range(nf):
            pw = w / nf - 0.01
            pc = c + fx * (-w / 2 + (k + 0.5) * w / nf) + fy * (d / 2 + 0.008)
            soup.box((pc[0], pc[1], z0 + h / 2), (pw, 0.016, h - 0.02), yaw, mat, oi, mats, rng=kr)
            hc = pc + fy * 0.018
            soup.box((hc[0], hc[1], z0 + h - 0.08), (min(0.14, 0.5 * pw), 0.02, 0.02), yaw, handle, oi, mats, rng=kr)

    def kitchen_units(kr):
        """Kitchen runs along one or two walls, as in the 7-Scenes kitchen: base cabinets with
        door fronts and handles under a worktop (a clutter top twice as dense as others), a tiled
        splashback, wall cabinets above it and sometimes a tall fridge beside the run."""
        kp = _Palette(lib, kr, mats)
        m_top = kp.new("furniture", (0.4, 1.2), 0.2, "worktop")
        m_body, m_front = kp.pick(m_furn), kp.pick(m_furn)
        m_splash = kp.pick(m_clut_tiled)
        want, made = 1 + int(kr.random() < 0.6), 0
        for wi in (int(v) for v in kr.permutation(4)):
            o, t, n, wl = walls[wi]
            if made >= want or wl < 1.7:
                continue
            run = float(kr.uniform(1.4, min(4.0, wl - 0.2)))
            d, h, th = float(kr.uniform(0.55, 0.65)), float(kr.uniform(0.86, 0.92)), float(kr.uniform(0.03, 0.045))
            yaw = math.atan2(t[1], t[0])
            for _ in range(8):
                sc = float(kr.uniform(run / 2 + 0.02, wl - run / 2 - 0.02))
                if not wall_free(wi, sc - run / 2, sc + run / 2, 0.0, 2.3):
                    continue
                c = o + t * sc + n * (sk_d + 0.01 + d / 2)
                wc = c + n * 0.015                                  # the worktop overhangs the fronts
                if not plan.fits(plan.mask_rect(wc[0], wc[1], run, d + 0.03, yaw, margin=0.02)):
                    continue
                if plan.occupy(plan.mask_rect(wc[0], wc[1], run, d + 0.03, yaw), min_free_area):
                    break
            else:
                continue
            made += 1
            oi = add_obj("kitchen_run", wall=wi, center=[c[0], c[1], h / 2], size=[run, d, h], yaw=yaw)
            hb = h - th
            soup.box((c[0], c[1], hb / 2), (run, d, hb), yaw, m_body, oi, mats, rng=kr)
            fronts(kr, c, yaw, run, d, 0.08, hb - 0.08, m_front, oi)
            soup.box((wc[0], wc[1], h - th / 2), (run + 0.02, d + 0.03, th), yaw, m_top, oi, mats, bottom=True, rng=kr)
            tops.append({"c": wc, "size": (run + 0.02, d + 0.03), "yaw": yaw, "z": h, "dense": True})
            top_z = h + 0.6
            z_up = h + float(kr.uniform(0.5, 0.6))
            hu = min(float(kr.uniform(0.6, 0.8)), H - 0.05 - z_up)
            if kr.random() < 0.75 and hu > 0.35:
                du = float(kr.uniform(0.3, 0.36))
                ru = run * float(kr.uniform(0.6, 1.0))
                su = sc + float(kr.uniform(-(run - ru) / 2, (run - ru) / 2))
                uc = o + t * su + n * (0.01 + du / 2)
                ou = add_obj("wall_cabinet", wall=wi, center=[uc[0], uc[1], z_up + hu / 2], size=[ru, du, hu], yaw=yaw)
                soup.box((uc[0], uc[1], z_up + hu / 2), (ru, du, hu), yaw, m_body, ou, mats, bottom=True, rng=kr)
                fronts(kr, uc, yaw, ru, du, z_up, hu, m_front, ou)
                top_z = z_up + hu
            bc = o + t * sc + n * 0.006
            ob = add_obj("splashback", wall=wi, center=[bc[0], bc[1], h + 0.3], size=[run, 0.01, 0.6], yaw=yaw)
            soup.box((bc[0], bc[1], h + 0.25), (run, 0.01, 0.5), yaw, m_splash, ob, mats, rng=kr)
            wall_used[wi].append((sc - run / 2, sc + run / 2, 0.0, top_z))
            if kr.random() < 0.6:                                   # a fridge at one end of the run
                wf, df = float(kr.uniform(0.55, 0.7)), float(kr.uniform(0.6, 0.7))
                hf = float(kr.uniform(1.7, min(1.95, H - 0.2)))
                for side in kr.permutation([-1, 1]):
                    sf = sc + side * (run / 2 + 0.06 + wf / 2)
                    if not (wf / 2 < sf < wl - wf / 2) or not wall_free(wi, sf - wf / 2, sf + wf / 2, 0.0, hf):
                        continue
                    fc = o + t * sf + n * (sk_d + 0.01 + df / 2)
                    if not plan.fits(plan.mask_rect(fc[0], fc[1], wf, df, yaw, margin=0.02)) or \
                            not plan.occupy(plan.mask_rect(fc[0], fc[1], wf, df, yaw), min_free_area):
                        continue
                    of = add_obj("fridge", wall=wi, center=[fc[0], fc[1], hf / 2], size=[wf, df, hf], yaw=yaw)
                    soup.box((fc[0], fc[1], hf / 2), (wf, df, hf), yaw, m_body, of, mats, rng=kr)
                    fronts(kr, fc, yaw, wf, df, 0.02, hf - 0.04, m_front, of)
                    wall_used[wi].append((sf - wf / 2, sf + wf / 2, 0.0, hf))
                    break

    if kitchen_rng is not None:
        kitchen_units(kitchen_rng)

    n_wall_items = int(rng.integers(3, 5 + int((lx + ly) / 2.0)))
    for _ in range(n_wall_items):
        r = rng.random()
        if r < 0.35:   # cabinet / chest of drawers
            w, d, h = rng.uniform(0.5, 1.6), rng.uniform(0.35, 0.6), rng.uniform(0.45, 1.1)
            got = place_against_wall("cabinet", w, d, h)
            if got:
                wi, c, yaw = got
                oi = add_obj("cabinet", center=[c[0], c[1], h / 2], size=[w, d, h], yaw=yaw)
                fm = pal.pick(m_furn)
                soup.box((c[0], c[1], h / 2), (w, d, h), yaw, fm, oi, mats, rng=rng)
                # door/drawer fronts: thin panels on the front
                nf = int(rng.integers(1, 4))
                fmat = pal.pick(m_furn)
                fy = np.array([-math.sin(yaw), math.cos(yaw)])
                fx = np.array([math.cos(yaw), math.sin(yaw)])
                for k in range(nf):
                    pw = (w - 0.04) / nf - 0.01
                    px = -w / 2 + 0.02 + (k + 0.5) * (w - 0.04) / nf
                    pc = c + fx * px + fy * (d / 2 + 0.008)
                    soup.box((pc[0], pc[1], h / 2 + 0.01), (pw, 0.016, h - 0.08), yaw, fmat, oi, mats, rng=rng)
                tops.append({"c": c, "size": (w, d), "yaw": yaw, "z": h})
        elif r < 0.6:  # open shelf with books
            w, d, h = rng.uniform(0.6, 1.4), rng.uniform(0.25, 0.45), rng.uniform(1.2, min(2.2, H - 0.25))
            got = place_against_wall("shelf", w, d, h)
            if got:
                wi, c, yaw = got
                oi = add_obj("shelf", center=[c[0], c[1], h / 2], size=[w, d, h], yaw=yaw)
                _shelf(soup, mats, pal, rng, c, w, d, h, yaw, pal.pick(m_furn), m_clut + m_clut_tiled, oi)
                tops.append({"c": c, "size": (w, d), "yaw": yaw, "z": h})
        elif r < 0.8:  # sofa / bed
            w, d = rng.uniform(1.4, 2.2), rng.uniform(0.8, 1.0)
            got = place_against_wall("sofa", w, d, 0.85)
            if got:
                wi, c, yaw = got
                oi = add_obj("sofa", center=[c[0], c[1], 0.4], size=[w, d, 0.85], yaw=yaw)
                sm = pal.pick(m_soft)
                fy = np.array([-math.sin(yaw), math.cos(yaw)])
                fx = np.array([math.cos(yaw), math.sin(yaw)])
                seat_h = float(rng.uniform(0.38, 0.48))
                soup.box((c[0], c[1], seat_h / 2), (w, d, seat_h), yaw, sm, oi, mats, rng=rng)
                bc = c - fy * (d / 2 - 0.1)
                soup.box((bc[0], bc[1], (0.85 + seat_h) / 2), (w, 0.2, 0.85 - seat_h), yaw, sm, oi, mats, rng=rng)
                for sgn in (-1, 1):
                    ac = c + fx * sgn * (w / 2 - 0.09) + fy * 0.1
                    soup.box((ac[0], ac[1], seat_h + 0.1), (0.18, d - 0.2, 0.2), yaw, sm, oi, mats, rng=rng)
                for k in range(int(rng.integers(0, 3))):   # cushions
                    cc = c + fx * rng.uniform(-w / 3, w / 3) - fy * (d / 2 - 0.3)
                    soup.box((cc[0], cc[1], seat_h + 0.18), (0.4, 0.14, 0.36), yaw + rng.uniform(-0.2, 0.2),
                             pal.pick(m_clut_tiled), oi, mats, rng=rng)
        else:          # wardrobe: a tall box with a different front
            w, d, h = rng.uniform(0.8, 1.6), rng.uniform(0.5, 0.65), rng.uniform(1.8, min(2.3, H - 0.15))
            got = place_against_wall("wardrobe", w, d, h)
            if got:
                wi, c, yaw = got
                oi = add_obj("wardrobe", center=[c[0], c[1], h / 2], size=[w, d, h], yaw=yaw)
                soup.box((c[0], c[1], h / 2), (w, d, h), yaw, pal.pick(m_furn), oi, mats, rng=rng,
                         front_mat=pal.pick(m_furn))

    # --- wall decorations: posters, paintings, windows ------------------------------------
    for _ in range(int(rng.integers(1, 3 + int((lx + ly) / 3)))):
        wi = int(rng.integers(4))
        o, t, n, wl = walls[wi]
        if not posters:
            break
        spec = posters[int(rng.integers(len(posters)))]
        is_window = "sky" in spec.name.lower() or "cloudy" in spec.name.lower()
        pw = float(rng.uniform(0.9, 1.6) if is_window else rng.uniform(0.35, 1.1))
        aspect = _spec_aspect(spec)
        ph = float(np.clip(pw / aspect, 0.3, 1.4))
        if wl < pw + 0.3:
            continue
        s = float(rng.uniform(pw / 2 + 0.1, wl - pw / 2 - 0.1))
        z_lo, z_hi = max(1.2, ph / 2 + 0.9), max(1.25, min(H - ph / 2 - 0.2, 1.9))
        if z_lo > z_hi:                 # too tall for this room's wall: try another picture
            continue
        zc = float(rng.uniform(z_lo, z_hi))
        if not wall_free(wi, s - pw / 2, s + pw / 2, zc - ph / 2, zc + ph / 2):
            continue
        dep = 0.03 if not is_window else 0.06
        mp = pal.new("poster", (0.0, 0.0), 0.04, "window" if is_window else "poster", spec=spec,
                     emissive=1.6 if is_window else 0.0)
        c = o + t * s + n * (dep / 2 + 0.002)
        oi = add_obj("window" if is_window else "poster", wall=wi, center=[c[0], c[1], zc], size=[pw, dep, ph],
                     texture=spec.name)
        soup.box((c[0], c[1], zc), (pw, dep, ph), math.atan2(t[1], t[0]), m_skirt, oi, mats, front_mat=mp, rng=rng)
        wall_used[wi].append((s - pw / 2, s + pw / 2, zc - ph / 2, zc + ph / 2))

    # --- free-standing furniture ----------------------------------------------------------
    area = lx * ly

    def try_place(mask_fn, tries=15):
        for _ in range(tries):
            x = float(rng.uniform(0.3, lx - 0.3))
            y = float(rng.uniform(0.3, ly - 0.3))
            m_full, m_margin, extra = mask_fn(x, y)
            if m_full is None or not m_full.any() or not plan.fits(m_margin):
                continue
            if not plan.occupy(m_full, min_free_area):
                continue
            return x, y, extra
        return None

    n_free = int(rng.integers(1, 2 + int(area / 7)))
    for _ in range(n_free):
        r = rng.random()
        yaw = float(rng.uniform(-math.pi, math.pi)) if rng.random() < 0.5 else float(rng.integers(4)) * math.pi / 2
        if r < 0.35:   # table with legs (+ chairs)
            w, d = float(rng.uniform(0.8, 1.8)), float(rng.uniform(0.6, 1.0))
            got = try_place(lambda x, y: (plan.mask_rect(x, y, w, d, yaw), plan.mask_rect(x, y, w, d, yaw, 0.3), None))
            if not got:
                continue
            x, y, _ = got
            h = float(rng.uniform(0.7, 0.78))
            th = float(rng.uniform(0.025, 0.05))
            oi = add_obj("table", center=[x, y, h / 2], size=[w, d, h], yaw=yaw)
            fm = pal.pick(m_furn)
            soup.box((x, y, h - th / 2), (w, d, th), yaw, fm, oi, mats, bottom=True, rng=rng)
            lw = float(rng.uniform(0.04, 0.07))
            fx = np.array([math.cos(yaw), math.sin(yaw)])
            fy = np.array([-math.sin(yaw), math.cos(yaw)])
            lm = pal.pick(m_furn)
            for sx in (-1, 1):
                for sy in (-1, 1):
                    lc = np.array([x, y]) + fx * sx * (w / 2 - lw) + fy * sy * (d / 2 - lw)
                    soup.box((lc[0], lc[1], (h - th) / 2), (lw, lw, h - th), yaw, lm, oi, mats, rng=rng)
            tops.append({"c": np.array([x, y]), "size": (w, d), "yaw": yaw, "z": h})
            # chairs around it
            for k in range(int(rng.integers(0, 3))):
                side = int(rng.integers(4))
                ang = yaw + side * math.pi / 2
                dist = (d if side % 2 == 0 else w) / 2 + 0.3
                cc = np.array([x, y]) + np.array([math.sin(ang), -math.cos(ang)]) * dist
                m_c = plan.mask_rect(cc[0], cc[1], 0.45, 0.45, ang)
                if not plan.fits(m_c):
                    continue
                if not plan.occupy(m_c, min_free_area):
                    continue
                ci = add_obj("chair", center=[cc[0], cc[1], 0.45], size=[0.45, 0.45, 0.9], yaw=ang)
                _chair(soup, mats, rng, cc, ang, pal.pick(m_furn), ci)
        elif r < 0.5:  # round table
            rad = float(rng.uniform(0.35, 0.6))
            got = try_place(lambda x, y: (plan.mask_circle(x, y, rad), plan.mask_circle(x, y, rad, 0.3), None))
            if not got:
                continue
            x, y, _ = got
            h = float(rng.uniform(0.7, 0.76))
            oi = add_obj("round_table", center=[x, y, h / 2], radius=rad, height=h)
            fm = pal.pick(m_furn)
            soup.cylinder((x, y, h - 0.035), rad, 0.035, fm, oi, mats, bottom=True)
            soup.cylinder((x, y, 0.0), 0.04, h - 0.035, pal.pick(m_furn), oi, mats, top=False)
            soup.cylinder((x, y, 0.0), rad * 0.55, 0.03, pal.pick(m_furn), oi, mats)
            tops.append({"c": np.array([x, y]), "size": (rad * 1.3, rad * 1.3), "yaw": 0.0, "z": h})
        elif r < 0.65:  # pillar
            rad = float(rng.uniform(0.12, 0.3))
            got = try_place(lambda x, y: (plan.mask_circle(x, y, rad), plan.mask_circle(x, y, rad, 0.5), None))
            if not got:
                continue
            x, y, _ = got
            oi = add_obj("pillar", center=[x, y, H / 2], radius=rad, height=H)
            soup.cylinder((x, y, 0.0), rad, H, pal.new("wall", (0.6, 1.5), 0.1, "pillar"), oi, mats, top=False)
        elif r < 0.8:  # plant pot / bin / floor lamp
            rad = float(rng.uniform(0.12, 0.3))
            got = try_place(lambda x, y: (plan.mask_circle(x, y, rad), plan.mask_circle(x, y, rad, 0.2), None))
            if not got:
                continue
            x, y, _ = got
            h = float(rng.uniform(0.3, 0.7))
            oi = add_obj("pot", center=[x, y, h / 2], radius=rad, height=h)
            soup.cylinder((x, y, 0.0), rad, h, pal.pick(m_clut + m_furn), oi, mats)
            if rng.random() < 0.6:
                soup.sphere((x, y, h + rad * 0.8), rad * 1.1, pal.pick(m_soft + m_clut_tiled), oi, mats)
        else:          # low box: ottoman / crate / coffee table
            w, d, h = float(rng.uniform(0.4, 1.0)), float(rng.uniform(0.4, 0.8)), float(rng.uniform(0.3, 0.6))
            got = try_place(lambda x, y: (plan.mask_rect(x, y, w, d, yaw), plan.mask_rect(x, y, w, d, yaw, 0.25), None))
            if not got:
                continue
            x, y, _ = got
            oi = add_obj("low_box", center=[x, y, h / 2], size=[w, d, h], yaw=yaw)
            soup.box((x, y, h / 2), (w, d, h), yaw, pal.pick(m_furn + m_soft + m_clut_tiled), oi, mats, rng=rng)
            tops.append({"c": np.array([x, y]), "size": (w, d), "yaw": yaw, "z": h})

    # --- clutter on tops and on the floor --------------------------------------------------
    for top in tops:
        k = int(rng.integers(0, 2 + int(top["size"][0] * top["size"][1] * (12 if top.get("dense") else 6))))
        placed: list[tuple[float, float, float]] = []
        for _ in range(k):
            _clutter_item(soup, mats, pal, rng, top, m_clut, m_clut_tiled, placed, add_obj)
    n_floor = int(rng.integers(0, 2 + int(area / 8)))
    for _ in range(n_floor):
        s = float(rng.uniform(0.15, 0.45))
        kind = int(rng.integers(3))
        yaw = float(rng.uniform(-math.pi, math.pi))
        if kind == 2:
            got = try_place(lambda x, y: (plan.mask_circle(x, y, s / 2), plan.mask_circle(x, y, s / 2, 0.05), None), 6)
        else:
            got = try_place(lambda x, y: (plan.mask_rect(x, y, s, s * 0.8, yaw),
                                          plan.mask_rect(x, y, s, s * 0.8, yaw, 0.05), None), 6)
        if not got:
            continue
        x, y, _ = got
        m = pal.pick(m_clut + m_clut_tiled)
        if kind == 0:
            hh = float(s * rng.uniform(0.5, 1.2))
            oi = add_obj("floor_box", center=[x, y, hh / 2], size=[s, s * 0.8, hh], yaw=yaw)
            soup.box((x, y, hh / 2), (s, s * 0.8, hh), yaw, m, oi, mats, rng=rng)
        elif kind == 1:
            hh = float(s * rng.uniform(0.8, 2.0))
            oi = add_obj("floor_cylinder", center=[x, y, hh / 2], radius=s * 0.4, height=hh)
            soup.cylinder((x, y, 0.0), s * 0.4, hh, m, oi, mats)
        else:
            oi = add_obj("ball", center=[x, y, s / 2], radius=s / 2)
            soup.sphere((x, y, s / 2), s / 2, m, oi, mats)

    # --- lights (with visible ceiling lamps) ----------------------------------------------
    n_lights = int(rng.integers(1, 4))
    total = float(rng.uniform(2.0, 4.0)) * (area / 20.0) ** 0.5
    occ_all = plan.occ.copy()
    for li in range(n_lights):
        for _ in range(20):
            x, y = float(rng.uniform(0.6, lx - 0.6)), float(rng.uniform(0.6, ly - 0.6))
            ix, iy = min(int(x / PLAN_CELL_M), plan.nx - 1), min(int(y / PLAN_CELL_M), plan.ny - 1)
            if not occ_all[iy, ix]:
                break
        rad = float(rng.uniform(0.12, 0.25))
        oi = add_obj("ceiling_lamp", center=[x, y, H - 0.015], radius=rad)
        soup.cylinder((x, y, H - 0.03), rad, 0.03, m_lamp, oi, mats, top=False, bottom=True)
        warm = float(rng.uniform(-1, 1))
        L.lights.append({"type": "point", "position": [x, y, H - 0.15],
                         "intensity": total / n_lights * float(rng.uniform(0.6, 1.4)),
                         "colour": [1.0 + 0.08 * warm, 1.0, 1.0 - 0.1 * warm]})
    L.ambient = float(rng.uniform(0.08, 0.22))
    fd = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-1.5, -0.3)])
    L.fill = {"direction": (fd / np.linalg.norm(fd)).tolist(), "intensity": float(rng.uniform(0.1, 0.35))}
    L.plan = plan
    return L


def _spec_aspect(spec: tex.TextureSpec) -> float:
    if spec.path is not None:
        img = cv2.imread(str(spec.path), cv2.IMREAD_REDUCED_COLOR_4)
        if img is not None:
            spec.aspect_wh = img.shape[1] / img.shape[0]
    return float(np.clip(spec.aspect_wh, 0.4, 2.5))


def _shelf(soup, mats, pal, rng, c, w, d, h, yaw, fm, book_mats, oi):
    fx = np.array([math.cos(yaw), math.sin(yaw)])
    fy = np.array([-math.sin(yaw), math.cos(yaw)])
    t = 0.02
    for sgn in (-1, 1):   # sides
        sc = c + fx * sgn * (w / 2 - t / 2)
        soup.box((sc[0], sc[1], h / 2), (t, d, h), yaw, fm, oi, mats, rng=rng)
    bc = c - fy * (d / 2 - t / 2)    # back
    soup.box((bc[0], bc[1], h / 2), (w - 2 * t, t, h), yaw, fm, oi, mats, rng=rng)
    nb = max(2, int(h / rng.uniform(0.3, 0.45)))
    zs = np.linspace(0.05, h - t / 2, nb + 1)
    for z in zs:
        soup.box((c[0], c[1], z), (w - 2 * t, d - t, t), yaw, fm, oi, mats, bottom=True, rng=rng)
    inner_w = w - 2 * t
    for z0, z1 in zip(zs[:-1], zs[1:]):
        space = z1 - z0 - t - 0.02
        if space < 0.1:
            continue
        s = -inner_w / 2 + 0.01
        while s < inner_w / 2 - 0.05:
            if rng.random() < 0.15:   # a gap
                s += float(rng.uniform(0.05, 0.2))
                continue
            bw = float(rng.uniform(0.02, 0.07))
            if s + bw > inner_w / 2 - 0.01:
                break
            bh = float(rng.uniform(0.6, 0.98) * space)
            bd = float(rng.uniform(0.6, 0.95) * (d - t - 0.02))
            pc = c + fx * (s + bw / 2) + fy * (-(d / 2 - t) + bd / 2 + 0.005)
            soup.box((pc[0], pc[1], z0 + t / 2 + bh / 2 + 0.001), (bw, bd, bh), yaw,
                     book_mats[int(rng.integers(len(book_mats)))], oi, mats, rng=rng)
            s += bw + 0.002


def _chair(soup, mats, rng, c, yaw, fm, oi):
    fx = np.array([math.cos(yaw), math.sin(yaw)])
    fy = np.array([-math.sin(yaw), math.cos(yaw)])
    sh, ss, lw = 0.45, 0.42, 0.035
    soup.box((c[0], c[1], sh - 0.02), (ss, ss, 0.04), yaw, fm, oi, mats, bottom=True, rng=rng)
    for sx in (-1, 1):
        for sy in (-1, 1):
            lc = c + fx * sx * (ss / 2 - lw) + fy * sy * (ss / 2 - lw)
            soup.box((lc[0], lc[1], (sh - 0.04) / 2), (lw, lw, sh - 0.04), yaw, fm, oi, mats, rng=rng)
    bc = c - fy * (ss / 2 - 0.015)   # back rest on the side away from the table (local +y faces it)
    soup.box((bc[0], bc[1], sh + 0.22), (ss, 0.03, 0.4), yaw, fm, oi, mats, rng=rng)


def _clutter_item(soup, mats, pal, rng, top, m_clut, m_tiled, placed, add_obj):
    w, d = top["size"]
    yaw = top["yaw"]
    fx = np.array([math.cos(yaw), math.sin(yaw)])
    fy = np.array([-math.sin(yaw), math.cos(yaw)])
    s = float(rng.uniform(0.05, min(0.35, 0.6 * min(w, d))))
    for _ in range(6):
        px, py = rng.uniform(-w / 2 + s / 2 + 0.02, w / 2 - s / 2 - 0.02), rng.uniform(-d / 2 + s / 2 + 0.02, d / 2 - s / 2 - 0.02)
        if all(math.hypot(px - qx, py - qy) > (s + qs) / 2 + 0.01 for qx, qy, qs in placed):
            break
    else:
        return
    placed.append((px, py, s))
    c = top["c"] + fx * px + fy * py
    z = top["z"] + 0.0005
    kind = int(rng.integers(4))
    m = pal.pick(m_clut + m_tiled)
    if kind == 0:
        hh = float(s * rng.uniform(0.3, 1.5))
        oi = add_obj("box", center=[c[0], c[1], z + hh / 2], size=[s, s * 0.7, hh])
        soup.box((c[0], c[1], z + hh / 2), (s, s * 0.7, hh), yaw + rng.uniform(-0.5, 0.5), m, oi, mats, rng=rng)
    elif kind == 1:
        hh = float(s * rng.uniform(0.8, 2.5))
        oi = add_obj("cylinder", center=[c[0], c[1], z + hh / 2], radius=s * 0.35, height=hh)
        soup.cylinder((c[0], c[1], z), s * 0.35, hh, m, oi, mats)
    elif kind == 2:
        oi = add_obj("sphere", center=[c[0], c[1], z + s * 0.4], radius=s * 0.4)
        soup.sphere((c[0], c[1], z + s * 0.4), s * 0.4, m, oi, mats)
    else:   # a stack of flat boxes (books / magazines)
        oi = add_obj("stack", center=[c[0], c[1], z], size=[s, s * 0.75])
        zz = z
        for _ in range(int(rng.integers(1, 5))):
            hh = float(rng.uniform(0.01, 0.05))
            soup.box((c[0], c[1], zz + hh / 2), (s * rng.uniform(0.8, 1.0), s * 0.75 * rng.uniform(0.8, 1.0), hh),
                     yaw + rng.uniform(-0.3, 0.3), pal.pick(m_clut + m_tiled), oi, mats, rng=rng)
            zz += hh


def _jsonable(v):
    if isinstance(v, np.ndarray):
        return [float(x) for x in v.reshape(-1)]
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (np.floating, float)):
        return round(float(v), 5)
    if isinstance(v, (np.integer,)):
        return int(v)
    return v


# ------------------------------------------------------------------------------------------
# the renderer

def bake_points(tris_t33: np.ndarray, nrm_t33: np.ndarray, inset: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The vertices that light baking evaluates: (unit normals V x 3, the vertex of each
    triangle corner T*3, the rays' start points V x 3, metres). A vertex is a distinct
    (position, normal) pair, so a room corner is three vertices, one per surface.

    Starts lie `BAKE_LIFT_M` along the normal. A vertex on an edge where its surface meets
    another (a wall on the floor, a cabinet's side on the floor) is then still on the other
    surface, which the ray cast hits at t = 0: no ambient and no direct light, a dark crease
    along every such edge (20 % of seed 5's vertices; generators 1.0 and 1.1). `inset` (1.2)
    also moves the start as far again towards the centroids of the vertex's own triangles,
    within its surface, which keeps it off every neighbouring surface; inside a face it only
    shifts the start sideways."""
    P = tris_t33.reshape(-1, 3)
    N = nrm_t33.reshape(-1, 3)
    N = N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
    key = np.concatenate([np.round(P * 1e4), np.round(N * 1e3)], axis=1).astype(np.int64)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    first = np.zeros(len(uniq), np.int64)
    first[inv[::-1]] = np.arange(len(inv))[::-1]
    p, n = P[first], N[first]
    origin = p + n * BAKE_LIFT_M
    if inset:
        to_centroid = np.repeat(tris_t33.mean(axis=1), 3, axis=0) - P      # per corner
        inward = np.stack([np.bincount(inv, weights=to_centroid[:, a], minlength=len(p)) for a in range(3)], 1)
        inward -= n * np.einsum("ij,ij->i", inward, n)[:, None]
        norm = np.linalg.norm(inward, axis=1, keepdims=True)
        origin = origin + np.where(norm > 1e-9, inward / np.maximum(norm, 1e-12), 0.0) * BAKE_LIFT_M
    return n, inv, origin


class _Renderer:
    """Ray-casting renderer of one scene at one image size. Not thread-safe."""

    def __init__(self, layout: _Layout, size_wh: tuple[int, int], K_33: np.ndarray,
                 rng: np.random.Generator, noise: bool, raycaster: str = "open3d", inset_bake: bool = False):
        self.layout = layout
        self.inset_bake = inset_bake
        self.w, self.h = size_wh
        self.K = K_33
        tris, nrm, uv, tpm, mat, obj = layout.soup.arrays()
        self.n_tris = len(tris)
        self.tris, self.tri_mat, self.tri_obj = tris, mat, obj
        verts = tris.reshape(-1, 3).astype(np.float32)
        idx = np.arange(len(verts), dtype=np.uint32).reshape(-1, 3)
        self.scene = _raycasting_scene(raycaster)
        self.scene.add_triangles(verts, idx)
        self.irr = self._bake(tris, nrm, mat)                                # (T,3) per corner
        self.atlas, self.level_base, mean_rgb = _build_atlas(layout.materials)
        for m, c in zip(layout.materials, mean_rgb):
            m.mean_rgb = tuple(float(x) for x in c)
        # per-triangle columns (float32, contiguous each): corner-0 value and the differences
        # to corners 1 and 2 of u, v (texture repeats) and E (irradiance); material*levels;
        # log2 texels per metre
        cols = {
            "u0": uv[:, 0, 0], "du1": uv[:, 1, 0] - uv[:, 0, 0], "du2": uv[:, 2, 0] - uv[:, 0, 0],
            "v0": uv[:, 0, 1], "dv1": uv[:, 1, 1] - uv[:, 0, 1], "dv2": uv[:, 2, 1] - uv[:, 0, 1],
            "e0": self.irr[:, 0], "de1": self.irr[:, 1] - self.irr[:, 0], "de2": self.irr[:, 2] - self.irr[:, 0],
            "lt": np.log2(np.maximum(tpm, 1e-6)),
        }
        self.cols = {k: np.ascontiguousarray(v, np.float32) for k, v in cols.items()}
        self.col_mat = np.ascontiguousarray(mat * MIP_LEVELS, np.int32)
        # mirrored-repeat lookup tables: texel column / row offset per (level, position mod 2*TILE)
        m = np.arange(2 * TILE)
        mir = np.where(m < TILE, m, 2 * TILE - 1 - m)
        self.lut_col = np.concatenate([mir >> l for l in range(MIP_LEVELS)]).astype(np.int32)
        self.lut_row = np.concatenate([(mir >> l) << (LOG2_TILE - l) for l in range(MIP_LEVELS)]).astype(np.int32)
        # camera rays with z = 1 in the camera frame: t_hit is z-depth
        self.xs, self.ys = _ray_grid(K_33, size_wh)
        u, v = np.meshgrid(self.xs.astype(np.float64), self.ys.astype(np.float64))
        self.inv_dnorm = (1.0 / np.sqrt(u * u + v * v + 1.0)).astype(np.float32)
        # the ray buffer is filled in place (Open3D's tensor shares its memory)
        self.rays = np.zeros((self.h, self.w, 6), np.float32)
        self._buf: dict[str, np.ndarray] = {}
        # camera model
        self.noise = noise
        self.rng = rng
        rr = (u * u + v * v)
        vig_k = float(rng.uniform(0.15, 0.35))
        self.vignette = (1.0 / (1.0 + vig_k * rr) ** 2).reshape(-1).astype(np.float32)
        self.key = float(rng.uniform(0.5, 0.7))     # auto-exposure target (linear)
        self.exposure = None
        self.exp_drift = 0.0
        self.wb = np.ones(3)
        lc = np.mean([l["colour"] for l in layout.lights], axis=0) if layout.lights else np.ones(3)
        self.light_tint = lc / lc.mean()
        self.gamma = 1.0
        self.noise_bank = None
        if noise:
            sigma = float(rng.uniform(1.0, 3.5))
            pad = 16
            self.noise_bank = np.rint(rng.standard_normal((2, self.h + pad, self.w + pad, 3), dtype=np.float32)
                                      * sigma).astype(np.int16)
            self.gamma = float(rng.uniform(0.9, 1.1))
            self.noise_sigma = sigma
        self.blur_sigma = float(rng.uniform(0.4, 0.8))

    # ---- light baking ------------------------------------------------------------------
    def _bake(self, tris, nrm, mat) -> np.ndarray:
        """Irradiance (scalar, linear) at every triangle corner: ambient x AO + shadowed point
        lights + an unshadowed fill light; emissive materials get their constant."""
        L = self.layout
        n, inv, origin = bake_points(tris, nrm, self.inset_bake)
        V = len(n)
        # ambient occlusion: fixed cosine-weighted hemisphere set, distance-weighted
        k = 24
        i = np.arange(k) + 0.5
        r = np.sqrt(i / k)
        phi = i * math.pi * (3 - math.sqrt(5))
        local = np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(1 - r * r)], -1)
        helper = np.where(np.abs(n[:, 2:3]) < 0.9, np.array([[0, 0, 1.0]]), np.array([[1.0, 0, 0]]))
        t1 = np.cross(n, helper)
        t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
        t2 = np.cross(n, t1)
        ao = np.zeros(V)
        ao_r = 0.7
        for j in range(k):
            d = local[j, 0] * t1 + local[j, 1] * t2 + local[j, 2] * n
            rays = np.concatenate([origin, d], 1).astype(np.float32)
            th = self.scene.cast_rays(rays)["t_hit"]
            ao += np.clip(th / ao_r, 0, 1)
        ao /= k
        E = L.ambient * (0.25 + 0.75 * ao)
        for light in L.lights:
            lp = np.asarray(light["position"], np.float64)
            dv = lp - origin
            dist = np.linalg.norm(dv, axis=1)
            dirn = dv / dist[:, None]
            cos = np.einsum("ij,ij->i", n, dirn)
            rays = np.concatenate([origin, dirn], 1).astype(np.float32)
            th = self.scene.cast_rays(rays)["t_hit"]
            vis = (th >= dist - 2e-3).astype(np.float64)
            E += light["intensity"] * np.clip(cos, 0, None) * vis / (dist ** 2 + 0.3)
        fd = -np.asarray(L.fill["direction"])
        E += L.fill["intensity"] * (0.5 + 0.5 * np.clip(n @ fd, -1, 1)) * (0.4 + 0.6 * ao)
        E_corner = E[inv].reshape(-1, 3)
        emis = np.array([m.emissive for m in L.materials])[mat]
        E_corner[emis > 0] = emis[emis > 0][:, None]
        self.ao_mean = float(ao.mean())
        return E_corner.astype(np.float32)

    # ---- rendering ---------------------------------------------------------------------
    def _b(self, name: str, shape, dtype) -> np.ndarray:
        """A persistent scratch buffer (fresh memory is slow to touch; reuse it)."""
        b = self._buf.get(name)
        if b is None or b.shape != tuple(shape) or b.dtype != dtype:
            b = self._buf[name] = np.empty(shape, dtype)
        return b

    def cast(self, world_T_cam: np.ndarray) -> dict:
        """Ray cast of the full image at a pose (rays with camera-frame z = 1, so t_hit is
        z-depth). Returns numpy views: t_hit (N,), pid (N,) uint32, bary (N,2), normals
        (N,3), and the pose."""
        scratch = [self._b(f"ray{c}", (self.h, self.w), np.float32) for c in range(6)]
        _fill_rays(self.rays, world_T_cam, self.xs, self.ys, scratch)
        ans = self.scene.cast_rays(self.rays)
        return {"t_hit": ans["t_hit"].reshape(-1), "pid": ans["primitive_ids"].reshape(-1),
                "bary": ans["primitive_uvs"].reshape(-1, 2),
                "normals": ans["primitive_normals"].reshape(-1, 3), "pose": world_T_cam}

    def render(self, world_T_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """RGB uint8 (H,W,3) and z-depth float32 metres (H,W; 0 = no hit) at a pose
        (world_T_cam, OpenCV axes)."""
        return self.shade(self.cast(world_T_cam))

    def shade(self, ans: dict) -> tuple[np.ndarray, np.ndarray]:
        """Colour image and depth from a `cast` result (main thread only: advances the
        camera model's state and random stream)."""
        h, w = self.h, self.w
        N = h * w
        f32, i32 = np.float32, np.int32
        t_hit = ans["t_hit"]
        hit = np.isfinite(t_hit)
        all_hit = bool(hit.all())
        depth = np.where(hit, t_hit, f32(0)) if not all_hit else t_hit.copy()
        pid = self._b("pid", (N,), np.intp)
        np.copyto(pid, ans["pid"], casting="unsafe")
        if not all_hit:
            pid[~hit] = 0
        bary = ans["bary"]
        a = self._b("a", (N,), f32)
        b = self._b("b", (N,), f32)
        np.copyto(a, bary[:, 0])
        np.copyto(b, bary[:, 1])
        tmp = self._b("tmp", (N,), f32)

        def interp(k0, k1, k2, out):
            np.take(self.cols[k0], pid, out=out, mode="clip")
            np.take(self.cols[k1], pid, out=tmp, mode="clip")
            np.multiply(tmp, a, out=tmp)
            np.add(out, tmp, out=out)
            np.take(self.cols[k2], pid, out=tmp, mode="clip")
            np.multiply(tmp, b, out=tmp)
            np.add(out, tmp, out=out)
            return out

        U = interp("u0", "du1", "du2", self._b("U", (N,), f32))
        V = interp("v0", "dv1", "dv2", self._b("V", (N,), f32))
        E = interp("e0", "de1", "de2", self._b("E", (N,), f32))
        # mip level from the pixel footprint z / (f cos) in texels, at half resolution
        nrm = ans["normals"].reshape(h, w, 3)[::2, ::2]
        R = np.asarray(ans["pose"][:3, :3], np.float32)
        xs2, ys2 = self.xs[None, ::2], self.ys[::2, None]
        cos = nrm[..., 0] * (R[0, 0] * xs2 + R[0, 1] * ys2 + R[0, 2])      # n . (R d_cam)
        cos += nrm[..., 1] * (R[1, 0] * xs2 + R[1, 1] * ys2 + R[1, 2])
        cos += nrm[..., 2] * (R[2, 0] * xs2 + R[2, 1] * ys2 + R[2, 2])
        np.abs(cos, out=cos)
        cos *= self.inv_dnorm[::2, ::2]
        np.maximum(cos, 0.2, out=cos)
        d2 = depth.reshape(h, w)[::2, ::2]
        lf = np.log2(np.maximum(d2, 1e-6) / (cos * f32(self.K[0, 0])))
        lf = cv2.resize(lf, (w, h), interpolation=cv2.INTER_NEAREST).reshape(-1)
        np.take(self.cols["lt"], pid, out=tmp, mode="clip")
        tmp += lf
        tmp += f32(0.3)
        np.clip(tmp, 0, MIP_LEVELS - 1, out=tmp)
        lvl = self._b("lvl", (N,), i32)
        np.copyto(lvl, tmp, casting="unsafe")
        # texel index: level base + mirrored row / column offsets
        idx = self._b("idx", (N,), i32)
        np.take(self.col_mat, pid, out=idx, mode="clip")
        idx += lvl
        base = self._b("base", (N,), i32)
        np.take(self.level_base, idx, out=base, mode="clip")
        lvl <<= LOG2_TILE + 1
        mi = self._b("mi", (N,), i32)
        off = self._b("off", (N,), i32)
        U *= f32(TILE)
        np.copyto(mi, U, casting="unsafe")
        mi &= 2 * TILE - 1
        mi += lvl
        np.take(self.lut_col, mi, out=off, mode="clip")
        base += off
        V *= f32(TILE)
        np.copyto(mi, V, casting="unsafe")
        mi &= 2 * TILE - 1
        mi += lvl
        np.take(self.lut_row, mi, out=off, mode="clip")
        base += off
        albedo = self._b("albedo", (N,), np.uint32)
        np.take(self.atlas, base, out=albedo, mode="clip")
        albedo4 = albedo.view(np.uint8).reshape(h, w, 4)
        # camera: auto-exposure, vignetting, gamma 2 (sqrt), white balance, noise
        E *= self.vignette
        if not all_hit:
            E[~hit] = 0.0
        mean = float(E[::7].mean()) + 1e-3
        target = self.key / mean
        if self.exposure is None:
            self.exposure = target
        self.exposure = math.exp(0.85 * math.log(self.exposure) + 0.15 * math.log(target))
        gain = self.exposure
        if self.noise:
            self.exp_drift = 0.95 * self.exp_drift + 0.05 * float(self.rng.normal(0, 0.25))
            gain *= math.exp(self.exp_drift)
            self.wb = 0.97 * self.wb + 0.03 * (1.0 + self.rng.normal(0, 0.04, 3))
        E *= f32(gain)
        s = cv2.sqrt(E.reshape(h, w))
        rgba = cv2.multiply(albedo4, cv2.merge([s, s, s, s]), dtype=cv2.CV_8U)
        out = cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB)
        if self.noise_bank is not None:
            k = int(self.rng.integers(2))
            dy, dx = (int(x) for x in self.rng.integers(0, 16, 2))
            out = cv2.add(out, self.noise_bank[k, dy:dy + h, dx:dx + w], dtype=cv2.CV_8U)
        wb = self.light_tint * self.wb
        x = np.arange(256) / 255.0
        lut = np.clip(255.0 * (x[:, None] ** self.gamma) * np.sqrt(wb)[None, :] + 0.5, 0, 255).astype(np.uint8)
        out = cv2.LUT(out, lut.reshape(1, 256, 3))
        out = cv2.GaussianBlur(out, (3, 3), self.blur_sigma)
        return out, depth.reshape(h, w)

    def depth_lowres(self, poses: np.ndarray, w: int = 32, h: int = 24, objects: bool = False):
        """z-depth (P,h,w) of a batch of poses at a low resolution (same field of view); with
        `objects`, also the object index seen at each pixel (-1 = nothing)."""
        K = self.K
        su, sv = self.w / w, self.h / h
        u, v = np.meshgrid((np.arange(w) + 0.5) * su - 0.5, (np.arange(h) + 0.5) * sv - 0.5)
        d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
        poses = np.asarray(poses).reshape(-1, 4, 4)
        rays = np.empty((len(poses), len(d), 6), np.float32)
        rays[:, :, :3] = poses[:, None, :3, 3]
        rays[:, :, 3:] = np.einsum("pij,nj->pni", poses[:, :3, :3], d)
        ans = self.scene.cast_rays(rays)
        th = ans["t_hit"]
        hit = np.isfinite(th)
        depth = np.where(hit, th, 0.0).reshape(len(poses), h, w)
        if not objects:
            return depth
        pid = ans["primitive_ids"].astype(np.int64)
        obj = np.where(hit, self.tri_obj[np.where(hit, pid, 0)], -1).reshape(len(poses), h, w)
        return depth, obj

    def clearance(self, points: np.ndarray) -> np.ndarray:
        return self.scene.compute_distance(np.asarray(points, np.float32).reshape(-1, 3))


class _Open3dRaycaster:
    """Open3D's RaycastingScene (Embree, the default) with numpy in and out, the interface of
    `sim.torch_raycast.TorchRaycastingScene`; zero-copy both ways."""

    def __init__(self):
        import open3d as o3d
        self.o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene(nthreads=0)

    def add_triangles(self, vertices_v3: np.ndarray, triangles_t3: np.ndarray) -> None:
        self.scene.add_triangles(self.o3d.core.Tensor(vertices_v3), self.o3d.core.Tensor(triangles_t3))

    def cast_rays(self, rays: np.ndarray) -> dict:
        ans = self.scene.cast_rays(self.o3d.core.Tensor.from_numpy(np.ascontiguousarray(rays, np.float32)))
        return {k: ans[k].numpy() for k in ("t_hit", "primitive_ids", "primitive_uvs", "primitive_normals")}

    def compute_distance(self, points_n3: np.ndarray) -> np.ndarray:
        return self.scene.compute_distance(self.o3d.core.Tensor(np.ascontiguousarray(points_n3, np.float32))).numpy()


RAYCASTERS = ("open3d", "torch", "torch-cuda")


def _raycasting_scene(raycaster: str):
    """"open3d" (default), "torch" (CPU) or "torch-cuda": see `sim.torch_raycast` for why."""
    if raycaster == "open3d":
        return _Open3dRaycaster()
    if raycaster in ("torch", "torch-cuda"):
        from .torch_raycast import TorchRaycastingScene
        return TorchRaycastingScene("cuda" if raycaster == "torch-cuda" else "cpu")
    raise ValueError(f"raycaster must be one of {RAYCASTERS}, got {raycaster!r}")


def _fill_rays(rays_hw6: np.ndarray, world_T_cam: np.ndarray, xs: np.ndarray, ys: np.ndarray,
               scratch: list[np.ndarray]) -> None:
    """World rays of a pinhole camera into `rays_hw6` (in place): origin = camera centre,
    direction = world_R_cam @ (xs[u], ys[v], 1), i.e. camera-frame z = 1 so that the hit
    distance is the z-depth. `scratch`: six (h, w) float32 buffers."""
    R = np.asarray(world_T_cam[:3, :3], np.float32)
    t = np.asarray(world_T_cam[:3, 3], np.float32)
    for c in range(3):
        scratch[c].fill(t[c])
        np.add(R[c, 0] * xs[None, :], R[c, 1] * ys[:, None], out=scratch[3 + c])
        scratch[3 + c] += R[c, 2]
    cv2.merge(scratch, dst=rays_hw6)


def _build_atlas(materials: list[Material]):
    """One flat uint32 (packed RGBA) array holding each material's mip pyramid; returns it,
    the start index of (material, level) as a flat int32 array [m * MIP_LEVELS + level], and
    each material's mean colour (0-1)."""
    cache: dict[str, np.ndarray] = {}
    chunks, bases, means = [], [], []
    off = 0
    for m in materials:
        if m.texture not in cache:
            cache[m.texture] = tex.load_tile(m.spec, TILE)
        img = cache[m.texture].astype(np.float32) * np.asarray(m.tint, np.float32)[None, None, :]
        img = np.clip(img, 0, 255).astype(np.uint8)
        if m.emissive > 0 and "lamp" in m.name:
            img[:] = 255
        means.append(img.reshape(-1, 3).mean(0) / 255.0)
        lvl = img
        for _ in range(MIP_LEVELS):
            rgba = np.concatenate([lvl, np.full(lvl.shape[:2] + (1,), 255, np.uint8)], -1)
            chunks.append(np.ascontiguousarray(rgba).view(np.uint32).reshape(-1))
            bases.append(off)
            off += chunks[-1].size
            lvl = cv2.resize(lvl, (lvl.shape[1] // 2, lvl.shape[0] // 2), interpolation=cv2.INTER_AREA)
    return np.concatenate(chunks), np.array(bases, np.int32), np.array(means)


# ------------------------------------------------------------------------------------------
# camera path

def _look_R(forward: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """world_R_cam for a camera looking along `forward` (world, z up), OpenCV axes."""
    f = forward / np.linalg.norm(forward)
    right = np.cross(f, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    R = np.stack([right, down, f], 1)
    if roll:
        c, s = math.cos(roll), math.sin(roll)
        R = R @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    return R


def _dir(yaw: float, pitch: float) -> np.ndarray:
    return np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])


def _gauss_smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing along axis 0 (edge-padded)."""
    if sigma <= 0 or len(x) < 2:
        return x.copy()
    r = int(math.ceil(3 * sigma))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    pad = np.concatenate([np.repeat(x[:1], r, 0), x, np.repeat(x[-1:], r, 0)])
    out = np.zeros_like(x, dtype=np.float64)
    for i, kk in enumerate(k):
        out += kk * pad[i:i + len(x)]
    return out


def _smooth_noise(rng, n: int, sigma_frames: float, std: float, dims: int = 1) -> np.ndarray:
    w = rng.standard_normal((n + 1, dims))
    s = _gauss_smooth(w, sigma_frames)
    s = s - s.mean(0)
    sd = s.std(0)
    return (s / np.where(sd > 0, sd, 1.0)) * std


class _PathPlanner:
    def __init__(self, layout: _Layout, renderer: _Renderer, rng: np.random.Generator,
                 fps: float, speed: float, look_around: float = 0.0,
                 look_rng: Optional[np.random.Generator] = None, view_median_m=VIEW_MEDIAN_M):
        self.L, self.r, self.rng, self.fps, self.speed = layout, renderer, rng, fps, speed
        self.view_median_m = (float(view_median_m[0]), float(view_median_m[1]))
        # look-around legs draw from their own stream: with look_around = 0 the path is the
        # generator 1.0 path of the seed, draw for draw
        self.look_around, self.look_rng = look_around, look_rng
        plan = layout.plan
        assert plan is not None
        self.plan = plan
        self.clear = plan.clearance_m()
        self.comp = plan.free_component(CAM_CLEARANCE_PLAN_M)
        if not self.comp.any():
            raise RuntimeError("scene has no free space for the camera")
        self.cells = np.argwhere(self.comp)          # (iy, ix)
        H = layout.room[2]
        self.zr = (CAM_Z_RANGE_M[0], min(CAM_Z_RANGE_M[1], H - CAM_CLEARANCE_PLAN_M))
        self.coarse = self.comp[::2, ::2]

    # grid helpers
    def _ok(self, xy: np.ndarray) -> bool:
        ix, iy = int(xy[0] / PLAN_CELL_M), int(xy[1] / PLAN_CELL_M)
        if not (0 <= ix < self.plan.nx and 0 <= iy < self.plan.ny):
            return False
        return bool(self.comp[iy, ix])

    def _los(self, a: np.ndarray, b: np.ndarray) -> bool:
        n = max(2, int(np.linalg.norm(b - a) / (PLAN_CELL_M * 0.5)) + 1)
        for t in np.linspace(0, 1, n):
            if not self._ok(a + t * (b - a)):
                return False
        return True

    def _route(self, a: np.ndarray, b: np.ndarray) -> Optional[list[np.ndarray]]:
        """Plan-view polyline from a to b through the free component (Dijkstra on a 0.1 m
        grid preferring clearance, then shortcut by line of sight)."""
        if self._los(a, b):
            return [a, b]
        c = 2 * PLAN_CELL_M
        G = self.coarse
        ny, nx = G.shape
        clear = self.clear[::2, ::2]

        def cell(p):
            iy, ix = min(int(p[1] / c), ny - 1), min(int(p[0] / c), nx - 1)
            if G[iy, ix]:
                return iy, ix
            best = None
            for dy in range(-2, 3):            # snap to the nearest free coarse cell
                for dx in range(-2, 3):
                    y, x = iy + dy, ix + dx
                    if 0 <= y < ny and 0 <= x < nx and G[y, x]:
                        q = np.array([(x + 0.5) * c, (y + 0.5) * c])
                        dd = float(np.linalg.norm(q - p))
                        if (best is None or dd < best[0]) and self._los(p, q):
                            best = (dd, (y, x))
            return None if best is None else best[1]
        s, g = cell(a), cell(b)
        if s is None or g is None:
            return None
        dist = {s: 0.0}
        prev = {}
        pq = [(0.0, s)]
        nb = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]
        while pq:
            d0, u = heapq.heappop(pq)
            if u == g:
                break
            if d0 > dist.get(u, 1e18):
                continue
            for dy, dx in nb:
                vv = (u[0] + dy, u[1] + dx)
                if not (0 <= vv[0] < ny and 0 <= vv[1] < nx) or not G[vv]:
                    continue
                step = math.hypot(dy, dx) * c * (1.0 + 0.6 / (0.2 + clear[vv]))
                nd = d0 + step
                if nd < dist.get(vv, 1e18):
                    dist[vv] = nd
                    prev[vv] = u
                    heapq.heappush(pq, (nd, vv))
        if g not in dist:
            return None
        pts = [b]
        u = g
        while u != s:
            u = prev[u]
            pts.append(np.array([(u[1] + 0.5) * c, (u[0] + 0.5) * c]))
        pts[-1] = a
        pts = pts[::-1]
        # shortcut
        out = [pts[0]]
        i = 0
        while i < len(pts) - 1:
            j = len(pts) - 1
            while j > i + 1 and not self._los(pts[i], pts[j]):
                j -= 1
            out.append(pts[j])
            i = j
        return out

    def _random_xy(self, near: Optional[np.ndarray], rmin: float, rmax: float) -> np.ndarray:
        for _ in range(60):
            iy, ix = self.cells[int(self.rng.integers(len(self.cells)))]
            p = np.array([(ix + self.rng.uniform()) * PLAN_CELL_M, (iy + self.rng.uniform()) * PLAN_CELL_M])
            if not self._ok(p):
                continue
            if near is None or rmin <= np.linalg.norm(p - near) <= rmax:
                return p
        iy, ix = self.cells[int(self.rng.integers(len(self.cells)))]
        return np.array([(ix + 0.5) * PLAN_CELL_M, (iy + 0.5) * PLAN_CELL_M])

    def _view_ok(self, depths: np.ndarray) -> np.ndarray:
        lo, hi = self.view_median_m
        med = np.median(depths.reshape(len(depths), -1), axis=1)
        near = (depths.reshape(len(depths), -1) < 0.35).mean(1)
        return (med >= lo) & (med <= hi) & (near < 0.08)

    def _pick_view(self, p: np.ndarray, prev_yaw: Optional[float]) -> Optional[tuple[float, float]]:
        """A (yaw, pitch) from `p` whose view passes `_view_ok`, preferring views with many
        objects and depth variation (not bare walls)."""
        n = 16
        if prev_yaw is None:
            yaws = self.rng.uniform(-math.pi, math.pi, n)
        else:
            yaws = prev_yaw + self.rng.normal(0, 1.1, n)
        pitches = self.rng.uniform(math.radians(-40), math.radians(12), n)
        poses = np.stack([_pose(p, _dir(y, q)) for y, q in zip(yaws, pitches)])
        depth, obj = self.r.depth_lowres(poses, objects=True)
        ok = self._view_ok(depth)
        if not ok.any():
            return None
        score = np.array([len(np.unique(o[o > 0])) for o in obj], np.float64)
        score = np.minimum(score, 6) + np.minimum(depth.reshape(n, -1).std(1), 1.5)
        score += self.rng.uniform(0, 1.0, n)
        score[~ok] = -1e9
        i = int(np.argmax(score))
        return float(yaws[i]), float(pitches[i])

    def plan_path(self, frames: int) -> tuple[np.ndarray, list[dict]]:
        rng, fps = self.rng, self.fps
        # start
        for _ in range(50):
            p0 = self._random_xy(None, 0, 0)
            z0 = float(rng.uniform(*self.zr))
            v0 = self._pick_view(np.array([p0[0], p0[1], z0]), None)
            if v0 is not None:
                break
        else:
            v0 = (0.0, 0.0)
        waypoints = [{"p": np.array([p0[0], p0[1], z0]), "yaw": v0[0], "pitch": v0[1], "frame": 0}]
        pos_list = [waypoints[0]["p"][None]]
        dir_list = [np.array([[v0[0], v0[1]]])]
        n_done = 1
        next_revisit = int(rng.integers(80, 160))
        last_revisit = 0
        revisits = []
        guard = 0
        while n_done < frames + int(0.5 * fps) and guard < 10 * frames + 100:
            guard += 1
            cur = waypoints[-1]
            revisit = None
            leg = None
            if n_done - last_revisit >= next_revisit:
                cands = [w for w in waypoints if n_done - w["frame"] >= 90
                         and np.linalg.norm(w["p"][:2] - cur["p"][:2]) > 0.4]
                if cands:
                    dists = np.array([np.linalg.norm(w["p"][:2] - cur["p"][:2]) for w in cands])
                    pr = 1.0 / (0.3 + dists) ** 2
                    order = rng.choice(len(cands), size=min(3, len(cands)), replace=False, p=pr / pr.sum())
                    for ci in order:
                        w_ = cands[int(ci)]
                        nxt = {"p": w_["p"].copy(), "yaw": w_["yaw"], "pitch": w_["pitch"]}
                        leg = self._leg(cur, nxt, check=False)
                        if leg is not None:
                            revisit = w_
                            break
                last_revisit = n_done
                next_revisit = int(rng.integers(80, 160))
            if leg is None and self.look_around > 0 and self.look_rng.uniform() < self.look_around:
                leg, nxt = self._look_around_leg(cur)
            for attempt in range(10 if leg is None else 0):
                xy = self._random_xy(cur["p"][:2], 0.3, 1.3)
                z = float(np.clip(cur["p"][2] + rng.normal(0, 0.25), *self.zr))
                leg, nxt = self._view_leg(cur, np.array([xy[0], xy[1], z]))
                if leg is not None:
                    break
            if leg is None:
                # stuck: turn on the spot to a fresh view
                view = self._pick_view(cur["p"], None) or (cur["yaw"] + math.pi / 2, 0.0)
                nxt = {"p": cur["p"].copy(), "yaw": view[0], "pitch": view[1]}
                leg = self._leg(cur, nxt, check=False)
                if leg is None:
                    continue
            P, D = leg
            nxt["yaw"] = float(D[-1, 0])       # unwrapped, continuous with this leg
            n_done += len(P)
            nxt["frame"] = n_done - 1
            if revisit is not None:
                revisits.append({"first_frame": int(revisit["frame"]), "revisit_frame": int(nxt["frame"])})
            # keep the yaw continuous (unwrapped) for the next view pick
            waypoints.append(nxt)
            pos_list.append(P)
            dir_list.append(D)
        pos = np.concatenate(pos_list)[:frames]
        dirs = np.concatenate(dir_list)[:frames]
        revisits = [r for r in revisits if r["revisit_frame"] < frames]
        return self._finalise(pos, dirs), revisits

    def _look_around_leg(self, cur: dict):
        """A leg that turns to a new view from (almost) the same spot: 2-12 cm of drift while
        the view direction sweeps. Such stretches are common in handheld captures (7-Scenes:
        2 of the 15 dev keyframes have sources 4-18 cm away but 6-27 degrees turned) and were
        rare in generator 1.0 paths (1 % of keyframes); there the cost volume is weak and the
        network must not fall back to the training rooms' depth prior. (None, None) when no
        such leg passes the view checks."""
        lr = self.look_rng
        for _ in range(5):
            a = lr.uniform(-math.pi, math.pi)
            p = cur["p"] + np.array([math.cos(a), math.sin(a), 0.0]) * lr.uniform(0.02, 0.12)
            p[2] = float(np.clip(p[2] + lr.normal(0, 0.03), *self.zr))
            if not self._ok(p[:2]):
                continue
            leg, nxt = self._view_leg(cur, p)
            if leg is not None:
                return leg, nxt
        return None, None

    def _view_leg(self, cur: dict, p: np.ndarray):
        """(leg, waypoint) to a view picked from position `p`, or (None, None) when no view or
        leg passes the checks."""
        view = self._pick_view(p, cur["yaw"])
        if view is None:
            return None, None
        nxt = {"p": p, "yaw": view[0], "pitch": view[1]}
        leg = self._leg(cur, nxt, check=True)
        return (None, None) if leg is None else (leg, nxt)

    def _leg(self, a: dict, b: dict, check: bool):
        rng, fps = self.rng, self.fps
        route = self._route(a["p"][:2], b["p"][:2])
        if route is None:
            return None
        pts = np.array(route)
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        length = float(cum[-1])
        # yaw along the shorter way round, pitch linear
        ya = a["yaw"]
        yb = ya + (b["yaw"] - ya + math.pi) % (2 * math.pi) - math.pi
        pa, pb = a["pitch"], b["pitch"]
        ang = math.hypot((yb - ya) * math.cos(0.5 * (pa + pb)), pb - pa)
        v = rng.uniform(0.3, 0.6) * self.speed
        w = math.radians(rng.uniform(25, 45)) * self.speed
        dz = abs(b["p"][2] - a["p"][2])
        dur = max(math.hypot(length, dz) / v, ang / w, 0.4 / self.speed) + rng.uniform(0, 0.4)
        n = max(2, int(round(dur * fps)))
        tau = np.arange(1, n + 1) / n
        beta = rng.uniform(0.3, 0.9)
        sig = (1 - beta) * tau + beta * tau * tau * (3 - 2 * tau)
        s = sig * length
        xy = np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], 1) if length > 1e-9 \
            else np.repeat(pts[:1], n, 0)
        z = a["p"][2] + sig * (b["p"][2] - a["p"][2])
        P = np.concatenate([xy, z[:, None]], 1)
        D = np.stack([ya + sig * (yb - ya), pa + sig * (pb - pa)], 1)
        if check:
            idx = np.arange(0, n, 3)
            poses = np.stack([_pose(P[i], _dir(*D[i])) for i in idx])
            ok = self._view_ok(self.r.depth_lowres(poses, 24, 18))
            if ok.mean() < 0.75:
                return None
        return P, D

    def _finalise(self, pos: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Poses from positions (n,3) and (yaw, pitch) (n,2): smoothing, hand shake, roll."""
        rng, fps = self.rng, self.fps
        n = len(pos)
        pos = _gauss_smooth(pos, 0.15 * fps)
        yp = _gauss_smooth(dirs, 0.15 * fps)            # (yaw, pitch), yaw unwrapped
        yp[:, 1] = np.clip(yp[:, 1], math.radians(-50), math.radians(35))
        dirs = np.stack([_dir(y, p) for y, p in yp])
        # hand shake: small, smooth
        shake_p = _smooth_noise(rng, n, 0.12 * fps, 0.003, 3)[:n]
        shake_a = _smooth_noise(rng, n, 0.1 * fps, math.radians(0.3), 2)[:n]
        roll = np.clip(_smooth_noise(rng, n, 1.0 * fps, math.radians(1.2), 1)[:n, 0]
                       + math.radians(rng.uniform(-1.0, 1.0)), math.radians(-3), math.radians(3))
        poses = np.zeros((n, 4, 4))
        for i in range(n):
            R = _look_R(dirs[i], roll[i])
            ca, sa = math.cos(shake_a[i, 0]), math.sin(shake_a[i, 0])
            cb, sb = math.cos(shake_a[i, 1]), math.sin(shake_a[i, 1])
            Rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
            Ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
            poses[i, :3, :3] = R @ Rx @ Ry
            poses[i, :3, 3] = pos[i] + shake_p[i]
            poses[i, 3, 3] = 1.0
        return poses


def _pose(p: np.ndarray, forward: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _look_R(forward)
    T[:3, 3] = p
    return T


# ------------------------------------------------------------------------------------------
# public API

def generate_scene(out_dir, seed: int, frames: int = 300, size_wh=(640, 480), textures_dir=None,
                   speed: float = 1.0, fps: float = 30.0, noise: bool = True, progress: bool = True,
                   overwrite: bool = False, path_variant: int = 0, look_around: float = 0.0,
                   raycaster: str = "open3d", inset_bake: bool = False, view_median_m=None,
                   kitchen: bool = False) -> dict:
    """Render one procedural room along a handheld-like camera path into `out_dir` (own
    sequence format: rgb/*.jpg quality 95, depth/*.png uint16 mm, frames.jsonl with K and
    world_T_cam), plus `mesh.ply` (the reference mesh, world frame, metres) and `scene.json`
    (seed, room size, objects, lights, materials, revisits, generator version).

    seed: any int; the same seed (and arguments) gives identical files. frames: number of
    frames (>= 1). size_wh: image (width, height) in pixels. textures_dir: folder of texture
    images, None = `default_textures_dir()`; a missing/empty folder means procedural textures.
    speed: camera speed multiplier (1.0 = 0.2-0.6 m/s, 25-45 deg/s). fps: frame rate of the
    timestamps (t = i / fps seconds) and of the path sampling. noise: sensor noise on the colour
    images (depth is always exact). overwrite: replace an existing own-format folder.
    path_variant: 0 = the seed's own camera path; another int = a different path through the
    same room (same layout, textures and lights), e.g. a revisit. look_around: probability
    (0-1) that a leg of the path turns to a new view from almost the same spot (rotation with
    little translation) instead of moving 0.3-1.3 m; 0 = the generator 1.0 path. raycaster:
    "open3d" (Embree), or "torch" / "torch-cuda" (`sim.torch_raycast`, for machines without
    Open3D: the same images up to float rounding, `tests/test_torch_raycast.py`). inset_bake
    (generator 1.2): light baking starts its rays off the edges where two surfaces meet, so
    those edges are no longer dark creases (`bake_points`); False = the 1.0/1.1 images.
    view_median_m (generator 1.3): (lo, hi) metres a view's median depth must lie in for the path
    planner to pick it; None = VIEW_MEDIAN_M (0.6-3.5 m, the 1.0-1.2 paths). E.g. (0.8, 2.0) gives
    close-range paths like a handheld capture along kitchen counters (7-Scenes redkitchen: median
    depth 1.6-2.2 m), which the default paths see less of (median 1.9-3.3 m). kitchen (1.3): the
    room also gets kitchen runs (base cabinets under a cluttered worktop, splashback, wall
    cabinets, a fridge) along one or two walls; the rest of the layout is drawn as without.

    Returns stats: frames, seconds (wall time, all included), fps_rendered (frames / seconds,
    end to end), render_fps (the frame loop only: render + write), setup_seconds, room_size_m
    [x, y, z], seed, size_wh, texture_source, textures_dir, n_triangles, n_objects, n_materials,
    revisits [{first_frame, revisit_frame}], min_clearance_m (camera to
    nearest surface), median_depth_m, depth_in_range_frac (frames whose median depth is in
    0.5-4 m), out_dir.

    Raises ValueError (naming the parameter) for bad arguments, and edge_app's DatasetError
    (a ValueError) when `out_dir` is not empty and `overwrite` is False.
    """
    t_start = time.perf_counter()
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
        raise ValueError(f"frames must be an int >= 1, got {frames!r}")
    try:
        sw, sh = size_wh
        w, h = int(sw), int(sh)
    except (TypeError, ValueError):
        raise ValueError(f"size_wh must be (width, height), got {size_wh!r}") from None
    if w < 8 or h < 8 or w != sw or h != sh:
        raise ValueError(f"size_wh must be two whole numbers >= 8 (pixels), got {size_wh!r}")
    if not (isinstance(speed, (int, float)) and math.isfinite(speed) and speed > 0):
        raise ValueError(f"speed must be a positive number, got {speed!r}")
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    if not (isinstance(look_around, (int, float)) and 0 <= look_around <= 1):
        raise ValueError(f"look_around must be a probability in [0, 1], got {look_around!r}")
    if raycaster not in RAYCASTERS:
        raise ValueError(f"raycaster must be one of {RAYCASTERS}, got {raycaster!r}")
    if view_median_m is not None:
        try:
            vlo, vhi = (float(v) for v in view_median_m)
        except (TypeError, ValueError):
            raise ValueError(f"view_median_m must be (lo, hi) in metres, got {view_median_m!r}") from None
        if not (math.isfinite(vlo) and math.isfinite(vhi) and 0 < vlo < vhi):
            raise ValueError(f"view_median_m must be (lo, hi) metres with 0 < lo < hi, got {view_median_m!r}")
        view_median_m = (vlo, vhi)
    try:
        seed = int(seed)
    except (TypeError, ValueError):
        raise ValueError(f"seed must be an int, got {seed!r}") from None
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")

    out = Path(out_dir)
    tune_allocator()  # ~20 % of frame time went to page faults of fresh ray-cast buffers
    variant = (f" path={int(path_variant)}" if path_variant else "") + \
        (f" look_around={look_around:g}" if look_around else "") + (" inset_bake" if inset_bake else "") + \
        (f" view_median_m={view_median_m[0]:g}-{view_median_m[1]:g}" if view_median_m else "") + \
        (" kitchen" if kitchen else "")
    writer = SequenceWriter(out, name=out.name, source=f"{GENERATOR} {GENERATOR_VERSION} seed={seed}{variant}",
                            rgb_ext=".jpg", jpeg_quality=95, overwrite=overwrite)
    bar = None
    try:
        tdir = default_textures_dir() if textures_dir is None else Path(textures_dir)
        lib = tex.scan_textures(tdir)
        layout = _build_layout(np.random.default_rng([seed, 0]), lib,
                               np.random.default_rng([seed, 4]) if kitchen else None)
        K = default_K((w, h))
        renderer = _Renderer(layout, (w, h), K, np.random.default_rng([seed, 2] if not path_variant
                                                                      else [seed, 2, int(path_variant)]), noise,
                             raycaster, bool(inset_bake))
        path_rng = np.random.default_rng([seed, 1] if not path_variant else [seed, 1, int(path_variant)])
        look_rng = np.random.default_rng([seed, 3] if not path_variant else [seed, 3, int(path_variant)])
        planner = _PathPlanner(layout, renderer, path_rng, float(fps), float(speed), float(look_around), look_rng,
                               view_median_m or VIEW_MEDIAN_M)
        poses, revisits = planner.plan_path(int(frames))
        clearance = renderer.clearance(poses[:, :3, 3])
        low = renderer.depth_lowres(poses, 32, 24)
        med = np.median(low.reshape(len(poses), -1), axis=1)
        in_range = float(np.mean((med >= VIEW_DEPTH_RANGE_M[0]) & (med <= VIEW_DEPTH_RANGE_M[1])))
        _write_scene_files(out, layout, renderer, seed, (w, h), K, fps, speed, look_around, noise, lib, tdir,
                           revisits, clearance, med, raycaster, bool(inset_bake), view_median_m, bool(kitchen))
        t_setup = time.perf_counter() - t_start

        if progress:
            from tqdm import tqdm
            bar = tqdm(total=int(frames), desc=f"scene {seed}", unit="frame")
        t_loop = time.perf_counter()
        pending = []
        n = int(frames)
        # rendering in this thread, in frame order (deterministic); encoding and writing of the
        # last few frames in a background thread (OpenCV's encoders release the GIL). Open3D's
        # cast_rays holds the GIL and already uses both cores; moving it to a child process
        # was measured here and gained nothing (the work is CPU-bound: ~75 ms of CPU per
        # 640x480 frame, about two thirds of it the ray cast).
        with ThreadPoolExecutor(max_workers=1) as pool:
            for i in range(n):
                rgb, depth = renderer.render(poses[i])
                fr = Frame(rgb_hw3=rgb, K_33=K, world_T_cam=poses[i], timestamp_s=i / float(fps), frame_id=i,
                           depth_hw=depth)
                pending.append(pool.submit(writer.add, fr))
                while len(pending) > 4:
                    pending.pop(0).result()
                if bar is not None:
                    bar.update(1)
            for f in pending:
                f.result()
        writer.close()
    finally:
        if bar is not None:
            bar.close()
    t_end = time.perf_counter()
    release_memory()
    seconds = t_end - t_start
    stats = {
        "frames": int(frames),
        "seconds": round(seconds, 3),
        "fps_rendered": round(frames / seconds, 2),
        "render_fps": round(frames / max(t_end - t_loop, 1e-9), 2),
        "setup_seconds": round(t_setup, 3),
        "room_size_m": [round(v, 4) for v in layout.room],
        "seed": seed,
        "size_wh": [w, h],
        "texture_source": lib.source,
        "textures_dir": str(tdir) if tdir is not None else None,
        "n_triangles": renderer.n_tris,
        "n_objects": len(layout.objects),
        "n_materials": len(layout.materials),
        "revisits": revisits,
        "min_clearance_m": round(float(clearance.min()), 4),
        "median_depth_m": round(float(np.median(med)), 4),
        "depth_in_range_frac": round(in_range, 4),
        "out_dir": str(out),
    }
    return stats


def _write_mesh(out: Path, tris_t33: np.ndarray, colours_t3: np.ndarray) -> None:
    """The reference mesh `mesh.ply` (world frame, metres, per-vertex colours): with Open3D,
    shared vertices merged and normals added; without it (a machine with torch only, see
    `sim.torch_raycast`), the triangle soup as binary PLY written here."""
    tmp = out / ".mesh.tmp.ply"
    try:
        import open3d as o3d
    except ImportError:
        o3d = None
    if o3d is not None:
        mesh = o3d.geometry.TriangleMesh()
        mesh.vertices = o3d.utility.Vector3dVector(tris_t33.reshape(-1, 3))
        mesh.triangles = o3d.utility.Vector3iVector(np.arange(len(tris_t33) * 3, dtype=np.int32).reshape(-1, 3))
        mesh.vertex_colors = o3d.utility.Vector3dVector(np.repeat(colours_t3, 3, axis=0))
        mesh.remove_duplicated_vertices()
        mesh.compute_vertex_normals()
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False, compressed=False):
            raise OSError(f"{out / 'mesh.ply'}: writing the reference mesh failed")
    else:
        n = len(tris_t33)
        vert = np.zeros(3 * n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                      ("red", "u1"), ("green", "u1"), ("blue", "u1")])
        xyz = tris_t33.reshape(-1, 3)
        vert["x"], vert["y"], vert["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        rgb = np.clip(np.rint(np.repeat(colours_t3, 3, axis=0) * 255), 0, 255).astype(np.uint8)
        vert["red"], vert["green"], vert["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
        face = np.zeros(n, dtype=[("n", "u1"), ("i", "<i4", (3,))])
        face["n"] = 3
        face["i"] = np.arange(3 * n, dtype=np.int32).reshape(-1, 3)
        head = ("ply\nformat binary_little_endian 1.0\n"
                f"element vertex {3 * n}\nproperty float x\nproperty float y\nproperty float z\n"
                "property uchar red\nproperty uchar green\nproperty uchar blue\n"
                f"element face {n}\nproperty list uchar int vertex_indices\nend_header\n")
        with open(tmp, "wb") as f:
            f.write(head.encode("ascii"))
            f.write(vert.tobytes())
            f.write(face.tobytes())
    os.replace(tmp, out / "mesh.ply")


def _write_scene_files(out: Path, layout: _Layout, renderer: _Renderer, seed, size_wh, K, fps, speed, look_around,
                       noise, lib, tdir, revisits, clearance, med, raycaster="open3d",
                       inset_bake: bool = False, view_median_m=None, kitchen: bool = False) -> None:
    _write_mesh(out, renderer.tris, np.array([m.mean_rgb for m in layout.materials])[renderer.tri_mat])
    info = {
        "generator": GENERATOR,
        "version": GENERATOR_VERSION,
        "seed": seed,
        "world_frame": "metres, right-handed, z up; floor z=0; room x in [0,Lx], y in [0,Ly], z in [0,H]; "
                       "poses world_T_cam with OpenCV camera axes",
        "room_size_m": [round(v, 5) for v in layout.room],
        "size_wh": list(size_wh),
        "K": np.asarray(K).tolist(),
        "fps": fps,
        "speed": speed,
        "look_around": look_around,
        "inset_bake": inset_bake,
        "view_median_m": list(view_median_m) if view_median_m else None,
        "kitchen": kitchen,
        "noise": noise,
        "texture_source": lib.source,
        "textures_dir": str(tdir) if tdir is not None else None,
        "materials": [{"id": i, "name": m.name, "texture": m.texture, "tint": [round(x, 4) for x in m.tint],
                       "repeat_m": round(m.repeat_m, 4), "emissive": m.emissive}
                      for i, m in enumerate(layout.materials)],
        "objects": layout.objects,
        "lights": _jsonable(layout.lights),
        "ambient": round(layout.ambient, 4),
        "fill_light": _jsonable(layout.fill),
        "n_triangles": renderer.n_tris,
        "raycaster": raycaster,
        "revisits": revisits,
        "path": {"min_clearance_m": round(float(clearance.min()), 4),
                 "median_depth_m": round(float(np.median(med)), 4)},
        "mesh": "mesh.ply",
    }
    (out / "scene.json").write_text(json.dumps(info, indent=1))
