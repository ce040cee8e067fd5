"""TSDF fusion, hint rendering, the half-voxel offset, confidence and mesh export."""
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from edge_app.frame import scale_K
from edge_app.geometry import rotation_about
from edge_app.tsdf_map import TsdfConfig, TsdfMap

ROOM_MIN = np.array([-2.0, -1.3, -1.5])
ROOM_MAX = np.array([2.2, 1.2, 2.6])
W, H = 128, 96
K = np.array([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]])


def pose(yaw_deg, pitch_deg=0.0, t=(0.0, 0.0, 0.0)):
    T = np.eye(4)
    T[:3, :3] = rotation_about([0, 1, 0], np.radians(yaw_deg)) @ rotation_about([1, 0, 0], np.radians(pitch_deg))
    T[:3, 3] = t
    return T


def room_depth(world_T_cam, K_33=K, size=(W, H)):
    """Exact z-depth of the inside of an axis-aligned box room (ray-box exit distance)."""
    w, h = size
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.stack([(u - K_33[0, 2]) / K_33[0, 0], (v - K_33[1, 2]) / K_33[1, 1], np.ones((h, w))], -1)
    d = rays @ world_T_cam[:3, :3].T
    o = world_T_cam[:3, 3]
    with np.errstate(divide="ignore"):
        t_hi = np.where(d > 0, (ROOM_MAX - o) / d, np.where(d < 0, (ROOM_MIN - o) / d, np.inf))
    return t_hi.min(-1).astype(np.float32)  # rays have z = 1 in the camera: t is z-depth


def dist_to_room(pts):
    """Distance of points inside the box to its nearest wall (metres)."""
    return np.minimum(pts - ROOM_MIN, ROOM_MAX - pts).min(1)


POSES = [pose(y, p, (0.1 * np.sin(y), 0.05 * p / 10, 0.0)) for y in range(-40, 41, 8) for p in (-10, 0, 10)]


@pytest.fixture(scope="module")
def room_map():
    m = TsdfMap()
    for T in POSES:
        m.integrate(room_depth(T), K, T)
    return m


def test_render_matches_exact_depth_at_fused_and_new_poses(room_map):
    for T in (POSES[5], pose(13, 4, (0.05, -0.02, 0.1))):
        gt = room_depth(T)
        d, c = room_map.render(K, T, (W, H))
        both = (d > 0) & (gt > 0) & (gt < 3.5)
        assert both.sum() / ((gt > 0) & (gt < 3.5)).sum() > 0.95  # coverage
        rel = np.abs(d[both] - gt[both]) / gt[both]
        assert rel.mean() < 0.004 and abs(np.median(d[both] - gt[both])) < 0.002
        assert (c[both] > 0).all() and (c[~(d > 0)] == 0).all()


def test_half_voxel_offset_is_corrected():
    """Open3D's ray cast reads a voxel's value at its centre: sampling the TSDF at the voxel
    corner (offset 0) makes the rendered surface about half a voxel too far; the default
    offset of 0.5 voxel removes that bias."""
    biases = {}
    for off in (0.0, 0.5):
        m = TsdfMap(TsdfConfig(sample_offset_vox=off))
        for T in POSES[:12]:
            m.integrate(room_depth(T), K, T)
        T = POSES[4]
        gt = room_depth(T)
        d, _ = m.render(K, T, (W, H))
        both = (d > 0) & (gt < 3.5)
        biases[off] = float(np.median(d[both] - gt[both]))
    assert biases[0.0] > 0.002  # up to half of 2 cm, depending on the view direction
    assert abs(biases[0.5]) < 0.001


def test_fused_mesh_lies_on_the_walls(room_map, tmp_path):
    mesh = room_map.extract_mesh(colour_by_confidence=True)
    v = np.asarray(mesh.vertices)
    assert len(v) > 1000 and mesh.has_vertex_colors()
    d = dist_to_room(v)
    assert np.median(d) < 0.002 and np.percentile(d, 95) < 0.01
    import open3d as o3d
    path = tmp_path / "m.ply"
    assert o3d.io.write_triangle_mesh(str(path), mesh)
    assert len(o3d.io.read_triangle_mesh(str(path)).triangles) == len(mesh.triangles)
    pts = np.asarray(room_map.sample_points(5000).points)
    assert len(pts) == 5000 and np.median(dist_to_room(pts)) < 0.003


