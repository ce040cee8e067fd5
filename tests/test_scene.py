"""The procedural scene generator (sim/scene.py): determinism, format, exact depth, camera path."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from edge_app.datasets.base import DatasetError
from edge_app.datasets.own import OwnSequence
from edge_app.frame import is_valid_pose
from edge_app.geometry import backproject_depth, invert_T, transform_points, warp_depth
from sim import scene as S
from sim import textures as T

SIZE = (160, 120)
N = 30


def _frames(path):
    seq = OwnSequence(path)
    return seq, [seq.read(i) for i in range(len(seq))]


@pytest.fixture(scope="module")
def run_a(tmp_path_factory):
    out = tmp_path_factory.mktemp("scene") / "a"
    stats = S.generate_scene(out, seed=3, frames=N, size_wh=SIZE, progress=False)
    return out, stats


@pytest.fixture(scope="module")
def frames_a(run_a):
    return _frames(run_a[0])[1]


def test_same_seed_gives_identical_files(run_a, frames_a, tmp_path):
    out_b = tmp_path / "b"
    S.generate_scene(out_b, seed=3, frames=N, size_wh=SIZE, progress=False)
    fb = _frames(out_b)[1]
    assert len(fb) == len(frames_a) == N
    for x, y in zip(frames_a, fb):
        assert np.array_equal(x.depth_hw, y.depth_hw)
        assert np.array_equal(x.rgb_hw3, y.rgb_hw3)
        assert np.array_equal(x.world_T_cam, y.world_T_cam)
    a, _ = run_a
    assert (a / "scene.json").read_bytes() == (out_b / "scene.json").read_bytes()
    assert (a / "mesh.ply").read_bytes() == (out_b / "mesh.ply").read_bytes()
    for i in (0, N - 1):
        assert (a / "rgb" / f"{i:06d}.jpg").read_bytes() == (out_b / "rgb" / f"{i:06d}.jpg").read_bytes()


def test_different_seeds_differ(run_a, frames_a, tmp_path):
    st = S.generate_scene(tmp_path / "c", seed=4, frames=3, size_wh=SIZE, progress=False)
    fc = _frames(tmp_path / "c")[1]
    assert st["room_size_m"] != run_a[1]["room_size_m"]
    assert not np.array_equal(fc[0].depth_hw, frames_a[0].depth_hw)
    assert not np.allclose(fc[0].world_T_cam, frames_a[0].world_T_cam)


def test_output_is_a_valid_own_sequence(run_a, frames_a):
    out, stats = run_a
    seq = OwnSequence(out)
    assert seq.header["complete"] is True and seq.header["frames"] == N
    assert stats["frames"] == N and stats["seed"] == 3
    K = S.default_K(SIZE)
    assert K[0, 0] == pytest.approx(525.0 * SIZE[0] / 640) and K[0, 2] == pytest.approx((SIZE[0] - 1) / 2)
    for i, f in enumerate(frames_a):
        assert f.frame_id == i
        assert f.timestamp_s == pytest.approx(i / 30.0)
        assert f.size_wh == SIZE and f.rgb_hw3.dtype == np.uint8
        assert is_valid_pose(f.world_T_cam)
        np.testing.assert_allclose(f.K_33, K)
        assert f.depth_hw.shape == (SIZE[1], SIZE[0]) and f.depth_hw.dtype == np.float32
        assert (f.depth_hw > 0).mean() > 0.999          # a closed room: every ray hits
        assert f.rgb_hw3.std() > 8                      # textured and shaded, not flat
    info = json.loads((out / "scene.json").read_text())
    assert info["seed"] == 3 and info["version"] == S.GENERATOR_VERSION
    assert len(info["objects"]) >= 5 and info["lights"]
    assert stats["fps_rendered"] > 0 and stats["seconds"] > 0


def test_depth_is_z_depth_on_the_reference_mesh(run_a, frames_a):
    """Back-projected depth (z-depth with K and pose) lands on the saved mesh. Were it the ray
    length, off-centre points would miss the surfaces by centimetres."""
    import open3d as o3d
    out, _ = run_a
    mesh = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    for f in frames_a[::10]:
        pts, _ = backproject_depth(f.depth_hw, f.K_33)
        pw = transform_points(f.world_T_cam, pts).astype(np.float32)
        d = sc.compute_distance(o3d.core.Tensor(pw)).numpy()
        assert np.median(d) < 1e-3                  # mm PNG quantisation
        assert np.quantile(d, 0.95) < 3e-3
        # and the image corners (longest rays) are as exact as the centre
        h, w = f.depth_hw.shape
        corner = np.zeros((h, w), bool)
        corner[: h // 6, : w // 6] = corner[-h // 6:, -w // 6:] = True
        cpts, _ = backproject_depth(np.where(corner, f.depth_hw, 0).astype(np.float32), f.K_33)
        dc = sc.compute_distance(o3d.core.Tensor(transform_points(f.world_T_cam, cpts).astype(np.float32))).numpy()
        assert np.median(dc) < 1e-3


def test_depth_reprojects_between_frames(tmp_path):
    """Frame i's depth warped into frame j agrees with frame j's depth (640x480, so that the
    warp's rounding to whole pixels stays below a millimetre on most pixels)."""
    out = tmp_path / "hires"
    S.generate_scene(out, seed=5, frames=12, size_wh=(640, 480), progress=False, noise=False)
    _, fr = _frames(out)
    for i, j in ((0, 6), (5, 11)):
        a, b = fr[i], fr[j]
        warped = warp_depth(a.depth_hw, a.K_33, a.world_T_cam, b.K_33, b.world_T_cam, b.size_wh)
        both = (warped > 0) & (b.depth_hw > 0)
        assert both.mean() > 0.3, "frames should overlap"
        res = np.abs(warped[both] - b.depth_hw[both])
        assert np.median(res) < 2e-3
    # and an exact check without the rounding: project frame i's points into frame j and
    # compare with frame j's depth interpolated as inverse depth (exact on planes)
    a, b = fr[0], fr[3]
    pts, _ = backproject_depth(a.depth_hw, a.K_33)
    pj = transform_points(invert_T(b.world_T_cam) @ a.world_T_cam, pts)
    u = pj[:, 0] / pj[:, 2] * b.K_33[0, 0] + b.K_33[0, 2]
    v = pj[:, 1] / pj[:, 2] * b.K_33[1, 1] + b.K_33[1, 2]
    h, w = b.depth_hw.shape
    ok = (u >= 0) & (u < w - 1) & (v >= 0) & (v < h - 1) & (pj[:, 2] > 0.1)
    u, v, z = u[ok], v[ok], pj[ok, 2]
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - u0, v - v0
    q = [b.depth_hw[v0 + dv, u0 + du] for dv in (0, 1) for du in (0, 1)]
    q = np.stack(q, 1).astype(np.float64)
    smooth = (q.min(1) > 0) & (q.max(1) - q.min(1) < 0.05)
    inv = 1.0 / np.where(q > 0, q, 1.0)
    wts = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], 1)
    zj = 1.0 / (inv * wts).sum(1)
    res = np.abs(zj - z)[smooth]
    assert smooth.mean() > 0.3
    assert np.median(res) < 1e-3 and np.quantile(res, 0.9) < 3e-3


