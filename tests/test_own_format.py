import errno
import json

import numpy as np
import pytest

import edge_app.depth_io as depth_io
from edge_app.datasets import DatasetError, OwnSequence, SequenceWriter, detect_format, write_sequence
from edge_app.depth_io import FrameReadError
from tests.conftest import plane_frames


def test_roundtrip_png_is_exact(plane_sequence):
    seq, frames = plane_sequence
    assert detect_format(seq.path) is OwnSequence
    assert len(seq) == len(frames) and seq.frame_ids() == [f.frame_id for f in frames]
    for f, g in zip(frames, seq):
        np.testing.assert_array_equal(g.rgb_hw3, f.rgb_hw3)
        np.testing.assert_allclose(g.K_33, f.K_33)
        np.testing.assert_allclose(g.world_T_cam, f.world_T_cam)
        assert g.timestamp_s == pytest.approx(f.timestamp_s)
        # depth is stored in millimetres: at most half a millimetre of rounding
        assert np.abs(g.depth_hw - f.depth_hw).max() <= 0.0005 + 1e-6
    assert seq.header["complete"] and seq.header["frames"] == len(frames)


def test_jpeg_colour_close_and_no_pose_and_nan_pose(tmp_path):
    frames = plane_frames(n=3)
    frames[1].world_T_cam = None
    frames[2].world_T_cam = np.full((4, 4), np.nan)
    frames[2].depth_hw = None
    write_sequence(frames, tmp_path / "s")
    seq = OwnSequence(tmp_path / "s")
    g = [seq.read(i) for i in range(3)]
    assert np.median(np.abs(g[0].rgb_hw3.astype(int) - frames[0].rgb_hw3)) <= 4  # JPEG q95
    assert g[0].has_valid_pose and g[1].world_T_cam is None and g[2].world_T_cam is None
    assert g[2].depth_hw is None
    rec = [json.loads(line) for line in (tmp_path / "s/frames.jsonl").read_text().splitlines()]
    assert rec[2]["world_T_cam"] is None  # NaN never reaches the file as non-standard JSON


def test_imu_roundtrip(tmp_path):
    imu = np.column_stack([np.arange(10) / 200.0, np.random.default_rng(0).normal(size=(10, 6))])
    with SequenceWriter(tmp_path / "s") as w:
        w.add(plane_frames(n=1)[0])
        w.add_imu(imu[:4])
        w.add_imu(imu[4:])
    got = OwnSequence(tmp_path / "s").imu_samples()
    np.testing.assert_allclose(got, imu, rtol=1e-8)
    assert OwnSequence(tmp_path / "s").info()["imu_samples"] == 10


def test_cut_off_recording_reads_up_to_last_complete_frame(tmp_path):
    frames = plane_frames(n=4)
    w = SequenceWriter(tmp_path / "s")
    for f in frames:
        w.add(f)
    w._lines.flush()
    # simulate a crash: no close(), and half a line at the end
    with open(tmp_path / "s/frames.jsonl", "a") as fh:
        fh.write('{"id": 4, "t": 0.13')
    seq = OwnSequence(tmp_path / "s")
    assert len(seq) == 4 and not seq.header["complete"]
    assert seq.read(3).frame_id == 3


def test_full_disk_keeps_saved_frames(tmp_path, monkeypatch):
    frames = plane_frames(n=5)
    real = depth_io._write_atomic
    calls = {"n": 0}

    def flaky(path, data):
        calls["n"] += 1
        if calls["n"] > 6:  # 2 files per frame: the 4th frame's colour hits a full disk
            raise OSError(errno.ENOSPC, "No space left on device")
        real(path, data)

    monkeypatch.setattr(depth_io, "_write_atomic", flaky)
    w = SequenceWriter(tmp_path / "s")
    with pytest.raises(OSError, match="disk full.*3 frames are saved"):
        for f in frames:
            w.add(f)
    assert len(OwnSequence(tmp_path / "s")) == 3


def test_bad_folders_give_clear_errors(tmp_path):
    write_sequence(plane_frames(n=2), tmp_path / "s")
    with pytest.raises(DatasetError, match="not empty"):
        SequenceWriter(tmp_path / "s")
    (tmp_path / "other").mkdir()
    (tmp_path / "other/keep.txt").write_text("x")
    with pytest.raises(DatasetError, match="not an edge-app-sequence"):
        SequenceWriter(tmp_path / "other", overwrite=True)
    assert (tmp_path / "other/keep.txt").exists()

    w = SequenceWriter(tmp_path / "dup")
    w.add(plane_frames(n=1)[0])
    with pytest.raises(DatasetError, match="duplicate frame id 0"):
        w.add(plane_frames(n=1)[0])

    hdr = tmp_path / "s/sequence.json"
    good = hdr.read_text()
    hdr.write_text(good.replace('"version": 1', '"version": 99'))
    with pytest.raises(DatasetError, match="version 99"):
        OwnSequence(tmp_path / "s")
    hdr.write_text("{not json")
    with pytest.raises(DatasetError, match="corrupt header"):
        OwnSequence(tmp_path / "s")
    hdr.write_text(good)

    lines = (tmp_path / "s/frames.jsonl").read_text().splitlines()
    (tmp_path / "s/frames.jsonl").write_text("garbage\n" + lines[1] + "\n")
    with pytest.raises(DatasetError, match="frames.jsonl:1"):
        OwnSequence(tmp_path / "s")
    (tmp_path / "s/frames.jsonl").write_text("\n".join(lines) + "\n")

    (tmp_path / "s/rgb/000001.jpg").write_bytes(b"\xff\xd8 not a jpeg")
    seq = OwnSequence(tmp_path / "s")
    with pytest.raises(FrameReadError, match="000001.jpg"):
        seq.read(1)
    (tmp_path / "s/depth/000000.png").unlink()
    with pytest.raises(FrameReadError, match="000000.png: depth file missing"):
        seq.read(0)
