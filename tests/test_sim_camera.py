import time

import numpy as np
import pytest

from edge_app.datasets import OwnSequence, write_sequence
from edge_app.depth_io import FrameReadError
from edge_app.geometry import invert_T
from sim.camera import FaultConfig, SimulatedCamera
from tests.conftest import plane_frames


@pytest.fixture
def long_seq(tmp_path):
    write_sequence(plane_frames(n=120, size_wh=(32, 24), step_m=0.01), tmp_path / "s", rgb_ext=".png")
    return OwnSequence(tmp_path / "s")


def test_clean_replay_is_the_recording(long_seq):
    cam = SimulatedCamera(long_seq)
    out = list(cam)
    assert [f.frame_id for f in out] == long_seq.frame_ids()
    for f, g in zip(out[:5], long_seq):
        np.testing.assert_array_equal(f.world_T_cam, g.world_T_cam)
        np.testing.assert_array_equal(f.rgb_hw3, g.rgb_hw3)
    assert cam.stats == {"read": 120, "yielded": 120}
    assert len(SimulatedCamera(long_seq, start=10, stop=50, step=2)) == 20


def test_dropped_frames(long_seq):
    cam = SimulatedCamera(long_seq, faults=FaultConfig(drop=0.3), seed=1)
    ids = [f.frame_id for f in cam]
    assert cam.stats["dropped"] == 120 - len(ids) and 20 < cam.stats["dropped"] < 55
    assert ids == sorted(ids)


def test_repeated_and_disordered_timestamps(long_seq):
    cam = SimulatedCamera(long_seq, faults=FaultConfig(repeat_timestamp=0.2, disorder=0.1), seed=2)
    out = list(cam)
    assert len(out) == 120
    ts = np.array([f.timestamp_s for f in out])
    assert (np.diff(ts) == 0).sum() >= cam.stats["repeated_timestamp"] - cam.stats["disordered"] > 0
    assert (np.diff(ts) < 0).sum() > 0 and cam.stats["disordered"] > 0
    ids = [f.frame_id for f in out]
    assert sorted(ids) == list(range(120)) and ids != sorted(ids)
    # each frame marked disordered arrives right after the frame captured after it
    late = [k for k, f in enumerate(out) if "disordered" in f.meta.get("faults", [])]
    assert len(late) == cam.stats["disordered"]
    assert all(k > 0 and out[k - 1].frame_id == out[k].frame_id + 1 for k in late)


def test_nan_poses_and_tracking_loss(long_seq):
    cam = SimulatedCamera(long_seq, faults=FaultConfig(nan_pose=0.1, tracking_loss=0.05,
                                                       tracking_loss_frames=10), seed=3)
    out = list(cam)
    nan = [f for f in out if f.world_T_cam is not None and np.isnan(f.world_T_cam).all()]
    lost = [f for f in out if f.world_T_cam is None]
    assert len(nan) == cam.stats["nan_pose"] > 0 and not any(f.has_valid_pose for f in nan)
    assert len(lost) == cam.stats["tracking_lost"] >= 10
    # tracking loss comes in stretches of consecutive frames
    lost_ids = [f.frame_id for f in lost]
    assert any(lost_ids[k + 9] - lost_ids[k] == 9 for k in range(len(lost_ids) - 9))
    assert sum(f.has_valid_pose for f in out) == 120 - len(nan) - len(lost)


def test_corrupt_images(long_seq):
    cam = SimulatedCamera(long_seq, faults=FaultConfig(corrupt=0.5), seed=4)
    out = list(cam)
    garbled = [f for f in out if "corrupt" in f.meta.get("faults", [])]
    assert cam.stats.get("corrupt_undecodable", 0) + cam.stats.get("corrupt_garbled", 0) > 40
    assert len(out) == 120 - cam.stats.get("corrupt_undecodable", 0)
    for f in garbled:
        clean = long_seq.read(long_seq.index_of(f.frame_id)).rgb_hw3
        assert f.rgb_hw3.shape == clean.shape and not np.array_equal(f.rgb_hw3, clean)
    with pytest.raises(FrameReadError, match="corrupt"):
        for _ in SimulatedCamera(long_seq, faults=FaultConfig(corrupt=1.0), seed=5, on_error="raise"):
            pass


def _rel_motion(a, b):
    d = invert_T(a) @ b
    ang = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
    return np.linalg.norm(d[:3, 3]), ang


