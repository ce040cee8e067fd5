"""`edge-app fuse`, `maps` and `bench map` end to end on a small analytic room sequence."""
import json

import numpy as np
import pytest

from edge_app.cli import main
from edge_app.datasets import OwnSequence, write_sequence
from edge_app.depth_io import write_depth_png
from edge_app.frame import Frame
from tests.test_tsdf_map import POSES, K, W, H, dist_to_room, room_depth


@pytest.fixture(scope="module")
def room_seq(tmp_path_factory):
    out = tmp_path_factory.mktemp("room") / "seq"
    rgb = np.full((H, W, 3), 128, np.uint8)
    frames = [Frame(rgb, K, T, i / 30, i, room_depth(T)) for i, T in enumerate(POSES)]
    frames[3].world_T_cam = None  # tracking lost on one frame
    write_sequence(frames, out, rgb_ext=".png")
    return out


def test_fuse_gt_twice_then_manage_the_location(room_seq, tmp_path, capsys):
    maps = str(tmp_path / "maps")
    args = ["fuse", "--dataset", str(room_seq), "--depth", "gt", "--location", "room", "--maps", maps, "-q"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "created location room: fused 32 frames (skipped 1 without pose" in out
    size1 = (tmp_path / "maps/room/map.edt").stat().st_size
    assert main(args) == 0
    assert "extended location room" in capsys.readouterr().out
    size2 = (tmp_path / "maps/room/map.edt").stat().st_size
    assert size2 <= 1.10 * size1  # a second pass over the same frames barely grows the map
    assert main(["maps", "info", "room", "--maps", maps, "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["n_sessions"] == 2 and info["model_id"] == "ground-truth" and info["generation"] == 2
    assert main(["maps", "list", "--maps", maps]) == 0
    assert "room" in capsys.readouterr().out
    ply = tmp_path / "room.ply"
    assert main(["maps", "export", "room", str(ply), "--maps", maps]) == 0
    import open3d as o3d
    mesh = o3d.io.read_triangle_mesh(str(ply))
    assert len(mesh.triangles) > 1000 and np.median(dist_to_room(np.asarray(mesh.vertices))) < 0.003
    assert main(["maps", "restore", "room", "--maps", maps]) == 0
    assert main(["maps", "delete", "room", "--maps", maps]) == 0
    assert main(["maps", "info", "room", "--maps", maps]) == 2
    assert "no location 'room'" in capsys.readouterr().err


def test_fuse_predictions_folder_matches_gt(room_seq, tmp_path, capsys):
    seq = OwnSequence(room_seq)
    pred = tmp_path / "pred"
    pred.mkdir()
    for f in seq:
        # predictions at half resolution, as the model writes them, with their K
        write_depth_png(pred / f"{f.frame_id}.png", f.depth_hw[::2, ::2])
    from edge_app.frame import scale_K
    Kh = scale_K(K, (W, H), (W // 2, H // 2))
    (pred / "intrinsics.json").write_text(json.dumps({"width": W // 2, "height": H // 2, "K": Kh.tolist()}))
    (pred / "model.json").write_text(json.dumps({"model_id": "edge-int8-test"}))
    maps = str(tmp_path / "maps")
    assert main(["fuse", "--dataset", str(room_seq), "--depth", str(pred), "--location", "p",
                 "--maps", maps, "-q", "--size", "64x48"]) == 0
    from edge_app.map_store import MapStore
    m, header = MapStore(maps).load("p")
    assert header["model_id"] == "edge-int8-test"
    v = np.asarray(m.extract_mesh().vertices)
    assert np.median(dist_to_room(v)) < 0.005
    assert main(["fuse", "--dataset", str(room_seq), "--depth", str(tmp_path / "nope"), "--location", "p",
                 "--maps", maps]) == 2
    assert "no such prediction folder" in capsys.readouterr().err


def test_bad_location_names_exit_2(room_seq, tmp_path, capsys):
    for bad in ("../x", "a/b", "", "x" * 65, ".hidden"):
        assert main(["fuse", "--dataset", str(room_seq), "--depth", "gt", "--location", bad,
                     "--maps", str(tmp_path), "-q"]) == 2
        assert capsys.readouterr().err.startswith("edge-app: error:")


def test_bench_map_prints_and_writes_json(room_seq, tmp_path, capsys):
    out = tmp_path / "b.json"
    assert main(["bench", "map", "--dataset", str(room_seq), "--repeats", "1", "-q", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "hint render + confidence" in text and "Open3D npz" in text
    r = json.loads(out.read_text())
    assert r["frames"] == 32 and r["blocks"] > 0
    for k in ("integrate", "render_with_confidence", "render_with_confidence_at_hint_size", "mesh_extraction",
              "save", "load", "load_and_first_render", "open3d_ray_cast_alone", "revisit_integrate",
              "revisit_integrate_one_pass"):
        assert r[k]["median_ms"] > 0 and r[k]["p95_ms"] >= r[k]["median_ms"]
    assert r["revisit_integrate"]["n"] == r["frames"] and r["revisit_integrate"]["conflict_decay"] < 1
    assert r["revisit_integrate_vs_one_pass"] > 0 and "in one pass" in text
    assert 0 < r["size_ratio_vs_open3d_npz"] < 0.125
    assert r["render_vs_ray_cast_alone"] > 0 and "ray cast alone" in text
    assert r["machine"]["cores"] >= 1 and "machine: " in text            # timings say where they were taken


def test_allocator_tuning_applies_on_glibc():
    import platform
    from edge_app.alloc import tune_allocator
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        pytest.skip("mallopt tuning is glibc-only")
    assert tune_allocator() is True
