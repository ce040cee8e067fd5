"""A brute-force triangle ray caster in torch, for rendering synthetic scenes where Open3D is absent.

Why written here instead of Open3D's `RaycastingScene` (which `sim.scene` uses by default): the
GPU machines this project can borrow have torch but no Open3D (312 MB installed, over what can be
carried there), and training data rendered here is too large to carry (6.3 MB a room). A scene has
5-9k triangles, so testing every ray against every triangle is affordable on a GPU, and needs no
acceleration structure. Same inputs and outputs as the Open3D calls `sim.scene` makes:
`cast_rays` (rays N x 6: origin, direction; the hit distance t is in units of the direction's
length) and `compute_distance` (unsigned distance from points to the mesh). Möller-Trumbore
intersection; barycentrics (u, v) with hit = (1-u-v)·v0 + u·v1 + v·v2 and the triangle's unit
normal oriented as Open3D's, (v1 - v0) x (v2 - v0) (tested against
Open3D in `tests/test_torch_raycast.py`).
"""
from __future__ import annotations

import numpy as np

INVALID_ID = np.uint32(0xFFFFFFFF)   # Open3D's primitive id for a miss
# Embree (Open3D) counts a hit at t = 0 (an origin on a surface: the renderer's light-baking rays
# start 4 mm off a surface, which can put them on another one; 20.5 % of one room's) and has no
# cracks between triangles that share an edge. Measured on 12,000 of those rays: t >= 0 with a
# barycentric tolerance of 1e-6 disagreed with Open3D on 2 rays; allowing t >= -1e-7, on 41
_EDGE_EPS = 1e-6