def test_depth_range_and_camera_path(run_a, frames_a):
    _, stats = run_a
    lx, ly, H = stats["room_size_m"]
    med = np.array([np.median(f.depth_hw[f.depth_hw > 0]) for f in frames_a])
    assert 0.5 <= np.median(med) <= 4.0
    assert np.mean((med >= 0.5) & (med <= 4.0)) >= 0.8
    P = np.stack([f.world_T_cam for f in frames_a])
    t = P[:, :3, 3]
    assert np.all(t[:, 0] > 0.3) and np.all(t[:, 0] < lx - 0.3)
    assert np.all(t[:, 1] > 0.3) and np.all(t[:, 1] < ly - 0.3)
    assert np.all(t[:, 2] > 0.75) and np.all(t[:, 2] < min(2.05, H - 0.3))
    assert stats["min_clearance_m"] >= 0.3
    _check_smooth(P, fps=30.0)


def _check_smooth(P, fps):
    step = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
    assert step.max() < 1.5 / fps                       # < 1.5 m/s
    rel = np.einsum("nji,njk->nik", P[:-1, :3, :3], P[1:, :3, :3])
    ang = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert ang.max() < 150.0 / fps                      # < 150 deg/s
    # acceleration bounded too (no jerks): second differences of the position
    if len(P) > 2:
        acc = np.linalg.norm(np.diff(P[:, :3, 3], 2, axis=0), axis=1) * fps * fps
        assert acc.max() < 6.0                          # m/s^2
    # roll: the camera's x axis stays near horizontal (world z up)
    roll = np.degrees(np.arcsin(np.clip(P[:, 2, 0], -1, 1)))
    assert np.abs(roll).max() < 6.0