def test_confidence_weighting_is_exactly_the_design_rule():
    """A fronto-parallel wall at depth d seen n times: the voxel on it has weight
    min(1, n * 0.025 * c(d)), c(d) = clamp(1 - (d - 0.5)/(3.5 - 0.5), 0.25, 1)^2; a per-pixel
    confidence multiplies in; the TSDF is the confidence-weighted mean."""
    cfg = TsdfConfig()
    T = np.eye(4)
    d1, d2 = 1.3, 1.31
    depth1 = np.full((H, W), d1, np.float32)
    depth2 = np.full((H, W), d2, np.float32)
    c1 = (1 - (d1 - 0.5) / 3.0) ** 2
    c2 = (1 - (d2 - 0.5) / 3.0) ** 2
    assert cfg.depth_confidence(np.float32(d1)) == pytest.approx(c1, rel=1e-5)
    assert cfg.depth_confidence(np.float32(10.0)) == pytest.approx(0.0625)
    m = TsdfMap(cfg)
    m.integrate(depth1, K, T)
    m.integrate(depth2, K, T, confidence_hw=np.full((H, W), 0.5, np.float32))
    # the voxel sampled at (0.01, 0.01, 1.29) m, next to the optical axis (centre offset 0.5)
    z = 1.29
    vox = np.array([0.01, 0.01, z]) / 0.02 - 0.5
    assert np.allclose(vox, np.rint(vox))
    w = m.sample_weight(np.array([[0.01, 0.01, z]]))[0]
    assert w == pytest.approx(0.025 * c1 + 0.025 * 0.5 * c2, rel=1e-4)
    s1, s2 = (d1 - z) / 0.06, (d2 - z) / 0.06
    expect = (c1 * s1 + 0.5 * c2 * s2) / (c1 + 0.5 * c2)
    keys, tsdf, weight = m.to_arrays()
    vi = np.rint(vox).astype(int)
    key = vi // 8
    row = np.flatnonzero((keys == key).all(1))[0]
    loc = vi - key * 8
    assert tsdf[row, loc[0] + 8 * loc[1] + 64 * loc[2]] == pytest.approx(expect, abs=1e-5)
    # weight caps at 1
    for _ in range(100):
        m.integrate(np.full((H, W), 0.6, np.float32), K, T)
    assert m.sample_weight(np.array([[0.01, 0.01, 0.59]]))[0] == pytest.approx(1.0)


def test_min_confidence_and_depth_range():
    m = TsdfMap()
    T = np.eye(4)
    m.integrate(np.full((H, W), 1.0, np.float32), K, T)       # weight 0.025 * c(1.0)
    d, c = m.render(K, T, (W, H))
    assert (d > 0).mean() > 0.95 and np.median(c[d > 0]) == pytest.approx(0.025 * (1 - 0.5 / 3) ** 2, rel=0.05)
    d, c = m.render(K, T, (W, H), min_confidence=0.025)
    assert (d == 0).all() and (c == 0).all()
    far = TsdfMap()
    far.integrate(np.full((H, W), 3.8, np.float32), K, T)     # beyond depth_max: not fused
    assert far.num_blocks == 0


