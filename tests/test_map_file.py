"""Map file format (edge_app/map_file.py, MAP_FORMAT.md) and the per-location map store
(edge_app/map_store.py): round trip, quantisation bounds, refusals that leave files untouched,
name validation, store operations, disk full, and a SIGKILL crash test."""
from __future__ import annotations

import errno
import json
import os
import random
import select
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from edge_app.geometry import rotation_about
from edge_app.map_file import (MAGIC, MapArrays, MapFileError, read_arrays, read_header, read_map,
                               write_map)
from edge_app import map_file
from edge_app.map_store import CURRENT, NEW, PREVIOUS, MapStore, MapStoreError, validate_name

REPO = Path(__file__).resolve().parents[1]
W, H = 256, 192
K = np.array([[200.0, 0, (W - 1) / 2], [0, 200.0, (H - 1) / 2], [0, 0, 1]])
ROOM_MIN = np.array([-1.0, -0.8, -0.3])   # camera inside an axis-aligned room (interior walls)
ROOM_MAX = np.array([1.0, 0.8, 2.2])
CUBE_MIN = np.array([-0.3, 0.1, 1.2])     # and a cube standing in it
CUBE_MAX = np.array([0.2, 0.6, 1.7])


def box_scene_depth(world_T_cam: np.ndarray) -> np.ndarray:
    """Exact z-depth (float32 metres) of the room + cube scene seen with K at W x H."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)
    d = rays_c @ world_T_cam[:3, :3].T
    o = world_T_cam[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        # room interior: the exit distance of the ray through the room slab
        t_room = np.min(np.where(d > 0, (ROOM_MAX - o) * inv, (ROOM_MIN - o) * inv), axis=-1)
        t0 = (CUBE_MIN - o) * inv
        t1 = (CUBE_MAX - o) * inv
        t_near = np.max(np.minimum(t0, t1), axis=-1)
        t_far = np.min(np.maximum(t0, t1), axis=-1)
    hit_cube = (t_near <= t_far) & (t_near > 0)
    t = np.where(hit_cube, np.minimum(t_near, t_room), t_room)
    return t.astype(np.float32)  # rays have z = 1 in the camera: t is the z-depth


def scene_poses(n: int = 4) -> list[np.ndarray]:
    poses = []
    for i in range(n):
        T = np.eye(4)
        T[:3, :3] = rotation_about([0, 1, 0], np.radians(-12 + 8 * i)) @ rotation_about([1, 0, 0], np.radians(4))
        T[:3, 3] = [-0.2 + 0.12 * i, -0.05, 0.0]
        poses.append(T)
    return poses


@pytest.fixture(scope="module")
def small_map():
    from edge_app.tsdf_map import TsdfMap
    m = TsdfMap()
    for T in scene_poses():
        m.integrate(box_scene_depth(T), K, T)
    assert m.num_blocks > 100
    return m


@pytest.fixture(scope="module")
def map_bytes(small_map, tmp_path_factory):
    path = tmp_path_factory.mktemp("mapfile") / "ref.edt"
    write_map(path, small_map, {"model_id": "test-model", "world_frame_id": "wf-test",
                                "sessions": [{"id": "s1", "frames": 4}], "generation": 3})
    return path.read_bytes()


def _write(tmp_path, data: bytes, name="m.edt") -> Path:
    p = tmp_path / name
    p.write_bytes(data)
    return p


# ---------------------------------------------------------------- round trip
def test_round_trip_quantisation_bounds(small_map, tmp_path):
    keys, tsdf, weight = small_map.to_arrays()
    path = tmp_path / "a.edt"
    write_map(path, small_map, {"model_id": "m"})
    m2, header = read_map(path, expect_voxel_size_m=0.02)
    k2, t2, w2 = m2.to_arrays()
    assert m2.num_blocks == small_map.num_blocks == header["n_blocks"]
    assert np.array_equal(k2, keys)
    obs = weight > 0
    assert obs.any() and (~obs).any()
    # tsdf within half a quantisation step of 1/127 where observed, except that small
    # negative values keep their sign (round to -1/127, not 0: the surface topology is kept)
    err = np.abs(t2 - tsdf)
    tiny_neg = obs & (tsdf < 0) & (tsdf > -0.5 / 127)
    assert err[obs & ~tiny_neg].max() <= 0.5 / 127 + 1e-6
    assert err[obs].max() <= 1 / 127 + 1e-6
    assert (t2[obs & (tsdf < 0)] < 0).all() and (t2[obs & (tsdf >= 0)] >= 0).all()
    # weights within the sqrt quantisation: |sqrt(w'/cap) - sqrt(w/cap)| <= 0.5/255
    cap = small_map.config.weight_cap
    assert np.abs(np.sqrt(w2[obs] / cap) - np.sqrt(weight[obs] / cap)).max() <= 0.5 / 255 + 1e-6
    assert (w2[obs] > 0).all()                       # tiny weights survive
    assert (w2[~obs] == 0).all() and (t2[~obs] == 0).all()   # unobserved stay unobserved
    assert m2.config == small_map.config
    # file is much smaller than the float32 arrays
    assert path.stat().st_size < (tsdf.nbytes + weight.nbytes) / 8


def test_tiny_weights_and_extremes_survive(tmp_path):
    from edge_app.tsdf_map import TsdfConfig
    cfg = TsdfConfig()
    keys = np.array([[0, 0, 0], [-3, 5, 2**20]], np.int32)
    tsdf = np.zeros((2, 512), np.float32)
    weight = np.zeros((2, 512), np.float32)
    weight[0, :4] = [1e-9, 1e-4, 0.5, 1.0]
    tsdf[0, :4] = [-1.0, 1.0, 0.3, -0.004]
    tsdf[1, 7] = 0.9  # unobserved voxel with a value: stored as 0
    p = tmp_path / "t.edt"
    write_map(p, MapArrays(cfg, keys, tsdf, weight), {})
    _, k2, t2, w2, h = read_arrays(p)
    order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
    assert np.array_equal(k2, keys[order])
    row = int(np.where((k2 == [0, 0, 0]).all(1))[0][0])
    assert (w2[row, :4] > 0).all() and w2[row, 4:].max() == 0
    assert np.abs(t2[row, :4] - [-1.0, 1.0, 0.3, -0.004]).max() <= 0.5 / 127 + 1e-6
    tsdf[0, 4], weight[0, 4] = -0.001, 0.2      # tiny negative: keeps its sign
    write_map(p, MapArrays(cfg, keys, tsdf, weight), {})
    t3 = read_arrays(p)[2]
    assert t3[row, 4] == np.float32(-1 / 127)
    assert w2[1 - row].max() == 0 and t2[1 - row].max() == 0
    assert h["n_observed_voxels"] == 4


def surface_chamfer_m(mesh_a, mesh_b, n_points: int = 20_000) -> float:
    """Mean of the two mean point-to-surface distances (metres) between two legacy meshes."""
    import open3d as o3d
    o3d.utility.random.seed(0)
    out = []
    for src, dst in ((mesh_a, mesh_b), (mesh_b, mesh_a)):
        pts = np.asarray(src.sample_points_uniformly(n_points).points, dtype=np.float32)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(dst))
        out.append(float(scene.compute_distance(o3d.core.Tensor(pts)).numpy().mean()))
    return sum(out) / 2


def test_mesh_chamfer_under_1mm(small_map, tmp_path):
    from edge_app.metrics import mesh_metrics
    path = tmp_path / "a.edt"
    write_map(path, small_map, {})
    m2, _ = read_map(path)
    mesh_a = small_map.extract_mesh()
    mesh_b = m2.extract_mesh()
    assert len(mesh_a.triangles) > 1000
    # point-to-surface chamfer (sampled points of one mesh against the other's triangles);
    # sampled point-to-point distances would only measure the sampling density
    assert surface_chamfer_m(mesh_a, mesh_b) < 1e-3
    # and the benchmark's metric sees no difference beyond its own sampling floor
    floor = mesh_metrics(mesh_a, mesh_a, n_points=20_000, seed=1)["chamfer"]
    assert mesh_metrics(mesh_b, mesh_a, n_points=20_000, seed=1)["chamfer"] < floor + 1e-3


def test_hint_render_agrees_after_reload(small_map, tmp_path):
    path = tmp_path / "a.edt"
    write_map(path, small_map, {})
    m2, _ = read_map(path)
    T = scene_poses()[1]
    d_a, c_a = small_map.render(K, T, (W, H))
    d_b, c_b = m2.render(K, T, (W, H))
    both = (d_a > 0) & (d_b > 0)
    assert both.mean() > 0.9
    assert np.median(np.abs(d_a[both] - d_b[both])) < 1e-3
    assert np.abs(c_a[both] - c_b[both]).max() < 0.02


def test_header_fields(small_map, tmp_path, map_bytes):
    p = _write(tmp_path, map_bytes)
    h = read_header(p)
    for key in ("format_version", "voxel_size_m", "block_resolution", "trunc_voxels", "sample_offset_vox",
                "weight_cap", "tsdf_config", "world_frame_id", "created_utc", "updated_utc", "n_sessions",
                "sessions", "model_id", "n_blocks", "payload", "generation"):
        assert key in h, key
    assert h["format_version"] == 1 and h["voxel_size_m"] == 0.02 and h["block_resolution"] == 8
    assert h["trunc_voxels"] == 3.0 and h["sample_offset_vox"] == 0.5
    assert h["tsdf_config"] == small_map.config.to_dict()
    assert h["world_frame_id"] == "wf-test" and h["model_id"] == "test-model" and h["generation"] == 3
    assert h["n_sessions"] == 1 and h["sessions"][0]["id"] == "s1"
    assert h["n_blocks"] == small_map.num_blocks
    assert h["created_utc"].endswith("Z")
    assert {"compression", "length", "sha256", "raw_length", "streams"} <= set(h["payload"])
    assert h["file_size_bytes"] == len(map_bytes)
    # layout: magic, version, header length, JSON header
    magic, version, hlen = struct.unpack("<8sII", map_bytes[:16])
    assert magic == MAGIC and version == 1
    assert json.loads(map_bytes[16:16 + hlen])["n_blocks"] == h["n_blocks"]
    assert b"pickle" not in map_bytes[:16 + hlen]


def test_lzma_variant_reads_back(small_map, tmp_path):
    p = tmp_path / "z.edt"
    write_map(p, small_map, {}, compression="lzma")
    _, k2, t2, w2, h = read_arrays(p)
    keys, tsdf, weight = small_map.to_arrays()
    assert h["payload"]["compression"] == "lzma"
    assert np.array_equal(k2, keys) and np.array_equal(w2 > 0, weight > 0)


def test_atomic_write_replaces_and_leaves_no_temp(small_map, tmp_path):
    p = tmp_path / "a.edt"
    write_map(p, small_map, {"generation": 1})
    write_map(p, small_map, {"generation": 2})
    assert read_header(p, verify=True)["generation"] == 2
    assert sorted(x.name for x in tmp_path.iterdir()) == ["a.edt"]


# ---------------------------------------------------------------- refusals
def _refused(path: Path, match: str, **kw):
    before = path.read_bytes()
    with pytest.raises(MapFileError, match=match) as ei:
        read_map(path, **kw)
    assert str(path) in str(ei.value)
    assert path.read_bytes() == before  # left as it is
    return ei.value


def test_truncated_files_refused(tmp_path, map_bytes):
    hlen = struct.unpack("<I", map_bytes[12:16])[0]
    n = len(map_bytes)
    for cut in (0, 5, 12, 16, 16 + hlen // 2, 16 + hlen, 16 + hlen + 10, (16 + hlen + n) // 2, n - 32, n - 1):
        p = _write(tmp_path, map_bytes[:cut], f"cut{cut}.edt")
        _refused(p, "truncated")
        with pytest.raises(MapFileError, match="truncated"):
            read_header(p)


def test_corrupt_payload_refused(tmp_path, map_bytes):
    hlen = struct.unpack("<I", map_bytes[12:16])[0]
    for pos in (16 + hlen + 3, (16 + hlen + len(map_bytes)) // 2, len(map_bytes) - 40, len(map_bytes) - 1):
        bad = bytearray(map_bytes)
        bad[pos] ^= 0x10
        p = _write(tmp_path, bytes(bad), f"flip{pos}.edt")
        _refused(p, "checksum mismatch")
        with pytest.raises(MapFileError, match="checksum mismatch"):
            read_header(p, verify=True)
        read_header(p)  # the fast check only looks at the header


def test_corrupt_header_refused(tmp_path, map_bytes):
    bad = bytearray(map_bytes)
    i = bytes(bad).index(b'"n_blocks"')
    bad[i + 1] = ord("N")             # still JSON, still the right length: checksum catches it
    _refused(_write(tmp_path, bytes(bad), "h1.edt"), "checksum mismatch")
    bad = bytearray(map_bytes)
    bad[16] = ord("}")                # no longer JSON
    p = _write(tmp_path, bytes(bad), "h2.edt")
    _refused(p, "checksum mismatch.*header is unreadable")
    with pytest.raises(MapFileError, match="corrupt header"):
        read_header(p)
    extra = _write(tmp_path, map_bytes + b"\0", "h3.edt")
    _refused(extra, "unexpected bytes")


def test_wrong_magic_version_voxel_refused(tmp_path, map_bytes):
    _refused(_write(tmp_path, b"PK\x03\x04" + map_bytes[4:], "zip.edt"), "bad magic")
    _refused(_write(tmp_path, b"# ply text\n", "txt.edt"), "bad magic")
    v99 = map_bytes[:8] + struct.pack("<I", 99) + map_bytes[12:]
    e = _refused(_write(tmp_path, v99, "v99.edt"), "version 99 not supported")
    assert "supports version(s) 1" in str(e)
    p = _write(tmp_path, map_bytes, "ok.edt")
    _refused(p, r"voxel size 0\.02 m differs from expected 0\.04 m", expect_voxel_size_m=0.04)
    read_map(p, expect_voxel_size_m=0.02)
    with pytest.raises(MapFileError, match="no such file"):
        read_map(tmp_path / "missing.edt")


# ---------------------------------------------------------------- store
def test_validate_name():
    for bad, rule in (("../x", "separator"), ("a/b", "separator"), ("", "non-empty"), ("x" * 65, "at most 64"),
                      (".hidden", "start with '.'"), ("a..b", r"'\.\.'"), ("..", "separator|'..'"),
                      ("kit chen", "only contain"), ("a\\b", "separator"), ("k\0", "only contain")):
        with pytest.raises(ValueError, match=rule):
            validate_name(bad)
    for good in ("kitchen_2-b.v1", "x" * 64, "A", "site-07"):
        assert validate_name(good) == good
    store = MapStore("/nonexistent-root")
    with pytest.raises(ValueError):
        store.load("../etc")


def test_store_save_load_list_info_export_delete(small_map, tmp_path):
    store = MapStore(tmp_path / "maps", session_id="sess-a")
    assert store.list() == []
    r = store.save("kitchen", small_map, {"model_id": "dt-int8-v1", "world_frame_id": "wf-k", "frames": 4})
    assert r["generation"] == 1 and r["sessions"] == 1 and r["blocks"] == small_map.num_blocks
    folder = tmp_path / "maps" / "kitchen"
    assert (folder / CURRENT).is_file() and not (folder / PREVIOUS).exists() and not (folder / NEW).exists()
    r2 = store.save("kitchen", small_map, {"frames": 9})            # same session: updated, not added
    assert r2["generation"] == 2 and r2["sessions"] == 1
    assert (folder / PREVIOUS).is_file()
    r3 = MapStore(tmp_path / "maps").save("kitchen", small_map, {"session_id": "sess-b", "frames": 2})
    assert r3["generation"] == 3 and r3["sessions"] == 2
    m, h = store.load("kitchen", expect_voxel_size_m=0.02)
    assert m.num_blocks == small_map.num_blocks
    assert h["generation"] == 3 and h["model_id"] == "dt-int8-v1" and h["world_frame_id"] == "wf-k"
    assert [s["id"] for s in h["sessions"]] == ["sess-a", "sess-b"] and h["sessions"][0]["frames"] == 9
    assert h["created_utc"] <= h["updated_utc"]
    store.save("garage", small_map, {})
    rows = store.list()
    assert [r["name"] for r in rows] == ["garage", "kitchen"]
    k = rows[1]
    assert k["error"] is None and k["blocks"] == small_map.num_blocks and k["sessions"] == 2
    assert k["model_id"] == "dt-int8-v1" and k["size_bytes"] == (folder / CURRENT).stat().st_size
    assert k["generation"] == 3 and k["has_previous"] is True
    json.dumps(rows)
    info = store.info("kitchen")
    assert info["file"] == CURRENT and info["previous"]["generation"] == 2 and info["n_blocks"] == m.num_blocks
    json.dumps(info)
    out = store.export("kitchen", tmp_path / "out" / "kitchen.ply")
    assert out["triangles"] > 1000 and Path(out["path"]).stat().st_size > 0
    import open3d as o3d
    mesh = o3d.io.read_triangle_mesh(out["path"])
    assert len(mesh.triangles) == out["triangles"] and mesh.has_vertex_colors()
    d = store.delete("garage")
    assert CURRENT in d["files"] and not (tmp_path / "maps" / "garage").exists()
    assert [r["name"] for r in store.list()] == ["kitchen"]
    with pytest.raises(MapStoreError, match="no location"):
        store.load("garage")


def test_store_corrupt_current_refused_then_restored(small_map, tmp_path):
    store = MapStore(tmp_path / "maps")
    store.save("site", small_map, {"tag": "first"})
    store.save("site", small_map, {"tag": "second"})
    cur = tmp_path / "maps" / "site" / CURRENT
    data = bytearray(cur.read_bytes())
    data[len(data) // 2] ^= 0xFF
    cur.write_bytes(bytes(data))
    with pytest.raises(MapFileError, match="checksum mismatch") as ei:
        store.load("site")
    msg = str(ei.value)
    assert "previous generation exists" in msg and "restore" in msg and "generation 1" in msg
    assert cur.read_bytes() == bytes(data)          # refused, not touched
    rows = store.list()
    assert rows[0]["name"] == "site" and "checksum mismatch" in rows[0]["error"]
    r = store.restore_previous("site")
    assert r["generation"] == 1 and Path(r["replaced"]).read_bytes() == bytes(data)
    m, h = store.load("site")
    assert h["extra"]["tag"] == "first" and m.num_blocks == small_map.num_blocks
    # saving over a location whose current file is corrupt never pushes the good previous out
    cur.write_bytes(b"garbage")
    store.save("site", small_map, {"tag": "third"})
    _, hp = read_map(tmp_path / "maps" / "site" / PREVIOUS)
    assert hp["extra"]["tag"] == "first"


def test_store_interrupted_between_renames_loads_previous(small_map, tmp_path):
    store = MapStore(tmp_path / "maps")
    store.save("loc", small_map, {"tag": "old"})
    folder = tmp_path / "maps" / "loc"
    # the state after `map.edt -> map.prev.edt` and before `map.edt.new -> map.edt`
    os.replace(folder / CURRENT, folder / PREVIOUS)
    (folder / NEW).write_bytes(b"partial")
    m, h = store.load("loc")
    assert h["extra"]["tag"] == "old" and h["file"] == PREVIOUS
    assert "interrupted" in store.list()[0]["error"]
    store.save("loc", small_map, {"tag": "new"})
    assert store.load("loc")[1]["extra"]["tag"] == "new"
    assert read_header(folder / PREVIOUS)["extra"]["tag"] == "old"
    assert not (folder / NEW).exists()


def test_store_disk_full_keeps_old_map(small_map, tmp_path, monkeypatch):
    store = MapStore(tmp_path / "maps")
    store.save("loc", small_map, {"tag": "old"})
    cur = tmp_path / "maps" / "loc" / CURRENT
    before = cur.read_bytes()

    def full_disk(fd, data):
        os.write(fd, bytes(data[: len(data) // 3]))
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(map_file, "_write_fully", full_disk)
    with pytest.raises(MapStoreError, match=r"disk full \(ENOSPC\).*previous map .*intact"):
        store.save("loc", small_map, {"tag": "new"})
    assert cur.read_bytes() == before
    assert not (tmp_path / "maps" / "loc" / NEW).exists()
    assert not (tmp_path / "maps" / "loc" / PREVIOUS).exists()
    monkeypatch.undo()
    assert store.load("loc")[1]["extra"]["tag"] == "old"


# ---------------------------------------------------------------- crash safety (SIGKILL)
GEN_SRC = r'''
import numpy as np
CRASH_CFG = {"voxel_size_m": 0.02, "block_resolution": 8, "trunc_voxels": 3.0, "weight_cap": 1.0,
             "sample_offset_vox": 0.5}
def crash_arrays(gen):
    """Content that differs per generation (alternating size), so a header from one
    generation with a payload from another is detected."""
    rng = np.random.default_rng(gen)
    nz = 3 + gen % 2
    keys = np.stack(np.meshgrid(np.arange(4), np.arange(4), np.arange(nz), indexing="ij"), -1)
    keys = keys.reshape(-1, 3).astype(np.int32) + np.int32(gen % 5)
    n = len(keys)
    tsdf = rng.uniform(-1, 1, (n, 512)).astype(np.float32)
    weight = rng.uniform(0, 1, (n, 512)).astype(np.float32)
    weight[:, gen % 3::3] = 0
    return keys, tsdf, weight
'''

CHILD_SRC = GEN_SRC + r'''
import sys
from edge_app.map_file import MapArrays
from edge_app.map_store import MapStore
import time
import edge_app.map_store as ms
# slow storage (an SD card): widens the windows "new file written, not yet renamed" and
# "between the two renames" so that kills land in every phase of the protocol
_fsync_dir, _write = ms.fsync_dir, ms.write_bytes_durably
def slow_fsync_dir(path):
    _fsync_dir(path)
    time.sleep(0.015)
def slow_write(path, data):
    _write(path, data)
    time.sleep(0.015)
ms.fsync_dir, ms.write_bytes_durably = slow_fsync_dir, slow_write
store = MapStore(sys.argv[1])
print("ready", flush=True)
gen = int(sys.stdin.readline())
while True:
    store.save(sys.argv[2], MapArrays(CRASH_CFG, *crash_arrays(gen)), {"tag": gen, "session_id": "crash"})
    print("done", gen, flush=True)
    gen += 1
'''


def _spawn_writer(root: Path, name: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, "-c", CHILD_SRC, str(root), name], cwd=str(REPO), env=env,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)


def _wait_ready(proc: subprocess.Popen, timeout_s: float = 60.0) -> None:
    r, _, _ = select.select([proc.stdout], [], [], timeout_s)
    line = proc.stdout.readline() if r else ""
    if line.strip() != "ready":
        proc.kill()
        raise AssertionError(f"writer did not start (got {line!r}, rc {proc.poll()})")


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs POSIX signals")
def test_sigkill_during_saves_always_leaves_a_loadable_map(tmp_path):
    ns: dict = {}
    exec(GEN_SRC, ns)
    crash_arrays, cfg = ns["crash_arrays"], ns["CRASH_CFG"]
    root, name = tmp_path / "maps", "crashsite"
    folder = root / name
    store = MapStore(root)
    store.save(name, MapArrays(cfg, *crash_arrays(0)), {"tag": 0, "session_id": "crash"})
    known = 0
    rng = random.Random(20240531)
    kills = 40
    phases = {"mid_write": 0, "between_renames": 0, "clean": 0}
    saves_done = 0
    nxt = _spawn_writer(root, name)
    try:
        for i in range(kills):
            child = nxt
            _wait_ready(child)
            nxt = _spawn_writer(root, name) if i + 1 < kills else None  # starts while this one runs
            child.stdin.write(f"{known + 1}\n")
            child.stdin.flush()
            time.sleep(rng.uniform(0.0, 0.3))
            os.kill(child.pid, signal.SIGKILL)
            child.wait(timeout=30)
            out = child.stdout.read()
            child.stdout.close()
            child.stdin.close()
            # only whole lines: a kill can cut the writer's last line short (CI, 2026-12-24: "done" alone),
            # and a save whose line was cut is allowed for below (tag == last_done + 1)
            done = [int(line.split()[1]) for line in out.split("\n")[:-1] if line.startswith("done ")]
            saves_done += len(done)
            last_done = done[-1] if done else known
            if not (folder / CURRENT).exists():
                phases["between_renames"] += 1
            elif (folder / NEW).exists():
                phases["mid_write"] += 1
            else:
                phases["clean"] += 1
            m, h = store.load(name)
            tag = h["extra"]["tag"]
            assert tag in (last_done, last_done + 1), (i, tag, last_done, phases)
            keys, tsdf, weight = crash_arrays(tag)
            k2, t2, w2 = m.to_arrays()
            order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
            assert np.array_equal(k2, keys[order])
            obs = weight[order] > 0
            assert np.array_equal(w2 > 0, obs)
            assert np.abs(t2[obs] - tsdf[order][obs]).max() <= 1 / 127 + 1e-6
            known = tag
    finally:
        for p in (nxt,):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    print(f"SIGKILL test: {kills} kills, {saves_done} completed saves, phases at kill {phases}")
    assert saves_done >= kills // 2  # the writer was mostly killed mid-save, not while starting
    assert phases["mid_write"] >= 1 and phases["between_renames"] >= 1, phases