def test_long_path_revisits_earlier_views():
    """Path planning only (no images): rooms are 3-8 m, the path is smooth and comes back."""
    lib = T.procedural_library()
    n_revisits = 0
    for seed in (0, 1):
        layout = S._build_layout(np.random.default_rng([seed, 0]), lib)
        lx, ly, H = layout.room
        assert 3.0 <= lx <= 8.0 and 3.0 <= ly <= 8.0 and 2.4 <= H <= 3.2
        r = S._Renderer(layout, (64, 48), S.default_K((64, 48)), np.random.default_rng([seed, 2]), True)
        planner = S._PathPlanner(layout, r, np.random.default_rng([seed, 1]), 30.0, 1.0)
        poses, revisits = planner.plan_path(450)
        assert len(poses) == 450
        _check_smooth(poses, 30.0)
        assert r.clearance(poses[:, :3, 3]).min() >= 0.3
        for rv in revisits:
            a, b = poses[rv["first_frame"]], poses[rv["revisit_frame"]]
            assert rv["revisit_frame"] - rv["first_frame"] >= 90
            assert np.linalg.norm(a[:3, 3] - b[:3, 3]) < 0.25
            cosang = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2
            assert math.degrees(math.acos(np.clip(cosang, -1, 1))) < 15
        n_revisits += len(revisits)
    assert n_revisits >= 2


def test_look_around_legs_turn_on_the_spot():
    """Path planning only: with look_around the path gets stretches that turn with little
    translation (keyframes that moved < 5 cm since the previous one, i.e. made keyframes by
    rotation), as handheld captures do; the path stays smooth and clear of surfaces, and
    look_around = 0 is the plain path."""
    from edge_app.keyframes import KeyframeBuffer
    lib = T.procedural_library()

    def turning_keyframes(seed, look_around):
        layout = S._build_layout(np.random.default_rng([seed, 0]), lib)
        r = S._Renderer(layout, (64, 48), S.default_K((64, 48)), np.random.default_rng([seed, 2]), True)
        planner = S._PathPlanner(layout, r, np.random.default_rng([seed, 1]), 10.0, 1.0, look_around,
                                 np.random.default_rng([seed, 3]))
        poses, _ = planner.plan_path(240)
        _check_smooth(poses, 10.0)
        assert r.clearance(poses[:, :3, 3]).min() >= 0.3
        kb, n = KeyframeBuffer(), 0
        for T_ in poses:
            prev = kb.poses[-1] if kb.poses else None
            if kb.offer(0, T_) and prev is not None and np.linalg.norm(T_[:3, 3] - prev[:3, 3]) < 0.05:
                n += 1
        return poses, n

    plain = [turning_keyframes(seed, 0.0) for seed in (0, 1, 2)]
    turning = sum(turning_keyframes(seed, 0.5)[1] for seed in (0, 1, 2))
    n_plain = sum(n for _, n in plain)
    assert turning >= max(6, 2 * n_plain), (n_plain, turning)
    # look_around = 0 is the generator 1.0 path: camera positions every 60 frames of seed 0 as
    # the 1.0 code (commit 13c8321) planned them
    gen_1_0 = [[5.266855, 2.9459, 1.929552], [5.114152, 3.154893, 1.201504],
               [5.048453, 2.262357, 0.791916], [5.214969, 3.573799, 1.205744]]
    np.testing.assert_allclose(plain[0][0][::60, :3, 3], gen_1_0, atol=1e-5)