class TorchRaycastingScene:
    """One triangle mesh; `device` e.g. "cuda" or "cpu"; float32 throughout (as Embree)."""

    def __init__(self, device: str = "cpu", chunk_elems: int = 1 << 24):
        import torch
        self.torch = torch
        self.device = torch.device(device)
        self.chunk_elems = int(chunk_elems)     # rays x triangles tested per step (memory bound)
        self.v0 = self.e1 = self.e2 = self.normals = None
        self._v0 = self._e1 = self._e2 = None

    def add_triangles(self, vertices_v3: np.ndarray, triangles_t3: np.ndarray) -> None:
        """Vertices (V,3) and triangle vertex indices (T,3); one mesh per scene."""
        if self.v0 is not None:
            raise ValueError("TorchRaycastingScene holds one mesh; add_triangles was called twice")
        t = self.torch
        v = np.asarray(vertices_v3, np.float32)[np.asarray(triangles_t3, np.int64)]     # T,3,3
        if len(v) == 0:
            raise ValueError("TorchRaycastingScene: no triangles")
        tri = t.from_numpy(np.ascontiguousarray(v)).to(self.device)
        self.v0 = tri[:, 0]
        self.e1 = tri[:, 1] - tri[:, 0]
        self.e2 = tri[:, 2] - tri[:, 0]
        n = t.linalg.cross(self.e1, self.e2)
        self.normals = n / n.norm(dim=1, keepdim=True).clamp(min=1e-30)
        # per-component rows (1, T) for the ray test
        self._v0, self._e1, self._e2 = ([x[None, :, i].contiguous() for i in range(3)]
                                        for x in (self.v0, self.e1, self.e2))

    def _chunks(self, n: int):
        step = max(1, self.chunk_elems // len(self.v0))
        for s in range(0, n, step):
            yield slice(s, min(n, s + step))

    def cast_rays(self, rays_n6: np.ndarray) -> dict:
        """Nearest hit per ray (any leading shape `...x6`): t_hit (inf on a miss), primitive_ids
        (uint32, 0xFFFFFFFF on a miss), primitive_uvs (...x2), primitive_normals (...x3), as
        numpy arrays."""
        t = self.torch
        rays = np.asarray(rays_n6, np.float32)
        lead = rays.shape[:-1]
        r = t.from_numpy(np.ascontiguousarray(rays.reshape(-1, 6))).to(self.device)
        n = len(r)
        t_hit = t.full((n,), float("inf"), device=self.device)
        pid = t.full((n,), -1, dtype=t.int64, device=self.device)
        uv = t.zeros((n, 2), device=self.device)
        (e1x, e1y, e1z), (e2x, e2y, e2z) = self._e1, self._e2        # each (1, T)
        v0x, v0y, v0z = self._v0
        inf = t.tensor(float("inf"), device=self.device)
        for sl in self._chunks(n):
            ox, oy, oz, dx, dy, dz = (r[sl, i:i + 1] for i in range(6))   # each (R, 1)
            px, py, pz = dy * e2z - dz * e2y, dz * e2x - dx * e2z, dx * e2y - dy * e2x
            det = e1x * px + e1y * py + e1z * pz
            inv = 1.0 / det
            sx, sy, sz = ox - v0x, oy - v0y, oz - v0z
            u = (sx * px + sy * py + sz * pz) * inv
            qx, qy, qz = sy * e1z - sz * e1y, sz * e1x - sx * e1z, sx * e1y - sy * e1x
            v = (dx * qx + dy * qy + dz * qz) * inv
            th = (e2x * qx + e2y * qy + e2z * qz) * inv
            ok = ((det.abs() > 1e-12) & (u >= -_EDGE_EPS) & (v >= -_EDGE_EPS) & (u + v <= 1 + _EDGE_EPS)
                  & (th >= 0))
            best, idx = t.where(ok, th.clamp(min=0), inf).min(1)
            hit = t.isfinite(best)
            t_hit[sl] = best
            pid[sl] = t.where(hit, idx, t.full_like(idx, -1))
            col = idx[:, None]
            uv[sl] = t.cat([u.gather(1, col), v.gather(1, col)], 1) * hit[:, None]
        hit = pid >= 0
        nrm = self.normals[pid.clamp(min=0)] * hit[:, None]
        ids = pid.cpu().numpy()
        return {"t_hit": t_hit.cpu().numpy().reshape(lead),
                "primitive_ids": np.where(ids >= 0, ids, INVALID_ID).astype(np.uint32).reshape(lead),
                "primitive_uvs": uv.cpu().numpy().reshape(lead + (2,)),
                "primitive_normals": nrm.cpu().numpy().reshape(lead + (3,))}

    def compute_distance(self, points_n3: np.ndarray) -> np.ndarray:
        """Unsigned distance (float32) from each point to the nearest point of the mesh."""
        t = self.torch
        pts = np.asarray(points_n3, np.float32)
        lead = pts.shape[:-1]
        p_all = t.from_numpy(np.ascontiguousarray(pts.reshape(-1, 3))).to(self.device)
        out = t.empty(len(p_all), device=self.device)
        for sl in self._chunks(len(p_all)):
            out[sl] = self._closest_distance(p_all[sl])
        return out.cpu().numpy().reshape(lead)

    def _closest_distance(self, p_p3):
        """Distance to each triangle's closest point (Ericson's region tests, vectorised as the
        minimum over the face's interior projection and the three edges), then the minimum."""
        t = self.torch
        a = self.v0[None]
        b = a + self.e1[None]
        c = a + self.e2[None]
        p = p_p3[:, None]

        def seg(x, y):
            xy = y - x
            s = (((p - x) * xy).sum(-1) / (xy * xy).sum(-1).clamp(min=1e-30)).clamp(0, 1)
            return ((x + s[..., None] * xy - p) ** 2).sum(-1)

        d2 = t.minimum(t.minimum(seg(a, b), seg(b, c)), seg(c, a))
        # interior: the projection onto the plane falls inside the triangle
        n = self.normals[None]
        h = ((p - a) * n).sum(-1)
        proj = p - h[..., None] * n
        e1, e2 = self.e1[None], self.e2[None]
        w = proj - a
        d00, d01, d11 = (e1 * e1).sum(-1), (e1 * e2).sum(-1), (e2 * e2).sum(-1)
        d20, d21 = (w * e1).sum(-1), (w * e2).sum(-1)
        den = (d00 * d11 - d01 * d01).clamp(min=1e-30)
        bv = (d11 * d20 - d01 * d21) / den
        bw = (d00 * d21 - d01 * d20) / den
        inside = (bv >= 0) & (bw >= 0) & (bv + bw <= 1)
        d2 = t.where(inside, t.minimum(d2, h * h), d2)
        return d2.min(1).values.sqrt()
