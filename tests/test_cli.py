import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from edge_app.cli import main
from edge_app.datasets import open_sequence
from tests.conftest import ICL_NUIM

SUBCOMMANDS = [[], ["data"], ["data", "info"], ["data", "convert"], ["sim"], ["sim", "scene"],
               ["sim", "replay"], ["eval"], ["eval", "depth"], ["eval", "mesh"], ["demo"]]


@pytest.mark.parametrize("words", SUBCOMMANDS, ids=lambda w: " ".join(w) or "top")
def test_every_subcommand_has_help(words, capsys):
    with pytest.raises(SystemExit) as e:
        main(words + ["--help"])
    assert e.value.code == 0
    assert "usage: edge-app" in capsys.readouterr().out


def test_console_script_installed():
    exe = Path(sys.executable).with_name("edge-app")
    r = subprocess.run([str(exe), "data", "info", "/no/such/folder"], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip() == "edge-app: error: /no/such/folder: no such folder"


def test_the_parser_imports_no_heavy_runtime():
    """Every command builds the whole parser first, so building it must not import Open3D,
    onnxruntime or torch (seconds each): `edge-app devices --timeout 2` once took 8-12 s on a slow
    machine because the parser's --rooms default imported the pipeline (2026-12-23)."""
    code = ("import sys; from edge_app.cli import build_parser; build_parser(); "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'open3d', 'onnxruntime', 'torch'}))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert r.stdout.strip() == "[]", r.stdout


def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["data", "info", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("edge-app: error:") and "unknown dataset format" in err and "\n" not in err
    assert main(["eval", "depth", "--dataset", str(tmp_path / "empty"), "--pred", str(tmp_path)]) == 2
    assert main(["eval", "mesh", "--pred", str(tmp_path / "a.ply"), "--ref", str(tmp_path / "b.ply")]) == 2
    assert "a.ply: no such mesh file" in capsys.readouterr().err
    assert main(["sim", "replay", str(tmp_path / "empty"), "--faults", "drop=2"]) == 2


def test_info_and_replay(plane_sequence, tmp_path, capsys):
    seq, frames = plane_sequence
    assert main(["data", "info", str(seq.path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["format"] == "own" and info["frames"] == len(frames) and info["fps"] == 30.0
    out = tmp_path / "replay.json"
    assert main(["sim", "replay", str(seq.path), "-q", "--faults", "nan_pose=1", "--json", str(out)]) == 0
    stats = json.loads(out.read_text())
    assert stats["yielded"] == len(frames) and stats["valid_pose"] == 0 and stats["nan_pose"] == len(frames)


def test_convert_real_open3d_layout_to_own(tmp_path):
    if not (ICL_NUIM / "trajectory.log").is_file():
        pytest.skip(f"ICL-NUIM data not present at {ICL_NUIM}")
    dst = tmp_path / "own"
    assert main(["data", "convert", str(ICL_NUIM), str(dst), "-q"]) == 0
    src, got = open_sequence(ICL_NUIM), open_sequence(dst)
    assert got.format_name == "own" and len(got) == len(src) == 211
    for i in (0, 105, 210):
        a, b = src.read(i), got.read(i)
        assert a.frame_id == b.frame_id
        np.testing.assert_allclose(a.world_T_cam, b.world_T_cam)
        np.testing.assert_array_equal(a.depth_hw, b.depth_hw)  # mm in, mm out
    assert main(["data", "convert", str(ICL_NUIM), str(dst), "-q"]) == 2  # refuses to overwrite


def test_eval_depth_on_real_data_scaled_ground_truth(seven_scenes_path, tmp_path, capsys):
    """The issue's acceptance check: a prediction of 1.1 x ground truth on the 7-Scenes dev
    folder scores Abs Rel 0.100 and delta<1.05 of 0."""
    seq = open_sequence(seven_scenes_path)
    pred = tmp_path / "pred"
    pred.mkdir()
    for i in range(len(seq)):
        f = seq.read(i)
        np.save(pred / f"{f.frame_id}.npy", (f.depth_hw * np.float32(1.1)).astype(np.float32))
    out = tmp_path / "m.json"
    assert main(["eval", "depth", "--dataset", str(seven_scenes_path), "--pred", str(pred), "-q",
                 "--json", str(out)]) == 0
    m = json.loads(out.read_text())
    assert {"abs_diff", "abs_rel", "sq_rel", "rmse", "log_rmse", "a5", "a10", "a25", "frames"} <= set(m)
    assert m["frames"] == 200
    assert f"{m['abs_rel']:.3f}" == "0.100" and abs(m["abs_rel"] - 0.1) < 1e-6
    assert m["a5"] == 0.0 and m["a25"] == 100.0
    assert "Abs Rel" in capsys.readouterr().out