def test_close_range_paths_keep_their_views_near():
    """Path planning only: view_median_m=(0.8, 2.0) gives paths whose views' median depth lies in
    that range (the 7-Scenes kitchen's 1.6-2.2 m), where the default paths of the same rooms look
    further (0.6-3.5 m); the close paths stay smooth and clear of surfaces."""
    lib = T.procedural_library()
    near, default = [], []
    for seed in (0, 1, 2):
        layout = S._build_layout(np.random.default_rng([seed, 0]), lib)
        r = S._Renderer(layout, (64, 48), S.default_K((64, 48)), np.random.default_rng([seed, 2]), True)
        for view, out in (((0.8, 2.0), near), (S.VIEW_MEDIAN_M, default)):
            planner = S._PathPlanner(layout, r, np.random.default_rng([seed, 1]), 10.0, 1.0, view_median_m=view)
            poses, _ = planner.plan_path(120)
            _check_smooth(poses, 10.0)
            assert r.clearance(poses[:, :3, 3]).min() >= 0.3
            med = np.median(r.depth_lowres(poses, 32, 24).reshape(len(poses), -1), axis=1)
            out.append(med)
    near, default = np.concatenate(near), np.concatenate(default)
    assert np.mean((near >= 0.7) & (near <= 2.1)) >= 0.8, np.percentile(near, [10, 50, 90])
    assert np.median(near) < np.median(default) - 0.3, (np.median(near), np.median(default))


def test_close_range_and_kitchen_are_recorded(tmp_path):
    """scene.json and the sequence's source name the view range and kitchen runs; the defaults
    write None and False (the 1.0-1.2 rooms)."""
    import json
    S.generate_scene(tmp_path / "a", seed=4, frames=2, size_wh=(64, 48), progress=False, view_median_m=(0.8, 2.0))
    info = json.loads((tmp_path / "a" / "scene.json").read_text())
    assert info["view_median_m"] == [0.8, 2.0]
    assert "view_median_m=0.8-2" in json.loads((tmp_path / "a" / "sequence.json").read_text())["source"]
    S.generate_scene(tmp_path / "b", seed=4, frames=2, size_wh=(64, 48), progress=False)
    info = json.loads((tmp_path / "b" / "scene.json").read_text())
    assert info["view_median_m"] is None and info["kitchen"] is False
    S.generate_scene(tmp_path / "c", seed=4, frames=2, size_wh=(64, 48), progress=False, kitchen=True)
    info = json.loads((tmp_path / "c" / "scene.json").read_text())
    assert info["kitchen"] is True and any(o["kind"] == "kitchen_run" for o in info["objects"])
    assert json.loads((tmp_path / "c" / "sequence.json").read_text())["source"].endswith(" kitchen")


def test_kitchen_rooms_get_kitchen_runs():
    """kitchen: one or two runs of base cabinets under a worktop against walls (in the plan, so
    the camera keeps clear of them), each worktop a dense clutter top; the rest of the room is
    drawn from the same stream as without (same room size, same door), and the camera still has
    free space to move in."""
    lib = T.procedural_library()
    for seed in (0, 1, 2, 3):
        plain = S._build_layout(np.random.default_rng([seed, 0]), lib)
        kit = S._build_layout(np.random.default_rng([seed, 0]), lib, np.random.default_rng([seed, 4]))
        assert kit.room == plain.room
        doors = [o for o in plain.objects if o["kind"] == "door"]
        assert [o for o in kit.objects if o["kind"] == "door"] == doors
        runs = [o for o in kit.objects if o["kind"] == "kitchen_run"]
        assert 1 <= len(runs) <= 2, [o["kind"] for o in kit.objects]
        assert not any(o["kind"] == "kitchen_run" for o in plain.objects)
        for r in runs:
            assert 0.86 <= r["size"][2] <= 0.92 and 1.4 <= r["size"][0] <= 4.0
            c = np.array(r["center"][:2])
            ix, iy = int(c[0] / S.PLAN_CELL_M), int(c[1] / S.PLAN_CELL_M)
            assert kit.plan.occ[iy, ix]                       # the camera plans around it
        def on_worktop(o, r):
            d = np.array(o["center"][:2]) - np.array(r["center"][:2])
            ca, sa = math.cos(r["yaw"]), math.sin(r["yaw"])
            u, v = ca * d[0] + sa * d[1], -sa * d[0] + ca * d[1]
            return abs(u) <= r["size"][0] / 2 + 0.02 and abs(v) <= r["size"][1] / 2 + 0.05 \
                and o["center"][2] >= r["size"][2] - 0.01
        on_top = [o for o in kit.objects if o["kind"] in ("box", "cylinder", "sphere", "stack")
                  and any(on_worktop(o, r) for r in runs)]
        assert on_top, "no clutter on the worktops"
        assert kit.plan.free_component(S.CAM_CLEARANCE_PLAN_M).sum() * S.PLAN_CELL_M ** 2 > 1.0