def test_pose_noise_and_drift(long_seq):
    clean = [f.world_T_cam for f in long_seq]
    noisy = [f.world_T_cam for f in SimulatedCamera(long_seq, faults=FaultConfig(
        pose_noise_t_m=0.01, pose_noise_r_deg=0.5), seed=6)]
    errs = np.array([_rel_motion(a, b) for a, b in zip(clean, noisy)])
    # |N(0, s^2 I3)| has mean s * 1.596
    assert 0.012 < errs[:, 0].mean() < 0.020 and 0.6 < errs[:, 1].mean() < 1.0
    drift = [f.world_T_cam for f in SimulatedCamera(long_seq, faults=FaultConfig(
        drift_t_m_per_s=0.1, drift_r_deg_per_s=2.0), seed=7)]
    errs = np.array([_rel_motion(a, b) for a, b in zip(clean, drift)])
    t_s = np.array([f.timestamp_s for f in long_seq])
    # the rotation drift's angle grows at the set rate (2 deg/s) with time
    np.testing.assert_allclose(errs[:, 1], 2.0 * t_s, atol=1e-6)
    assert errs[-1, 0] > errs[10, 0] > 0


def test_recorded_rate_paces_and_drops_when_consumer_is_slow(long_seq):
    # 40 frames at their own 30 Hz: a consumer that takes them at once gets every one, paced. (At
    # 120 Hz, a loaded CI machine reading a frame in over 8 ms lost 11 of 40 as late, 2026-12-23.)
    cam = SimulatedCamera(long_seq, rate="recorded", speed=1.0, stop=40)
    t0 = time.monotonic()
    n = sum(1 for _ in cam)
    elapsed = time.monotonic() - t0
    assert n == 40 and elapsed >= 39 / 30 * 0.95, (n, cam.stats, elapsed)
    slow = SimulatedCamera(long_seq, rate="recorded", speed=4.0, stop=40)
    got = 0
    for _ in slow:
        got += 1
        time.sleep(0.03)  # consumer needs ~3.6 frame intervals per frame
    assert slow.stats["late_dropped"] > 10 and got + slow.stats["late_dropped"] == 40


def test_unreadable_frames_are_skipped_or_raised(long_seq):
    (long_seq.path / "rgb/000005.png").write_bytes(b"garbage")
    cam = SimulatedCamera(long_seq)
    ids = [f.frame_id for f in cam]
    assert 5 not in ids and len(ids) == 119 and cam.stats["read_errors"] == 1
    with pytest.raises(FrameReadError, match="000005.png"):
        list(SimulatedCamera(long_seq, on_error="raise"))


def test_fault_spec_parsing_and_validation():
    fc = FaultConfig.parse("drop=0.1, nan_pose=0.05,noise_t=0.01,loss=0.02,loss_frames=12")
    assert fc.drop == 0.1 and fc.pose_noise_t_m == 0.01 and fc.tracking_loss_frames == 12 and fc.any
    assert not FaultConfig.parse("").any
    with pytest.raises(ValueError, match="bad fault 'bogus=1'"):
        FaultConfig.parse("bogus=1")
    with pytest.raises(ValueError, match="not a number"):
        FaultConfig.parse("drop=lots")
    with pytest.raises(ValueError, match="probability"):
        FaultConfig(drop=1.5)
    with pytest.raises(ValueError, match=">= 0"):
        FaultConfig(pose_noise_t_m=-1)


def test_same_seed_same_faults(long_seq):
    spec = FaultConfig(drop=0.2, nan_pose=0.1, pose_noise_t_m=0.01)
    a = [(f.frame_id, f.world_T_cam) for f in SimulatedCamera(long_seq, faults=spec, seed=9)]
    b = [(f.frame_id, f.world_T_cam) for f in SimulatedCamera(long_seq, faults=spec, seed=9)]
    assert [x[0] for x in a] == [x[0] for x in b]
    for (_, p), (_, q) in zip(a, b):
        np.testing.assert_array_equal(p, q)


def test_simulated_camera_is_a_frame_source(long_seq):
    from edge_app.source import FrameSource
    cam = SimulatedCamera(long_seq)
    assert isinstance(cam, FrameSource)
    it = iter(cam)
    next(it)
    cam.close()
    assert list(it) == [] and cam.stats["yielded"] == 1
    cam.close()