def test_silhouette_band_withholds_hints_only_at_depth_edges():
    """A step from 1.0 m to 1.3 m in the fused depth: with a 2-pixel band the hint is withheld
    in a band around the step's column and nowhere else; elsewhere the render is unchanged.
    (With a step of 0.5 m or more Open3D's ray cast leaves the far side of the step empty for
    one 8-pixel range-map tile, so there is nothing to withhold.)"""
    m = TsdfMap()
    T = np.eye(4)
    step = np.full((H, W), 1.3, np.float32)
    step[:, :W // 2] = 1.0
    for _ in range(3):
        m.integrate(step, K, T)
    plain, pc = m.render(K, T, (W, H))
    band, bc = m.render(K, T, (W, H), silhouette_band_px=2)
    dropped = (plain > 0) & (band == 0)
    cols = np.nonzero(dropped.any(0))[0]
    assert cols.size and cols.min() >= W // 2 - 4 and cols.max() <= W // 2 + 3
    assert dropped[10:-10].sum(1).min() >= 3                 # every row loses a band of pixels
    keep = band > 0
    assert np.array_equal(band[keep], plain[keep]) and np.array_equal(bc[keep], pc[keep])
    assert (bc[~keep] == 0).all()


def test_new_observations_win_where_the_scene_changed():
    """With the weight capped at 1, a wall that moved is re-learnt: after enough new frames the
    render shows the new surface, not the stale one."""
    T = np.eye(4)
    m = TsdfMap()
    for _ in range(60):
        m.integrate(np.full((H, W), 1.0, np.float32), K, T)
    for _ in range(250):
        m.integrate(np.full((H, W), 0.9, np.float32), K, T)
    d, _ = m.render(K, T, (W, H))
    assert np.median(d[d > 0]) == pytest.approx(0.9, abs=0.01)


@pytest.mark.parametrize("moved", ["away", "closer"])
def test_conflict_decay_lets_a_revisit_overrule_stale_geometry(moved):
    """A wall fused to the weight cap at 1.0 m, then seen at 1.2 m (moved away) or 0.8 m (an
    object in front): with conflict_decay 0.5 the render shows the new surface after 10 frames
    (within 3 cm: the free-space voxels just in front of a new object agree in sign with the
    stale map and keep averaging slowly, 2.6 cm after 10 frames, 0.9 cm after 40); without it
    the stale wall still wins after those 10 frames."""
    T = np.eye(4)
    new_d = 1.2 if moved == "away" else 0.8
    out = {}
    for decay in (1.0, 0.5):
        m = TsdfMap()
        for _ in range(60):
            m.integrate(np.full((H, W), 1.0, np.float32), K, T)
        for _ in range(10):
            m.integrate(np.full((H, W), new_d, np.float32), K, T, conflict_decay=decay)
        d, _ = m.render(K, T, (W, H))
        out[decay] = np.median(d[d > 0])
    assert out[0.5] == pytest.approx(new_d, abs=0.03)
    assert abs(out[1.0] - new_d) > 0.15


def test_bad_input_is_refused():
    m = TsdfMap()
    with pytest.raises(ValueError, match="not finite"):
        m.integrate(np.ones((H, W), np.float32), K, np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="confidence"):
        m.integrate(np.ones((H, W), np.float32), K, np.eye(4), np.ones((2, 2), np.float32))
    with pytest.raises(ValueError, match="HxW"):
        m.integrate(np.ones((H, W, 1), np.float32), K, np.eye(4))
    with pytest.raises(ValueError, match="voxel_size_m"):
        TsdfConfig(voxel_size_m=0)
    # NaN and negative depth pixels are ignored, not fused
    dep = np.full((H, W), 1.0, np.float32)
    dep[:10] = np.nan
    dep[10:20] = -1
    m.integrate(dep, K, np.eye(4))
    keys, tsdf, weight = m.to_arrays()
    assert np.isfinite(tsdf).all() and np.isfinite(weight).all()
    d, c = m.render(K, np.eye(4), (W, H))
    assert np.isfinite(d).all() and np.isfinite(c).all()


def test_render_never_stalls_from_any_pose():
    """Regression: Open3D's ray cast could run for minutes when given blocks that straddle the
    camera plane. Render from poses inside and around the fused geometry in a child process
    with a time limit."""
    from tests.conftest import REPO
    script = textwrap.dedent(f"""
        import sys, numpy as np
        sys.path.insert(0, {str(REPO)!r})
        from tests.test_tsdf_map import room_depth, POSES, K, W, H
        from edge_app.tsdf_map import TsdfMap
        from edge_app.geometry import rotation_about
        m = TsdfMap()
        for T in POSES:
            m.integrate(room_depth(T), K, T)
        rng = np.random.default_rng(0)
        for i in range(150):
            T = np.eye(4)
            T[:3, :3] = rotation_about(rng.normal(size=3), rng.uniform(0, np.pi))
            T[:3, 3] = rng.uniform([-2.3, -1.5, -1.8], [2.5, 1.5, 2.9])
            m.render(K, T, (W, H))
        print("ok")
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr[-2000:]


def test_fuse_and_render_real_7scenes(seven_scenes_path):
    """Issue 3's real-data check: fuse the registered ground truth of all 200 dev frames at
    256x192, render at every 5th frame's pose, Abs Rel against that frame's ground truth on the
    pixels both have (goal 0.01). Measured: the paper's renderer 0.0167 at 99.5 % coverage
    (half the error in 1 % of the pixels, at silhouettes); with a 2-pixel silhouette band
    withheld 0.0094 at 88 % coverage."""
    import cv2
    from edge_app.datasets import open_sequence
    seq = open_sequence(seven_scenes_path)
    m = TsdfMap()
    frames = []
    for i in range(len(seq)):
        f = seq.read(i)
        d = cv2.resize(f.depth_hw, (256, 192), interpolation=cv2.INTER_NEAREST)
        Kf = scale_K(f.K_33, f.size_wh, (256, 192))
        m.integrate(d, Kf, f.world_T_cam)
        frames.append((d, Kf, f.world_T_cam))
    out = {}
    for band in (0, 2):
        rels, cover = [], []
        for d, Kf, T in frames[::5]:
            r, _ = m.render(Kf, T, (256, 192), min_confidence=0.025, silhouette_band_px=band)
            both = (r > 0) & (d > 0)
            rels.append(np.mean(np.abs(r[both] - d[both]) / d[both]))
            cover.append(both.sum() / (d > 0).sum())
        out[band] = (np.mean(rels), np.mean(cover))
    assert out[0][0] < 0.02 and out[0][1] > 0.95
    assert out[2][0] <= 0.01 and out[2][1] > 0.85


def test_weight_lookup_table_agrees_with_the_hash_map(room_map, monkeypatch):
    """`sample_weight` reads block indices from a dense table over the map's bounding box; past
    `LOOKUP_MAX_CELLS` it falls back to Open3D's hash map. Both give the same weights, for
    points on the surface, in free space, at negative coordinates and far outside the map."""
    import edge_app.tsdf_map as tm
    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.uniform(-4, 4, (20000, 3)), rng.uniform(-40, 40, (2000, 3)),
                          room_map.sample_points(5000).points])
    via_table = room_map.sample_weight(pts)
    assert room_map._block_lookup() is not None
    m2 = TsdfMap.from_arrays(room_map.config, *room_map.to_arrays())
    monkeypatch.setattr(tm, "LOOKUP_MAX_CELLS", 0)
    assert m2._block_lookup() is None
    via_hash = m2.sample_weight(pts)
    assert (via_table[-5000:] > 0).mean() > 0.9 and (via_table[:20000] == 0).mean() > 0.3
    np.testing.assert_array_equal(via_table, via_hash)


def test_fusing_and_rendering_wait_for_the_maps_lock():
    """A map may be shared between threads (a revisit's background relocalisation renders the
    stored map while the pipeline fuses into it): integrate and render hold the map's lock, so
    while another thread holds it they wait, and they finish once it is released."""
    import threading
    m = TsdfMap(TsdfConfig(voxel_size_m=0.04))
    T = pose(0)
    m.integrate(room_depth(T), K, T)
    done = {"render": threading.Event(), "integrate": threading.Event()}
    calls = {"render": lambda: m.render(K, T, (W, H)), "integrate": lambda: m.integrate(room_depth(T), K, T)}
    for name, call in calls.items():
        with m._lock:
            th = threading.Thread(target=lambda: (call(), done[name].set()))
            th.start()
            th.join(0.5)
            assert not done[name].is_set(), f"{name} ran while another thread held the map's lock"
        th.join(30)
        assert done[name].is_set()
    assert m.frames_integrated == 2


def test_fusing_stored_blocks_again_does_not_grow_the_hash_map():
    """Open3D grows its hash map when its size plus the number of keys asked for exceeds the
    capacity, found or not; `integrate` asks only for the missing ones. A map at 2/3 of its
    capacity fused from the same pose again (every block already stored) keeps its capacity,
    and its voxels are those of a map that had room to spare."""
    T = pose(10, 5)
    d = room_depth(T)
    n = TsdfMap(block_count=1 << 14)
    n.integrate(d, K, T)
    blocks = n.num_blocks
    maps = {"tight": TsdfMap(block_count=int(1.5 * blocks)), "roomy": TsdfMap(block_count=1 << 14)}
    caps = {}
    for name, m in maps.items():
        m.integrate(d, K, T)
        caps[name] = m.vbg.hashmap().capacity()
        m.integrate(d, K, T, conflict_decay=0.5)
        assert m.num_blocks == blocks
    assert maps["tight"].vbg.hashmap().capacity() == caps["tight"] < 2 * blocks
    (ka, ta, wa), (kb, tb, wb) = (maps[k].to_arrays() for k in ("tight", "roomy"))
    oa, ob = np.lexsort(ka.T), np.lexsort(kb.T)
    assert np.array_equal(ka[oa], kb[ob]) and np.array_equal(ta[oa], tb[ob]) and np.array_equal(wa[oa], wb[ob])


def test_fusion_in_chunks_of_blocks_equals_one_pass():
    """Fusion runs its per-voxel update over a few blocks at a time (cache-sized temporaries):
    the map must come out bit for bit as from one pass over all blocks, with per-pixel
    confidences and with conflict decay carving through stored blocks."""
    rng = np.random.default_rng(3)
    conf_hw = rng.uniform(0.2, 1.0, (H, W)).astype(np.float32)

    def fused(chunk):
        m = TsdfMap()
        m.fuse_chunk_blocks = chunk
        counts = [m.integrate(room_depth(T), K, T, confidence_hw=conf_hw) for T in POSES[:6]]
        # the revisit sees an object 0.8 m in front of the camera: carving through stored blocks
        counts.append(m.integrate(np.minimum(room_depth(POSES[2]), np.float32(0.8)), K, POSES[2],
                                  conflict_decay=0.5))
        return m.to_arrays(), counts, m.num_blocks

    (keys_a, tsdf_a, w_a), counts_a, n_a = fused(10 ** 9)
    (keys_b, tsdf_b, w_b), counts_b, n_b = fused(7)
    assert n_a > 100          # many chunks of 7 blocks
    assert counts_a == counts_b and counts_a[-1] > 0
    assert np.array_equal(keys_a, keys_b) and np.array_equal(tsdf_a, tsdf_b) and np.array_equal(w_a, w_b)