def test_mesh_written_without_open3d_reads_back_in_open3d(tmp_path, monkeypatch):
    """`mesh.ply` on a machine without Open3D (the GPU lease) is written by numpy as a binary
    triangle soup; Open3D reads it back with the same vertices, triangles and colours, and
    merging its shared vertices gives the mesh the Open3D path writes."""
    import sys
    import open3d as o3d
    rng = np.random.default_rng(0)
    quad = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float64)
    tris_t33 = np.concatenate([quad[[0, 1, 2]][None], quad[[0, 2, 3]][None], rng.uniform(-2, 2, (5, 3, 3))])
    colours_t3 = rng.uniform(0, 1, (len(tris_t33), 3))
    (tmp_path / "o3d").mkdir()
    S._write_mesh(tmp_path / "o3d", tris_t33, colours_t3)
    (tmp_path / "numpy").mkdir()
    with monkeypatch.context() as m:
        m.setitem(sys.modules, "open3d", None)          # `import open3d` now raises ImportError
        with pytest.raises(ImportError):
            import open3d  # noqa: F401
        S._write_mesh(tmp_path / "numpy", tris_t33, colours_t3)
    soup = o3d.io.read_triangle_mesh(str(tmp_path / "numpy" / "mesh.ply"))
    assert len(soup.vertices) == 3 * len(tris_t33) and len(soup.triangles) == len(tris_t33)
    np.testing.assert_allclose(np.asarray(soup.vertices)[np.asarray(soup.triangles)], tris_t33, atol=1e-6)
    np.testing.assert_allclose(np.asarray(soup.vertex_colors).reshape(-1, 3, 3),
                               np.repeat(colours_t3[:, None], 3, axis=1), atol=0.5 / 255 + 1e-6)
    merged = o3d.io.read_triangle_mesh(str(tmp_path / "o3d" / "mesh.ply"))
    soup.remove_duplicated_vertices()
    assert len(soup.vertices) == len(merged.vertices) == 3 * len(tris_t33) - 2
    assert not list(tmp_path.glob("*/.mesh.tmp.ply"))


def test_room_sizes_over_seeds():
    lib = T.procedural_library()
    for seed in range(6):
        layout = S._build_layout(np.random.default_rng([seed, 0]), lib)
        lx, ly, H = layout.room
        assert 3.0 <= lx <= 8.0 and 3.0 <= ly <= 8.0 and 2.4 <= H <= 3.2
        kinds = {o["kind"] for o in layout.objects}
        assert "room" in kinds and "ceiling_lamp" in kinds and len(layout.objects) >= 5
        tris = np.concatenate(layout.soup.tris)
        lo, hi = tris.reshape(-1, 3).min(0), tris.reshape(-1, 3).max(0)
        # nothing sticks out of the room
        assert np.all(lo >= -1e-6) and np.all(hi <= np.array([lx, ly, H]) + 1e-6)


