"""The torch ray caster (sim.torch_raycast) against Open3D's, on the rays the scene generator casts.

Why it exists: GPU machines without Open3D can then render training rooms. Open3D is the
reference here: same hits, distances, triangle ids, barycentrics and normals on camera rays and
on the light-baking rays that start 4 mm off a surface, the same distances to the mesh, and the
same rendered image.
"""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the torch ray caster needs torch (the train extra)")

from sim import scene as S                                   # noqa: E402
from sim import textures as tex                              # noqa: E402
from sim.torch_raycast import INVALID_ID, TorchRaycastingScene  # noqa: E402

DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(),
                                                                 reason="no CUDA device on this machine"))]


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """A generated room's triangles (procedural textures: the same with and without ../shared)."""
    empty = tmp_path_factory.mktemp("no_textures")
    layout = S._build_layout(np.random.default_rng([5, 0]), tex.scan_textures(empty))
    tris, nrm, _, _, _, _ = layout.soup.arrays()
    verts = tris.reshape(-1, 3).astype(np.float32)
    idx = np.arange(len(verts), dtype=np.uint32).reshape(-1, 3)
    ref = S._Open3dRaycaster()
    ref.add_triangles(verts, idx)
    return {"layout": layout, "verts": verts, "idx": idx, "normals": nrm.reshape(-1, 3), "ref": ref}


def _caster(room, device):
    c = TorchRaycastingScene(device)
    c.add_triangles(room["verts"], room["idx"])
    return c


def _compare(a: dict, b: dict, min_agree: float):
    ta, tb = a["t_hit"].reshape(-1), b["t_hit"].reshape(-1)
    fa, fb = np.isfinite(ta), np.isfinite(tb)
    both = fa & fb
    close = both & (np.abs(ta - tb) <= 1e-5 + 1e-5 * np.abs(ta))
    agree = np.mean((~fa & ~fb) | close)
    assert agree >= min_agree, agree
    same = close & (a["primitive_ids"].reshape(-1) == b["primitive_ids"].reshape(-1))
    ahead = both & (ta > 1e-6)          # at t = 0 every triangle through the origin ties
    assert np.mean(same[ahead]) >= min_agree
    assert np.allclose(a["primitive_uvs"].reshape(-1, 2)[same], b["primitive_uvs"].reshape(-1, 2)[same], atol=1e-3)
    assert np.allclose(a["primitive_normals"].reshape(-1, 3)[same], b["primitive_normals"].reshape(-1, 3)[same],
                       atol=1e-4)
    return agree


def test_one_triangle_follows_open3ds_conventions():
    """Barycentrics (u, v) weight vertices 1 and 2, the normal is (v1 - v0) x (v2 - v0), the
    distance is in units of the ray direction's length, and a miss is inf / 0xFFFFFFFF / 0."""
    V = np.array([[0, 0, 1], [1, 0, 1], [0, 1, 1]], np.float32)
    F = np.array([[0, 1, 2]], np.uint32)
    ref = S._Open3dRaycaster()
    ref.add_triangles(V, F)
    c = TorchRaycastingScene("cpu")
    c.add_triangles(V, F)
    rays = np.array([[0.2, 0.3, 0, 0, 0, 2], [0.2, 0.3, 2, 0, 0, -1], [2, 2, 0, 0, 0, 1]], np.float32)
    a, b = ref.cast_rays(rays), c.cast_rays(rays)
    assert np.allclose(b["t_hit"][:2], [0.5, 1.0]) and np.isinf(b["t_hit"][2])
    assert np.allclose(b["primitive_uvs"][0], [0.2, 0.3])
    assert np.allclose(b["primitive_normals"][:2], [[0, 0, 1], [0, 0, 1]])
    assert b["primitive_ids"].tolist() == [0, 0, int(INVALID_ID)]
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        assert np.allclose(np.nan_to_num(a[k], posinf=-1), np.nan_to_num(b[k], posinf=-1), atol=1e-6), k


@pytest.mark.parametrize("device", DEVICES)
def test_camera_rays_in_a_generated_room_hit_what_open3d_hits(room, device):
    """Rays from points inside the room in random directions (any length): same nearest hits."""
    rng = np.random.default_rng(0)
    lx, ly, lz = room["layout"].room
    o = rng.uniform([0.3, 0.3, 0.3], [lx - 0.3, ly - 0.3, lz - 0.3], (1500, 3))
    d = rng.normal(size=(1500, 3)) * rng.uniform(0.5, 2.0, (1500, 1))
    rays = np.concatenate([o, d], 1).astype(np.float32)
    assert _compare(room["ref"].cast_rays(rays), _caster(room, device).cast_rays(rays), 0.999) >= 0.999


def test_light_baking_rays_from_surfaces_hit_what_open3d_hits(room):
    """The generator's ambient-occlusion rays start 4 mm off a vertex along its normal; some
    such origins lie on another surface, where Open3D reports a hit at t = 0."""
    rng = np.random.default_rng(1)
    pick = rng.choice(len(room["verts"]), 1500, replace=False)
    n = room["normals"][pick]
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    d = rng.normal(size=n.shape)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    d = np.where((d * n).sum(1, keepdims=True) < 0, -d, d)        # the normal's hemisphere
    rays = np.concatenate([room["verts"][pick] + 4e-3 * n, d], 1).astype(np.float32)
    a = room["ref"].cast_rays(rays)
    assert np.count_nonzero(a["t_hit"] == 0) > 0                  # the case the tolerance is for
    _compare(a, _caster(room, "cpu").cast_rays(rays), 0.995)


def test_distance_to_the_mesh_is_open3ds(room):
    rng = np.random.default_rng(2)
    lx, ly, lz = room["layout"].room
    p = rng.uniform([-0.5, -0.5, -0.5], [lx + 0.5, ly + 0.5, lz + 0.5], (400, 3)).astype(np.float32)
    a = room["ref"].compute_distance(p)
    b = _caster(room, "cpu").compute_distance(p)
    assert np.allclose(a, b, atol=1e-5)


def test_a_rendered_frame_is_open3ds(room, tmp_path):
    """`sim.scene`'s renderer with the torch caster in place of Open3D's (after Open3D baked the
    lights, which the two tests above cover ray by ray): the same depth and colours."""
    K = S.default_K((48, 36))
    pose = np.eye(4)
    lx, ly, lz = room["layout"].room
    pose[:3, :3] = S._look_R(np.array([1.0, 0.4, -0.1]))
    pose[:3, 3] = [0.4 * lx, 0.4 * ly, 1.4]
    out = []
    for swap in (False, True):
        r = S._Renderer(room["layout"], (48, 36), K, np.random.default_rng(3), noise=True)
        if swap:
            r.scene = _caster(room, "cpu")
        out.append(r.render(pose))
    (rgb_a, depth_a), (rgb_b, depth_b) = out
    assert np.count_nonzero(depth_a) > 0.9 * depth_a.size
    assert np.allclose(depth_a, depth_b, atol=1e-4)
    diff = np.abs(rgb_a.astype(int) - rgb_b.astype(int))
    assert diff.mean() < 0.5 and np.mean(diff > 2) < 0.01, (diff.mean(), np.mean(diff > 2))