def test_procedural_textures_without_texture_folder(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    for tdir in (empty, tmp_path / "missing"):
        out = tmp_path / f"out_{tdir.name}"
        st = S.generate_scene(out, seed=1, frames=2, size_wh=(64, 48), textures_dir=tdir, progress=False)
        assert st["texture_source"] == "procedural"
        info = json.loads((out / "scene.json").read_text())
        assert all(m["texture"].startswith("proc:") for m in info["materials"])
        f = OwnSequence(out).read(0)
        assert f.rgb_hw3.std() > 5


def test_partial_texture_folder_is_filled_procedurally(tmp_path):
    import cv2
    tdir = tmp_path / "tex"
    tdir.mkdir()
    img = T.procedural_texture("wood", 64, np.random.default_rng(1))
    cv2.imwrite(str(tdir / "dark-wood.png"), img[:, :, ::-1])
    lib = T.scan_textures(tdir)
    assert lib.source == "files+procedural"
    assert [s.name for s in lib.of("furniture")] == ["dark-wood.png"]   # the real one is not diluted
    assert all(s.procedural for s in lib.of("wall"))
    out = tmp_path / "o"
    st = S.generate_scene(out, seed=1, frames=2, size_wh=(64, 48), textures_dir=tdir, progress=False)
    assert st["texture_source"] == "files+procedural"
    info = json.loads((out / "scene.json").read_text())
    assert "dark-wood.png" in {m["texture"] for m in info["materials"]}


def test_real_textures_are_used_when_present(run_a):
    tdir = S.default_textures_dir()
    if tdir is None or not T.scan_textures(tdir).specs:
        pytest.skip("no texture folder here")
    assert run_a[1]["texture_source"] in ("files", "files+procedural")
    info = json.loads((run_a[0] / "scene.json").read_text())
    assert any(not m["texture"].startswith("proc:") for m in info["materials"])


def test_procedural_texture_kinds_are_tileable_and_deterministic():
    for kind in T._PROC_KINDS:
        a = T.procedural_texture(kind, 64, np.random.default_rng(0))
        b = T.procedural_texture(kind, 64, np.random.default_rng(0))
        assert a.shape == (64, 64, 3) and a.dtype == np.uint8
        assert np.array_equal(a, b)
        assert a.std() > 1.0, kind


def test_default_textures_dir_honours_env(monkeypatch, tmp_path):
    monkeypatch.setenv("EDGE_APP_TEXTURES", str(tmp_path))
    assert S.default_textures_dir() == tmp_path
    monkeypatch.delenv("EDGE_APP_TEXTURES")
    d = S.default_textures_dir()
    assert d is None or d.name == "permissive"


def test_noise_changes_rgb_not_depth(tmp_path):
    a, b = tmp_path / "n1", tmp_path / "n0"
    S.generate_scene(a, seed=2, frames=2, size_wh=(64, 48), noise=True, progress=False)
    S.generate_scene(b, seed=2, frames=2, size_wh=(64, 48), noise=False, progress=False)
    fa, fb = OwnSequence(a).read(1), OwnSequence(b).read(1)
    assert np.array_equal(fa.depth_hw, fb.depth_hw)
    assert np.array_equal(fa.world_T_cam, fb.world_T_cam)
    assert not np.array_equal(fa.rgb_hw3, fb.rgb_hw3)


@pytest.mark.parametrize("kw, name", [
    ({"frames": 0}, "frames"),
    ({"frames": 2.5}, "frames"),
    ({"size_wh": (0, 48)}, "size_wh"),
    ({"size_wh": (64,)}, "size_wh"),
    ({"size_wh": (-64, 48)}, "size_wh"),
    ({"speed": 0}, "speed"),
    ({"fps": -1}, "fps"),
    ({"seed": "x"}, "seed"),
    ({"look_around": 1.5}, "look_around"),
    ({"view_median_m": (2.0, 0.8)}, "view_median_m"),
    ({"view_median_m": (0.8,)}, "view_median_m"),
    ({"view_median_m": (0.0, 2.0)}, "view_median_m"),
    ({"view_median_m": "near"}, "view_median_m"),
])
def test_bad_arguments_raise(tmp_path, kw, name):
    args = {"seed": 1, "frames": 2, "size_wh": (64, 48), "progress": False}
    args.update(kw)
    with pytest.raises(ValueError, match=name):
        S.generate_scene(tmp_path / "x", **args)
    assert not (tmp_path / "x").exists()


def test_non_empty_out_dir_needs_overwrite(tmp_path):
    out = tmp_path / "o"
    S.generate_scene(out, seed=1, frames=2, size_wh=(64, 48), progress=False)
    with pytest.raises(DatasetError, match="overwrite"):
        S.generate_scene(out, seed=1, frames=2, size_wh=(64, 48), progress=False)
    st = S.generate_scene(out, seed=2, frames=3, size_wh=(64, 48), progress=False, overwrite=True)
    assert len(OwnSequence(out)) == 3 and st["seed"] == 2
    other = tmp_path / "not_a_sequence"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    with pytest.raises(DatasetError):
        S.generate_scene(other, seed=1, frames=2, size_wh=(64, 48), progress=False, overwrite=True)
    assert (other / "keep.txt").exists()


def test_training_set_refuses_to_mix_path_kinds(tmp_path):
    """`models.scenes` keeps one kind of room per root: a complete scene rendered with another
    look_around, bake, size, frame rate or frame count is refused by name before anything is
    rendered, and the CLI exits 2; a matching one is reused as it is."""
    from models.scenes import main, render_scenes, scene_dir
    quiet = {"log": lambda *_: None}
    render_scenes(tmp_path, [1000], 2, (64, 48), fps=10.0, **quiet)
    d = scene_dir(tmp_path, 1000)
    mtime = (d / "scene.json").stat().st_mtime_ns
    assert render_scenes(tmp_path, [1000], 2, (64, 48), fps=10.0, **quiet) == [d]
    assert (d / "scene.json").stat().st_mtime_ns == mtime
    for kw, text in (({"look_around": 0.25}, "look_around=0.0, asked for look_around=0.25"),
                     ({"size_wh": (96, 72)}, r"size_wh=\[64, 48\], asked for size_wh=\[96, 72\]"),
                     ({"fps": 30.0}, "fps=10.0, asked for fps=30.0"), ({"frames": 3}, "frames=2, asked for frames=3"),
                     ({"inset_bake": True}, "inset_bake=False, asked for inset_bake=True"),
                     ({"view_median_m": (0.8, 2.0)}, r"view_median_m=None, asked for view_median_m=\[0.8, 2.0\]"),
                     ({"kitchen": True}, "kitchen=False, asked for kitchen=True")):
        args = {"frames": 2, "size_wh": (64, 48), "fps": 10.0, **kw}
        with pytest.raises(ValueError, match="scene_01000 was rendered with " + text):
            render_scenes(tmp_path, [1000, 1001], args.pop("frames"), args.pop("size_wh"), **args, **quiet)
    assert not scene_dir(tmp_path, 1001).exists()
    with pytest.raises(SystemExit) as e:
        main(["--root", str(tmp_path), "--train", "2", "--val", "0", "--look-around", "0.25"])
    assert e.value.code == 2
    with pytest.raises(SystemExit):
        main(["--root", str(tmp_path), "--look-around", "2"])


def test_inset_bake_keeps_bake_rays_off_neighbouring_surfaces(tmp_path):
    """Generators 1.0/1.1 start a vertex's light-baking rays 4 mm along its normal; at an edge
    where its surface meets another (wall on floor, cabinet side on floor) that start is still on
    the other surface, which the rays hit at once: a dark crease. The inset starts (1.2) must
    leave few vertices there, and where the room's images change they must get lighter (seed
    1003's 30 frames at 256x192: 5.4 % of the pixels changed by more than 8 grey levels, 99.9 %
    of those lighter). inset_bake=False is the default (the 1.1 images: byte for byte the same as
    the 1.1 code's for seed 1003, checked when 1.2 was written)."""
    import cv2
    layout = S._build_layout(np.random.default_rng([5, 0]), T.scan_textures(S.default_textures_dir()))
    tris, nrm, *_ = layout.soup.arrays()
    r = S._Renderer(layout, (64, 48), S.default_K((64, 48)), np.random.default_rng([5, 2]), False)
    on_surface = {}
    for inset in (False, True):
        n, inv, origin = S.bake_points(tris, nrm, inset)
        assert len(inv) == len(tris) * 3 and inv.max() == len(n) - 1
        helper = np.where(np.abs(n[:, 2:3]) < 0.9, np.array([[0, 0, 1.0]]), np.array([[1.0, 0, 0]]))
        t1 = np.cross(n, helper)
        t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
        t2 = np.cross(n, t1)
        t_min = np.full(len(n), np.inf)
        for d in (n, 0.3 * n + t1, 0.3 * n - t1, 0.3 * n + t2, 0.3 * n - t2):   # up and four grazing rays
            d = d / np.linalg.norm(d, axis=1, keepdims=True)
            t_min = np.minimum(t_min, r.scene.cast_rays(np.concatenate([origin, d], 1).astype(np.float32))["t_hit"])
        on_surface[inset] = float(np.mean(t_min < 1e-3))
    assert on_surface[False] > 0.15 and on_surface[True] < 0.05, on_surface
    imgs = {}
    for inset in (None, False, True):
        kw = {} if inset is None else {"inset_bake": inset}
        out = tmp_path / f"room_{inset}"
        S.generate_scene(out, seed=5, frames=2, size_wh=(96, 72), progress=False, noise=False, **kw)
        imgs[inset] = [cv2.imread(str(p)) for p in sorted((out / "rgb").glob("*.jpg"))]
        assert json.loads((out / "scene.json").read_text())["inset_bake"] is bool(inset)
    assert all(np.array_equal(a, b) for a, b in zip(imgs[None], imgs[False]))
    # where the images change, they get lighter: the creases were missing light
    change = np.stack(imgs[True]).astype(float).mean(-1) - np.stack(imgs[False]).astype(float).mean(-1)
    changed = np.abs(change) > 8
    assert changed.mean() > 0.005 and np.mean(change[changed] > 0) > 0.95
