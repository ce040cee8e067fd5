"""Host-only tests of the live OAK source (no device; `dai.Pipeline(False)` only).

depthai 3.12 refuses to create device nodes (Camera, IMU) in a host-only pipeline ("Pipeline is
host only, cannot create device node"), while BasaltVIO (a host node, with its internal Sync) can
be created. The pipeline tests therefore build on a real `dai.Pipeline(False)` with the real
BasaltVIO node, and stand-ins for Camera/IMU that check every call against the real depthai
class and hand out real host-node outputs, so the links land in the real pipeline's graph.
"""
from __future__ import annotations

import math
import os
import time

import cv2
import depthai as dai
import numpy as np
import pytest

from edge_app.datasets import open_sequence
from edge_app.device_config import COLOR_RESOLUTIONS, VIO_ENUM_KEYS, load_all
from edge_app.frame import Frame, scale_K
from edge_app.geometry import invert_T, rotation_about
from edge_app.oak_record import record
from edge_app.oak_source import (CV_R_FLU, Backoff, DeviceError, LatencyEstimator, OakSource,
                                 PoseInterpolator, SessionInfo, Undistorter, WorldAligner,
                                 build_pipeline, calibration_from_json, calibration_to_json,
                                 centre_crop_box, check_device_capabilities, color_intrinsics,
                                 color_T_left_from_calib, config_entry, crop_and_scale_K,
                                 devices_report, distortion_is_zero, flu_to_opencv,
                                 format_devices_report, list_devices, load_calibration_json,
                                 save_calibration_json, stamp_pose, transform_to_T,
                                 vio_pose_to_world_T_color)

CONFIGS = load_all()
A, B, C = dai.CameraBoardSocket.CAM_A, dai.CameraBoardSocket.CAM_B, dai.CameraBoardSocket.CAM_C


def T_of(R=None, t=(0, 0, 0)):
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = t
    return T


# ------------------------------------------------------------------------------- pipeline graph

class _Stub(dai.node.ThreadedHostNode):
    """A host node with one real output: where a stand-in device node's stream comes from."""

    def __init__(self):
        super().__init__()
        self.out = self.createOutput()

    def run(self):
        pass


class _DeviceNodeStandIn:
    """Records calls made on a device node; every method must exist on the real depthai class."""

    def __init__(self, real_cls, pipeline, registry):
        self.real_cls, self._p, self._registry = real_cls, pipeline, registry
        self.calls: list = []
        self._out = None

    def _record(self, name, args, kwargs):
        assert hasattr(self.real_cls, name), f"dai.node.{self.real_cls.__name__} has no method {name}"
        self.calls.append((name, args, kwargs))

    def _new_output(self, tag):
        stub = self._p.create(_Stub)
        self._registry[stub.id] = (self, tag)
        return stub.out

    def build(self, *a, **k):
        self._record("build", a, k)
        return self

    def requestOutput(self, *a, **k):
        self._record("requestOutput", a, k)
        return self._new_output(("requestOutput", a, k))

    @property
    def out(self):
        assert hasattr(self.real_cls, "out")
        if self._out is None:
            self._out = self._new_output("out")
        return self._out

    def __getattr__(self, name):
        if name.startswith("_") or name in ("real_cls", "calls"):
            raise AttributeError(name)
        return lambda *a, **k: self._record(name, a, k)

    def called(self, name):
        return [(a, k) for n, a, k in self.calls if n == name]


class _Spy:
    """Forwards to a real node and records method calls (BasaltVIO has no config getters)."""

    def __init__(self, real):
        self._real, self.calls = real, []

    def __getattr__(self, name):
        attr = getattr(self._real, name)
        if callable(attr) and not isinstance(attr, (dai.Node.Input, dai.Node.Output)):
            def call(*a, **k):
                self.calls.append((name, a, k))
                return attr(*a, **k)
            return call
        return attr


class HostOnlyPipeline:
    """`dai.Pipeline(False)` with stand-ins for the device nodes it cannot create."""

    def __init__(self):
        self.real = dai.Pipeline(False)
        self.registry: dict = {}
        self.created: list = []

    def create(self, cls):
        if cls in (dai.node.Camera, dai.node.IMU):
            node = _DeviceNodeStandIn(cls, self.real, self.registry)
        elif cls is dai.node.BasaltVIO:
            node = _Spy(self.real.create(cls))
        else:
            node = self.real.create(cls)
        self.created.append((cls, node))
        return node

    def of(self, cls):
        return [n for c, n in self.created if c is cls]


def test_device_nodes_cannot_be_created_host_only_but_basaltvio_can():
    p = dai.Pipeline(False)
    with pytest.raises(RuntimeError, match="host only"):
        p.create(dai.node.Camera)
    vio = p.create(dai.node.BasaltVIO)
    assert "BasaltVIO" in [type(n).__name__ for n in p.getAllNodes()]
    assert vio.left.getName() == "left" and vio.imu.getName() == "inIMU"


@pytest.mark.parametrize("model", sorted(CONFIGS))
def test_build_pipeline_graph_per_model(model):
    cfg = CONFIGS[model]
    hp = HostOnlyPipeline()
    graph = build_pipeline(hp, cfg)
    cams = hp.of(dai.node.Camera)
    assert len(cams) == 3 and len(hp.of(dai.node.IMU)) == 1 and len(hp.of(dai.node.BasaltVIO)) == 1
    by_socket = {c.called("build")[0][0][0]: c for c in cams}
    assert set(by_socket) == {getattr(dai.CameraBoardSocket, s) for s in
                              (cfg.color.socket, cfg.mono.left_socket, cfg.mono.right_socket)}

    color = by_socket[getattr(dai.CameraBoardSocket, cfg.color.socket)]
    (_, kb), = color.called("build")
    assert kb["sensorResolution"] == COLOR_RESOLUTIONS[cfg.color.sensor_resolution][:2]
    assert kb["sensorFps"] == cfg.color.fps
    (a, k), = color.called("requestOutput")
    assert a == ((cfg.color.output_width_px, cfg.color.output_height_px),)
    assert k == {"type": dai.ImgFrame.Type.BGR888i, "resizeMode": dai.ImgResizeMode.CROP,
                 "fps": cfg.color.fps, "enableUndistortion": False}
    assert abs(cfg.color.output_width_px / cfg.color.output_height_px - 4 / 3) < 1e-9
    for s in (cfg.mono.left_socket, cfg.mono.right_socket):
        (a, k), = by_socket[getattr(dai.CameraBoardSocket, s)].called("requestOutput")
        assert a == (cfg.mono.output_size_px,) and k["type"] == dai.ImgFrame.Type.GRAY8 and k["fps"] == cfg.mono.fps

    imu = hp.of(dai.node.IMU)[0]
    rates = cfg.imu.rates_for(cfg.device.imu_models[0])
    assert imu.called("enableIMUSensor") == [((getattr(dai.IMUSensor, cfg.imu.accel_sensor), rates.accel_rate_hz), {}),
                                             ((getattr(dai.IMUSensor, cfg.imu.gyro_sensor), rates.gyro_rate_hz), {})]
    assert imu.called("setBatchReportThreshold") == [((cfg.imu.batch_report_threshold,), {})]
    assert imu.called("setMaxBatchReports") == [((cfg.imu.max_batch_reports,), {})]

    vio = hp.of(dai.node.BasaltVIO)[0]
    calls = {n: a for n, a, _ in vio.calls}
    assert calls["setImuUpdateRate"] == (rates.vio_update_rate_hz,)
    vc = calls["setConfig"][0]
    assert isinstance(vc, dai.VioConfig)
    for key, value in cfg.vio.values.items():  # every non-enum field carries the file's value
        if key in VIO_ENUM_KEYS:
            continue
        got = getattr(vc, key)
        if isinstance(value, (list, tuple)):
            np.testing.assert_allclose(got, value, rtol=1e-6)
        elif isinstance(value, float):
            assert got == pytest.approx(value, rel=1e-6), key
        else:
            assert got == value, key
    assert vc.vio_max_states == 3 and vc.optical_flow_detection_grid_size == 50  # not the zero default
    assert set(graph.vio_skipped_keys) == set(VIO_ENUM_KEYS)

    # The real graph: stand-in streams -> BasaltVIO's Sync (left, right) and IMU input.
    real_vio = vio._real
    sync_id = real_vio.left.getParent().id
    edges = set()
    for c in hp.real.getConnections():
        src = hp.registry.get(c.outputId)
        src_name = "sync" if c.outputId == sync_id else (src[0] if src else c.outputId)
        edges.add((src_name, c.inputId, c.inputName))
    left = by_socket[getattr(dai.CameraBoardSocket, cfg.mono.left_socket)]
    right = by_socket[getattr(dai.CameraBoardSocket, cfg.mono.right_socket)]
    assert (left, sync_id, "left") in edges
    assert (right, sync_id, "right") in edges
    assert (imu, real_vio.id, "inIMU") in edges
    assert ("sync", real_vio.id, "inSync") in edges
    assert not any(e[0] is color for e in edges)  # colour goes to the host queue only
    assert graph.has_vio and graph.color_crop_xywh[2] / graph.color_crop_xywh[3] == pytest.approx(4 / 3)


def test_build_pipeline_without_imu_makes_colour_only():
    hp = HostOnlyPipeline()
    graph = build_pipeline(hp, CONFIGS["oak-d-lite"], imu_chip="NONE")
    assert not graph.has_vio
    assert len(hp.of(dai.node.Camera)) == 1 and not hp.of(dai.node.IMU) and not hp.of(dai.node.BasaltVIO)


def test_build_pipeline_imu_chip_picks_rates_and_unknown_chip_is_refused():
    hp = HostOnlyPipeline()
    build_pipeline(hp, CONFIGS["oak-d"], imu_chip="BMI270")
    assert hp.of(dai.node.IMU)[0].called("enableIMUSensor")[0][0][1] == 200
    with pytest.raises(DeviceError, match="BNO086"):
        build_pipeline(HostOnlyPipeline(), CONFIGS["oak-d-pro"], imu_chip="BNO086")


def _calib(color_wh=(4056, 3040), color_K=None, color_dist=None):
    """A host-built calibration like an OAK-D's EEPROM: left->right (-7.5 cm), right->colour
    (+3.75 cm), so colour_T_left has -3.75 cm in x; translations in centimetres."""
    c = dai.CalibrationHandler()
    c.setBoardInfo("OAK-D-PRO", "DM9098", "R3M2E3", "", "", "", 0, 0)
    w, h = color_wh
    K = color_K if color_K is not None else [[0.74 * w, 0, w / 2 - 3.0], [0, 0.74 * w, h / 2 + 2.0], [0, 0, 1]]
    c.setCameraIntrinsics(A, [list(map(float, r)) for r in K], w, h)
    c.setCameraIntrinsics(B, [[400.0, 0, 320], [0, 400.0, 200], [0, 0, 1]], 640, 400)
    c.setCameraIntrinsics(C, [[401.0, 0, 321], [0, 401.0, 199], [0, 0, 1]], 640, 400)
    c.setDistortionCoefficients(A, list(color_dist) if color_dist is not None else [0.0] * 14)
    c.setDistortionCoefficients(B, [-0.1, 0.01, 0, 0, 0] + [0.0] * 9)
    c.setCameraType(A, dai.CameraModel.Perspective)
    R_small = rotation_about([0, 1, 0], math.radians(1.0)).tolist()
    c.setCameraExtrinsics(B, C, np.eye(3).tolist(), [-7.5, 0, 0], [-7.5, 0, 0])
    c.setCameraExtrinsics(C, A, R_small, [3.75, 0.1, -0.2], [3.75, 0, 0])
    c.setImuExtrinsics(B, np.eye(3).tolist(), [1.0, 2.0, 0.5], [1.0, 2.0, 0.5])
    c.setStereoLeft(B, np.eye(3).tolist())
    c.setStereoRight(C, np.eye(3).tolist())
    return c


def test_build_pipeline_pins_colour_mode_to_a_16_9_calibration():
    hp = HostOnlyPipeline()
    graph = build_pipeline(hp, CONFIGS["oak-d-pro"], _calib(color_wh=(1920, 1080)))
    color = [c for c in hp.of(dai.node.Camera) if c.called("build")[0][0][0] == A][0]
    assert color.called("build")[0][1]["sensorResolution"] == (1920, 1080)
    assert graph.color_crop_xywh == pytest.approx((240, 0, 1440, 1080))


# ------------------------------------------------------------------------------- axes and poses

def test_flu_to_opencv_axes():
    assert np.allclose(flu_to_opencv(np.eye(4)), np.eye(4))
    fwd = flu_to_opencv(T_of(t=(1, 0, 0)))      # moving forward
    left = flu_to_opencv(T_of(t=(0, 1, 0)))     # moving left
    up = flu_to_opencv(T_of(t=(0, 0, 1)))       # moving up
    assert np.allclose(fwd[:3, 3], [0, 0, 1]) and np.allclose(left[:3, 3], [-1, 0, 0]) and np.allclose(up[:3, 3], [0, -1, 0])
    th = math.radians(30)
    yaw_left = flu_to_opencv(T_of(rotation_about([0, 0, 1], th)))
    assert np.allclose(yaw_left[:3, :3], rotation_about([0, -1, 0], th))
    # after a yaw left the camera's forward axis (z) points to world -x (left) and level
    z_world = yaw_left[:3, :3] @ [0, 0, 1]
    assert z_world[0] < 0 and abs(z_world[1]) < 1e-12
    pitch_down = flu_to_opencv(T_of(rotation_about([0, 1, 0], th)))  # +y_flu (left) = nose down
    assert (pitch_down[:3, :3] @ [0, 0, 1])[1] > 0.4  # forward now points down (+y in OpenCV)
    assert np.allclose(CV_R_FLU @ [1, 0, 0], [0, 0, 1])


def test_flu_to_opencv_maps_points_consistently():
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.normal(size=4)
        T_flu = transform_to_T(rng.normal(size=3), q / np.linalg.norm(q))
        p_cam_flu = rng.normal(size=3)
        p_world_flu = T_flu[:3, :3] @ p_cam_flu + T_flu[:3, 3]
        T_cv = flu_to_opencv(T_flu)
        assert np.allclose(T_cv[:3, :3] @ (CV_R_FLU @ p_cam_flu) + T_cv[:3, 3], CV_R_FLU @ p_world_flu)
        assert np.linalg.det(T_cv[:3, :3]) == pytest.approx(1.0)


def test_vio_pose_through_known_extrinsic():
    # colour camera 3.75 cm to the right of the left camera, turned 5 degrees to the right (about +y)
    R_cl = rotation_about([0, 1, 0], math.radians(5.0))
    left_T_color = T_of(R_cl, (0.0375, 0.0, 0.0))
    color_T_left = invert_T(left_T_color)
    world_T_color = vio_pose_to_world_T_color(np.eye(4), color_T_left)
    assert np.allclose(world_T_color[:3, 3], [0.0375, 0, 0])          # 3.75 cm right of the left camera
    assert np.allclose(world_T_color[:3, :3], R_cl)
    # the VIO body moving 1 m forward carries the colour camera 1 m along +z
    moved = vio_pose_to_world_T_color(T_of(t=(1.0, 0, 0)), color_T_left)
    assert np.allclose(moved[:3, 3], [0.0375, 0, 1.0])
    # a world point seen from both cameras agrees
    T_flu = T_of(rotation_about([0, 0, 1], 0.4), (0.3, -0.2, 0.1))
    world_T_left = flu_to_opencv(T_flu)
    p_left = np.array([0.2, -0.1, 2.0])
    p_color = color_T_left[:3, :3] @ p_left + color_T_left[:3, 3]
    wc = vio_pose_to_world_T_color(T_flu, color_T_left)
    assert np.allclose(wc[:3, :3] @ p_color + wc[:3, 3], world_T_left[:3, :3] @ p_left + world_T_left[:3, 3])


def test_color_T_left_from_calibration_in_metres():
    c = _calib()
    T = color_T_left_from_calib(c, "CAM_B", "CAM_A")
    T_cm = np.array(c.getCameraExtrinsics(B, A))  # depthai's default unit: centimetres
    assert np.allclose(T[:3, :3], T_cm[:3, :3]) and np.allclose(T[:3, 3], T_cm[:3, 3] / 100.0, atol=1e-7)
    # chained left->right->colour: R_ca @ t_rl + t_ca = (-7.5 cos1deg + 3.75, 0.1, 7.5 sin1deg - 0.2) cm
    R = rotation_about([0, 1, 0], math.radians(1.0))
    expect = (R @ [-7.5, 0, 0] + [3.75, 0.1, -0.2]) / 100.0
    assert np.allclose(T[:3, 3], expect, atol=1e-6)
    assert np.allclose(T[:3, :3], R, atol=1e-6)


def test_depthai_messages_convert_as_assumed():
    """The message conversions the device session relies on, on host-made depthai messages."""
    td = dai.TransformData(0.1, -0.2, 0.3, 0.0, 0.0, math.sin(0.35), math.cos(0.35))
    tq, q = td.getTranslation(), td.getQuaternion()
    T = transform_to_T((tq.x, tq.y, tq.z), (q.qx, q.qy, q.qz, q.qw))
    assert np.allclose(T, np.array(td.transform.matrix), atol=1e-6)
    f = dai.ImgFrame()
    bgr = np.zeros((4, 6, 3), np.uint8)
    bgr[..., 0], bgr[..., 2] = 200, 10
    f.setCvFrame(bgr, dai.ImgFrame.Type.BGR888i)
    assert np.array_equal(f.getCvFrame(), bgr)  # BGR888i comes back as BGR: the source flips to RGB
    assert hasattr(dai.IMUPacket(), "acceleroMeter") and hasattr(dai.IMUPacket(), "gyroscope")


def test_depthai_api_used_by_the_device_session_exists():
    need = {dai.Device: ["getConnectedCameras", "getConnectedIMU", "readCalibration", "getProductName",
                         "getDeviceName", "setMaxReconnectionAttempts", "setIrLaserDotProjectorIntensity",
                         "setIrFloodLightIntensity", "close", "getDeviceById", "getAllAvailableDevices",
                         "getAllConnectedDevices", "__enter__"],
            dai.Pipeline: ["setCalibrationData", "start", "stop", "isRunning", "create"],
            dai.node.BasaltVIO: ["transform", "passthrough", "left", "right", "imu", "setConfig", "setImuUpdateRate"],
            dai.MessageQueue: ["tryGetAll"], dai.Node.Output: ["createOutputQueue", "link"],
            dai.ImgFrame: ["getTimestamp", "getCvFrame", "getSequenceNum", "getTransformation"],
            dai.ImgTransformation: ["getIntrinsicMatrix"], dai.IMUData: ["packets"],
            dai.CalibrationHandler: ["getDefaultIntrinsics", "getDistortionCoefficients", "getDistortionModel",
                                     "getCameraExtrinsics", "eepromToJson", "fromJson", "getEepromData"],
            dai.Clock: ["now"]}
    missing = [f"{cls.__name__}.{m}" for cls, ms in need.items() for m in ms if not hasattr(cls, m)]
    assert not missing, missing
    assert dai.CameraExposureOffset.MIDDLE and dai.LengthUnit.METER and dai.MessageQueue.QueueException


# ------------------------------------------------------------------------------- interpolation

def _poses():
    return [(1.0, T_of(np.eye(3), (0, 0, 0))),
            (1.1, T_of(rotation_about([0, 1, 0], math.radians(90)), (1.0, 0.0, 0.2))),
            (1.2, T_of(rotation_about([0, 1, 0], math.radians(90)), (2.0, 0.0, 0.4)))]


def test_interpolator_exact_at_samples_and_halfway():
    pi = PoseInterpolator(max_gap_s=0.15)
    for t, T in _poses():
        assert pi.add(t, T)
    for t, T in _poses():
        assert np.allclose(pi.pose_at(t), T)
    half = pi.pose_at(1.05)
    assert np.allclose(half[:3, 3], [0.5, 0.0, 0.1])
    assert np.allclose(half[:3, :3], rotation_about([0, 1, 0], math.radians(45)))
    q = pi.pose_at(1.175)
    assert np.allclose(q[:3, 3], [1.75, 0, 0.35])
    assert pi.stats["hits"] == 5


def test_interpolator_none_outside_range_gaps_and_breaks():
    pi = PoseInterpolator(max_gap_s=0.15)
    for t, T in _poses():
        pi.add(t, T)
    assert pi.pose_at(0.99) is None and pi.pose_at(1.21) is None
    pi.add(1.5, T_of(t=(3, 0, 0)))            # 0.3 s after the last sample: a gap
    assert pi.pose_at(1.3) is None and pi.stats["gap"] == 1
    assert pi.pose_at(1.5) is not None
    pi.add_break()                             # tracking lost
    pi.add(1.6, T_of(t=(4, 0, 0)))
    assert pi.pose_at(1.55) is None and pi.stats["gap"] == 2
    assert pi.last_pose()[0, 3] == 4
    assert pi.stats["outside"] == 2


def test_interpolator_rejects_disordered_duplicate_and_invalid():
    pi = PoseInterpolator()
    assert pi.add(2.0, np.eye(4))
    assert not pi.add(1.9, np.eye(4))          # older than the newest
    assert not pi.add(2.0, np.eye(4))          # same timestamp
    assert not pi.add(2.1, np.full((4, 4), np.nan))
    bad = np.eye(4)
    bad[:3, :3] *= 2.0                          # not rigid
    assert not pi.add(2.2, bad)
    assert pi.stats == {**pi.stats, "added": 1, "disordered": 1, "duplicate": 1, "invalid": 2}
    assert pi.add(2.3, np.eye(4)) and pi.pose_at(2.2) is None  # the invalid pose broke the track
    assert len(pi) == 2


def test_interpolator_horizon_drops_old_samples():
    pi = PoseInterpolator(horizon_s=1.05)
    for i in range(30):
        pi.add(i * 0.1, T_of(t=(i, 0, 0)))
    assert pi.t_first == pytest.approx(1.9) and pi.t_last == pytest.approx(2.9)
    assert pi.pose_at(1.0) is None


def test_world_aligner_keeps_the_world_across_a_restart():
    P_last = T_of(rotation_about([0, 1, 0], 0.3), (1.0, 0.1, 2.0))
    P_next = P_last @ T_of(rotation_about([0, 1, 0], 0.1), (0.0, 0.0, 0.5))
    B_T_A = T_of(rotation_about([0, 1, 0], -1.2), (5.0, 0.0, -3.0))  # the new VIO world: yaw + shift
    al = WorldAligner()
    assert np.allclose(al.apply(P_last), P_last)    # before any restart: unchanged
    al.restart(P_last)
    assert np.allclose(al.apply(B_T_A @ P_last), P_last)
    assert np.allclose(al.apply(B_T_A @ P_next), P_next)
    al.restart(None)                                 # nothing to anchor to: new world as is
    assert np.allclose(al.apply(B_T_A @ P_next), B_T_A @ P_next)


def test_world_aligner_corrects_yaw_only():
    """A first pose with a little spurious tilt must not tilt the whole world (gravity is shared)."""
    P_last = T_of(np.eye(3), (0, 0, 0))
    tilt = T_of(rotation_about([1, 0, 0], math.radians(2.0)))
    al = WorldAligner(gravity_aligned=True)
    al.restart(P_last)
    al.apply(tilt)
    assert np.allclose(al.world_T_newworld[:3, :3], np.eye(3))


def test_stamp_pose_and_latency():
    assert stamp_pose(12.5, 13.0, 0.1) == (12.5, "message")
    t, clock = stamp_pose(0.0, 13.0, 0.04)
    assert clock == "arrival" and t == pytest.approx(12.96)
    le = LatencyEstimator(n=5)
    for d in (0.03, 0.05, 0.04, 9.0, -1.0):  # implausible samples ignored
        le.add(100.0 + d, 100.0)
    assert le.latency_s == pytest.approx(0.04)
    # depthai leaves an unset message timestamp at 0 and dai.Clock is time.monotonic's clock
    assert dai.TransformData().getTimestamp().total_seconds() == 0.0
    assert abs(dai.Clock.now().total_seconds() - time.monotonic()) < 0.05


# ------------------------------------------------------------------------------- intrinsics

def test_centre_crop_box():
    assert centre_crop_box((1920, 1080), (512, 384)) == pytest.approx((240, 0, 1440, 1080))
    assert centre_crop_box((640, 480), (4, 3)) == pytest.approx((0, 0, 640, 480))
    x0, y0, w, h = centre_crop_box((4208, 3120), (4, 3))
    assert h == 3120 and w == pytest.approx(4160) and x0 == pytest.approx(24)
    assert centre_crop_box((1000, 1000), (4, 3)) == pytest.approx((0, 125, 1000, 750))


def test_color_intrinsics_4_3_calibration_matches_depthai_up_to_the_pixel_centre_convention():
    c = _calib(color_wh=(4056, 3040))
    K_cal, cw, ch = c.getDefaultIntrinsics(A)
    K, sensor_wh, crop = color_intrinsics(np.array(K_cal), (cw, ch), (4056, 3040), (512, 384))
    assert sensor_wh == (4056, 3040)
    K_dai = np.array(c.getCameraIntrinsics(A, 512, 384))
    s = 384 / 3040
    assert K[0, 0] == pytest.approx(K_dai[0, 0], rel=1e-6) and K[1, 1] == pytest.approx(K_dai[1, 1], rel=1e-6)
    # depthai scales centres as c*s; the project's convention is (c + 0.5) * s - 0.5
    assert K[0, 2] - K_dai[0, 2] == pytest.approx(0.5 * s - 0.5, abs=1e-3)
    assert K[1, 2] - K_dai[1, 2] == pytest.approx(0.5 * s - 0.5, abs=1e-3)


def test_color_intrinsics_16_9_calibration_is_a_centre_crop():
    Kc = np.array([[1500.0, 0, 955.0], [0, 1500.0, 545.0], [0, 0, 1]])
    c = _calib(color_wh=(1920, 1080), color_K=Kc)
    K, sensor_wh, crop = color_intrinsics(Kc, (1920, 1080), (4056, 3040), (512, 384))
    assert sensor_wh == (1920, 1080) and crop == pytest.approx((240, 0, 1440, 1080))
    s = 512 / 1440
    assert K[0, 0] == pytest.approx(1500 * s) and K[1, 1] == pytest.approx(1500 * s)
    # depthai's own crop form agrees on the crop: cx - 240 at full size
    K_crop = np.array(c.getCameraIntrinsics(A, 1920, 1080, dai.Point2f(240, 0), dai.Point2f(1680, 1080)))
    assert K_crop[0, 2] == pytest.approx(955 - 240) and K_crop[1, 2] == pytest.approx(545)
    assert np.allclose(K, scale_K(K_crop, (1440, 1080), (512, 384)))
    # ...while getCameraIntrinsics(CAM_A, 512, 384) letterboxes a 16:9 calibration (not the crop)
    K_plain = np.array(c.getCameraIntrinsics(A, 512, 384))
    assert K_plain[0, 0] == pytest.approx(1500 * 512 / 1920, rel=1e-5)
    # a 3-D point lands on the same scene pixel in the full calibrated image and in the output
    p = np.array([0.3, -0.2, 2.0])
    uv_full = (Kc @ p)[:2] / p[2]
    uv_out = (K @ p)[:2] / p[2]
    expect = (uv_full - [240, 0] + 0.5) * s - 0.5
    assert np.allclose(uv_out, expect)


def test_crop_and_scale_K_matches_scale_K_without_crop():
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    assert np.allclose(crop_and_scale_K(K, (0, 0, 640, 480), (320, 240)), scale_K(K, (640, 480), (320, 240)))
    Kc = crop_and_scale_K(K, (80, 0, 480, 480), (480, 480))
    assert Kc[0, 2] == pytest.approx(239.5) and Kc[1, 2] == pytest.approx(239.5)


# ------------------------------------------------------------------------------- undistortion

def _line_rows(img):
    """Intensity-weighted row of a bright horizontal line, per column (NaN where absent)."""
    g = img.astype(np.float64)
    if g.ndim == 3:
        g = g.mean(axis=2)
    rows = np.arange(g.shape[0])[:, None]
    w = g.sum(axis=0)
    return np.where(w > 50, (g * rows).sum(axis=0) / np.maximum(w, 1e-9), np.nan)


@pytest.mark.parametrize("model,dist", [("perspective", [-0.28, 0.09, 0.0005, -0.0004, -0.012]),
                                        ("fisheye", [0.05, -0.02, 0.004, -0.001])])
def test_undistortion_straightens_a_line(model, dist):
    w, h = 512, 384
    K = np.array([[420.0, 0, 257.3], [0, 420.0, 190.8], [0, 0, 1]])
    ideal = np.zeros((h, w, 3), np.uint8)
    cv2.line(ideal, (0, 60), (w - 1, 60), (255, 255, 255), 3)  # a straight line off the centre
    # the distorted image: each distorted pixel shows the ideal pixel its ray hits
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], -1).reshape(-1, 1, 2)
    d = np.array(dist, dtype=np.float64)
    und = (cv2.fisheye.undistortPoints(pts, K, d, P=K) if model == "fisheye"
           else cv2.undistortPoints(pts, K, d, P=K)).reshape(h, w, 2).astype(np.float32)
    distorted = cv2.remap(ideal, und[..., 0], und[..., 1], cv2.INTER_LINEAR)
    cols = slice(40, w - 40)
    bent = _line_rows(distorted)[cols]
    assert np.nanmax(bent) - np.nanmin(bent) > 2.0, "the synthetic distortion should bend the line"
    fixed = _line_rows(Undistorter(K, dist, (w, h), model)(distorted))[cols]
    assert np.isfinite(fixed).mean() > 0.95
    assert np.nanmax(fixed) - np.nanmin(fixed) < 0.6
    assert np.nanmean(fixed) == pytest.approx(60.0, abs=0.5)


def test_distortion_is_zero_and_size_checked():
    assert distortion_is_zero([]) and distortion_is_zero([0.0] * 14) and not distortion_is_zero([0, 1e-4])
    und = Undistorter(np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]]), [0.1, 0, 0, 0, 0], (64, 48))
    with pytest.raises(ValueError, match="64x48"):
        und(np.zeros((10, 10, 3), np.uint8))


# ------------------------------------------------------------------------------- calibration JSON

def _canon(data):
    """EEPROM JSON with cameraData in socket order (depthai emits it from a hash map)."""
    return {**data, "cameraData": sorted(data["cameraData"], key=lambda kv: kv[0])}


def test_calibration_json_round_trip(tmp_path):
    c = _calib(color_dist=[0.1, -0.05, 0.001, 0.002, 0.01] + [0.0] * 9)
    data = calibration_to_json(c)
    assert data["productName"] == "OAK-D-PRO" and len(data["cameraData"]) == 3
    path = save_calibration_json(c, tmp_path / "cal" / "calibration.json")
    c2 = load_calibration_json(path)
    assert _canon(calibration_to_json(c2)) == _canon(data)
    for s in (A, B, C):
        assert np.allclose(c2.getCameraIntrinsics(s), c.getCameraIntrinsics(s))
        assert np.allclose(c2.getDistortionCoefficients(s), c.getDistortionCoefficients(s))
    assert np.allclose(color_T_left_from_calib(c2), color_T_left_from_calib(c))
    assert np.allclose(c2.getImuToCameraExtrinsics(B), c.getImuToCameraExtrinsics(B))
    assert _canon(calibration_to_json(calibration_from_json(data))) == _canon(data)
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(DeviceError, match="bad.json"):
        load_calibration_json(tmp_path / "bad.json")


# ------------------------------------------------------------------------------- devices

def test_list_devices_is_bounded_without_a_device():
    t0 = time.monotonic()
    devs = list_devices(timeout_s=2.0)
    dt = time.monotonic() - t0
    if devs:
        pytest.skip(f"an OAK is attached ({devs[0]['device_id']}); this test needs none")
    assert devs == [] and dt < 3.0, f"took {dt:.2f} s"
    t0 = time.monotonic()
    rep = devices_report(timeout_s=2.0)
    assert rep == [] and time.monotonic() - t0 < 3.0
    msg = format_devices_report(rep, 2.0)
    assert msg.startswith("no OAK device found within 2 s")


def test_oak_source_without_device_raises_a_clear_error_quickly():
    if list_devices(1.0):
        pytest.skip("an OAK is attached")
    t0 = time.monotonic()
    with pytest.raises(DeviceError, match="no OAK device available") as ei:
        next(iter(OakSource(discovery_timeout_s=2.0)))
    assert ei.value.retryable and time.monotonic() - t0 < 5.0


def test_config_entry_and_report_format():
    assert config_entry("OAK-D-PRO-AF")["config"] == "oak-d-pro"
    assert config_entry("BW1098OAK")["config"] == "oak-d"
    e = config_entry("OAK-1-MAX")
    assert e["config"] is None and "OAK-1-MAX" in e["config_error"] and "oak-d-lite" in e["config_error"]
    assert config_entry(None)["config"] is None
    line = format_devices_report([dict(device_id="1844301011B546F500", name="1.1", state="X_LINK_UNBOOTED",
                                       product_name="OAK-D-LITE", imu="BMI270", cameras=["CAM_A", "CAM_B", "CAM_C"],
                                       **config_entry("OAK-D-LITE"))])
    assert "1844301011B546F500" in line and "-> oak-d-lite" in line and "BMI270" in line


def test_devices_report_maps_products_to_configs(monkeypatch):
    """The report's logic with discovery and probing replaced (they need hardware)."""
    import edge_app.oak_source as oak
    devs = [dict(device_id="AAA", name="1.1", state="X_LINK_UNBOOTED", protocol="X_LINK_USB_VSC", platform="RVC2"),
            dict(device_id="BBB", name="1.2", state="X_LINK_UNBOOTED", protocol="X_LINK_USB_VSC", platform="RVC2"),
            dict(device_id="CCC", name="192.168.1.5", state="X_LINK_BOOTED", protocol="X_LINK_TCP_IP", platform="RVC2")]
    probed = {"AAA": {"product_name": "OAK-D-PRO-AF", "imu": "BMI270", "cameras": ["CAM_A", "CAM_B", "CAM_C"]},
              "BBB": {"product_name": "OAK-D-LITE", "imu": "NONE", "cameras": ["CAM_A", "CAM_B", "CAM_C"]}}
    monkeypatch.setattr(oak, "list_devices", lambda timeout_s: devs)
    monkeypatch.setattr(oak, "_probe", lambda info: probed[info])
    monkeypatch.setattr(dai.Device, "getDeviceById", staticmethod(lambda i: (True, i)))
    rep = {d["device_id"]: d for d in devices_report(timeout_s=1.0)}
    assert rep["AAA"]["config"] == "oak-d-pro" and rep["AAA"]["vio"] is True
    assert rep["BBB"]["config"] == "oak-d-lite" and rep["BBB"]["vio"] is False
    assert "no IMU" in rep["BBB"]["vio_error"] and "oak-d-lite" in rep["BBB"]["vio_error"]
    assert rep["CCC"]["config"] is None and "in use" in rep["CCC"]["probe_error"]
    text = format_devices_report(list(rep.values()))
    assert "AAA  1.1  X_LINK_UNBOOTED  OAK-D-PRO-AF  -> oak-d-pro" in text and "NO VIO" in text


def test_device_capability_errors_name_the_model():
    lite = CONFIGS["oak-d-lite"]
    socks = ["CAM_A", "CAM_B", "CAM_C"]
    assert check_device_capabilities(lite, "OAK-D-LITE", socks, "BMI270") is True
    with pytest.raises(DeviceError, match=r"oak-d-lite \(OAK-D-LITE.*no IMU.*shipped without") as ei:
        check_device_capabilities(lite, "OAK-D-LITE", socks, "NONE", device_id="18443010")
    assert not ei.value.retryable and "18443010" in str(ei.value)
    assert check_device_capabilities(lite, "OAK-D-LITE", socks, "NONE", require_vio=False) is False
    with pytest.raises(DeviceError, match="no stereo pair.*CAM_C"):
        check_device_capabilities(CONFIGS["oak-d-pro"], "OAK-D-PRO", ["CAM_A", "CAM_B"], "BMI270")
    with pytest.raises(DeviceError, match="no colour camera on CAM_A"):
        check_device_capabilities(CONFIGS["oak-d-pro"], "OAK-D-PRO", ["CAM_B", "CAM_C"], "BMI270")
    with pytest.raises(DeviceError, match=r"BNO086.*not configured.*\[imu.BNO086\]"):
        check_device_capabilities(CONFIGS["oak-d-s2"], "OAK-D-S2", socks, "BNO086")


def test_backoff_doubles_to_8_s_and_resets():
    b = Backoff()
    assert [b.next() for _ in range(7)] == [0.5, 1.0, 2.0, 4.0, 8.0, 8.0, 8.0]
    b.reset()
    assert b.next() == 0.5


# ------------------------------------------------------------------------------- OakSource logic
# A scripted session stands in for the device connection (the `session_factory` hook): it tests
# OakSource's own logic (timing, interpolation, reconnects), not depthai.

W, H = 64, 48
K_OUT = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
LEFT_T_COLOR = T_of(rotation_about([0, 1, 0], math.radians(3)), (0.0375, 0.0, 0.0))


def vio_truth(t):
    """World (FLU) pose of the left camera at time t: walking forward 0.5 m/s, turning left."""
    return T_of(rotation_about([0, 0, 1], 0.2 * t), (0.5 * t, 0.1 * t, 0.0))


def color_truth(t, worldflu_T_newworld=np.eye(4)):
    return flu_to_opencv(worldflu_T_newworld @ vio_truth(t)) @ LEFT_T_COLOR


class ScriptedSession:
    """poll() n: the colour frame captured at t = t0 + n/15 s (arrives at once), the VIO poses
    `world @ truth(t - t0)` at 30 Hz arriving `pose_delay` polls late, IMU rows; after `n_polls`
    polls it raises (disconnect) or returns None (end)."""

    def __init__(self, t0, n_polls, end="disconnect", world=np.eye(4), vio_from=0.0, pose_delay=2,
                 dist=(), truth=vio_truth):
        self.t0, self.n, self.end, self.world, self.truth = t0, n_polls, end, world, truth
        self.vio_from, self.pose_delay, self.i = vio_from, pose_delay, 0
        self.closed = False
        self.info = SessionInfo(device_id="FAKE", product_name="OAK-D-PRO", model="oak-d-pro",
                                K_33=K_OUT, size_wh=(W, H), dist_coeffs=np.array(dist, float),
                                color_T_left=invert_T(LEFT_T_COLOR), imu_chip="BMI270")

    def now_s(self):
        return self.t0 + self.i / 15.0 + 0.01

    def poll(self):
        if self.i >= self.n:
            if self.end == "disconnect":
                raise RuntimeError("X_LINK_ERROR (simulated disconnect)")
            return None
        t = self.t0 + self.i / 15.0
        bgr = np.zeros((H, W, 3), np.uint8)
        bgr[..., 0] = self.i % 256   # blue channel carries the poll index
        ev = [("color", t, bgr, self.i, None)]
        tp = self.t0 + (self.i - self.pose_delay) / 15.0
        for k in (0, 1):              # 30 Hz poses, delayed
            tk = tp + k / 30.0
            if tk - self.t0 >= self.vio_from:
                ev.append(("pose", tk, self.world @ self.truth(tk - self.t0), "message"))
        ev.append(("imu", np.array([[t + j / 200, 0.1, 9.8, 0.0, 0.0, 0.01, 0.0] for j in range(13)])))
        self.i += 1
        return ev

    def close(self):
        self.closed = True


def test_oak_source_interpolates_poses_at_colour_timestamps():
    sess = ScriptedSession(t0=1000.0, n_polls=20, end="end", vio_from=0.3)
    src = OakSource(session_factory=lambda: sess, sleep=lambda s: None)
    frames = list(src)
    assert len(frames) == 20 and [f.frame_id for f in frames] == list(range(20))
    assert sess.closed
    for i, f in enumerate(frames):
        assert f.timestamp_s == pytest.approx(1000.0 + i / 15.0)
        assert f.rgb_hw3[0, 0, 2] == i and f.rgb_hw3[0, 0, 0] == 0  # BGR -> RGB
        assert np.allclose(f.K_33, K_OUT)
    imu = np.concatenate([f.meta["imu_n7"] for f in frames if "imu_n7" in f.meta])
    assert imu.shape == (20 * 13, 7) and np.all(np.diff(imu[:, 0]) > 0)  # every row once, in order
    # VIO silent until its first pose arrives (poll 7): frames 0-6 go out at once without pose;
    # 7-17 wait for the (2 polls late) poses; the stream ends before poses cover 18 and 19.
    assert [f.meta["pose"] for f in frames] == (["vio_not_tracking"] * 7 + ["interpolated"] * 11
                                                 + ["pose_timeout"] * 2)
    for f in frames[7:18]:
        T = color_truth(f.timestamp_s - 1000.0)
        assert np.allclose(f.world_T_cam[:3, 3], T[:3, 3], atol=1e-3)
        assert np.allclose(f.world_T_cam[:3, :3], T[:3, :3], atol=1e-3)
    assert all(f.world_T_cam is None for f in frames[:7] + frames[18:])
    assert src.stats["frames"] == 20 and src.stats["imu_samples"] == 20 * 13
    assert src.stats["pose_clock_message"] > 0


def test_oak_source_reconnects_with_backoff_and_keeps_the_world():
    s1 = ScriptedSession(t0=1000.0, n_polls=12, end="disconnect")
    t_last = (12 - 1 - 2) / 15.0 + 1 / 30.0  # the newest pose session 1 delivered (relative time)
    # After the gap a new VIO world (another yaw and origin); the camera stands where it was.
    new_world = T_of(rotation_about([0, 0, 1], 1.0), (4.0, -2.0, 0.0))
    s2 = ScriptedSession(t0=1003.0, n_polls=10, end="end", world=new_world, truth=lambda t: vio_truth(t_last))
    script = [s1, DeviceError("no OAK device available (none attached)", retryable=True),
              DeviceError("no OAK device available (none attached)", retryable=True), s2]
    sleeps = []

    def factory():
        x = script.pop(0)
        if isinstance(x, Exception):
            raise x
        return x

    src = OakSource(session_factory=factory, sleep=sleeps.append)
    frames = list(src)
    assert sleeps == [0.5, 1.0, 2.0]
    assert src.stats["disconnects"] == 1 and src.stats["connect_failures"] == 2 and src.stats["reconnects"] == 1
    assert s1.closed and s2.closed
    assert len(frames) == 22                                      # frames captured before the loss are kept
    assert [f.frame_id for f in frames] == list(range(22))        # unique across the reconnect
    assert [f.meta["vio_session"] for f in frames] == [1] * 12 + [2] * 10
    assert [f.meta["pose"] for f in frames[10:12]] == ["disconnected"] * 2
    before = [f for f in frames[:12] if f.world_T_cam is not None]
    after = [f for f in frames[12:] if f.world_T_cam is not None]
    assert len(before) >= 8 and len(after) >= 6
    for f in before:
        assert np.allclose(f.world_T_cam, color_truth(f.timestamp_s - 1000.0), atol=1e-3)
    anchor = color_truth(t_last)
    for f in after:  # the camera did not move: its poses stay at the last pose before the gap
        assert np.allclose(f.world_T_cam, anchor, atol=1e-9)
    # without realignment the new session's poses are in the new VIO world
    s3 = ScriptedSession(t0=0.0, n_polls=4, end="disconnect")
    s4 = ScriptedSession(t0=3.0, n_polls=6, end="end", world=new_world, truth=lambda t: vio_truth(0.1))
    script2 = [s3, s4]
    raw = list(OakSource(session_factory=lambda: script2.pop(0), sleep=lambda s: None,
                         realign_after_reconnect=False))
    moved = [f for f in raw if f.meta["vio_session"] == 2 and f.world_T_cam is not None]
    assert moved and np.allclose(moved[0].world_T_cam, color_truth(0.1, new_world), atol=1e-9)


def test_oak_source_first_connection_errors_are_raised():
    def absent():
        raise DeviceError("no OAK device available (none attached)", retryable=True)
    with pytest.raises(DeviceError, match="none attached"):
        next(iter(OakSource(session_factory=absent, sleep=lambda s: None)))

    def no_imu():
        check_device_capabilities(CONFIGS["oak-d-lite"], "OAK-D-LITE", ["CAM_A", "CAM_B", "CAM_C"], "NONE")
    with pytest.raises(DeviceError, match="oak-d-lite.*no IMU"):
        next(iter(OakSource(session_factory=no_imu)))


def test_oak_source_gives_up_after_max_reconnects():
    def factory():
        if not hasattr(factory, "done"):
            factory.done = True
            return ScriptedSession(t0=0.0, n_polls=3, end="disconnect")
        raise DeviceError("no OAK device available (none attached)", retryable=True)
    sleeps = []
    src = OakSource(session_factory=factory, sleep=sleeps.append, max_reconnects=3)
    got = []
    with pytest.raises(DeviceError, match="none attached"):
        for f in src:
            got.append(f)
    assert len(got) == 3 and sleeps == [0.5, 1.0, 2.0]


def test_oak_source_without_vio_yields_frames_without_pose():
    sess = ScriptedSession(t0=5.0, n_polls=5, end="end")
    sess.info.color_T_left = None
    frames = list(OakSource(session_factory=lambda: sess))
    assert len(frames) == 5 and all(f.world_T_cam is None and f.meta["pose"] == "no_vio" for f in frames)


def test_oak_source_undistorts_when_the_calibration_has_distortion():
    dist = [-0.2, 0.05, 0, 0, 0]
    ref = np.zeros((H, W, 3), np.uint8)
    ref[8:10, :] = 255

    class WithLine(ScriptedSession):
        def poll(self):
            ev = super().poll()
            if ev:
                ev[0] = ("color", ev[0][1], ref.copy(), ev[0][3], None)
            return ev

    f = list(OakSource(session_factory=lambda: WithLine(t0=5.0, n_polls=2, end="end", dist=dist)))[0]
    assert np.array_equal(f.rgb_hw3, Undistorter(K_OUT, dist, (W, H))(ref[..., ::-1]))
    assert not np.array_equal(f.rgb_hw3, ref) and np.allclose(f.K_33, K_OUT)
    g = list(OakSource(session_factory=lambda: WithLine(t0=5.0, n_polls=2, end="end", dist=dist),
                       undistort=False))[0]
    assert np.array_equal(g.rgb_hw3, ref)


# ------------------------------------------------------------------------------- recording

def _frames_with_imu(n=6, t0=10977.299788):
    frames = []
    rng = np.random.default_rng(0)
    for i in range(n):
        rgb = rng.integers(0, 255, size=(H, W, 3), dtype=np.uint8)
        pose = None if i in (0, 3) else T_of(rotation_about([0, 1, 0], 0.05 * i), (0.01 * i, 0, 0.02 * i))
        imu = np.array([[t0 + i / 15 + j / 200, 0.1 * j, 9.81, -0.2, 0.001 * i, -0.002, 0.003]
                        for j in range(13)])
        frames.append(Frame(rgb_hw3=rgb, K_33=K_OUT * (1 + 0.001 * i) + np.diag([0, 0, -0.001 * i]),
                            world_T_cam=pose, timestamp_s=t0 + i / 15.0, frame_id=i, meta={"imu_n7": imu}))
    return frames


def test_record_round_trip_through_open_sequence(tmp_path):
    frames = _frames_with_imu()
    summary = record(frames, tmp_path / "rec", rgb_ext=".png")
    assert summary["frames"] == 6 and summary["with_pose"] == 4 and summary["stopped_by"] == "end"
    assert summary["imu_samples"] == 6 * 13
    seq = open_sequence(tmp_path / "rec")
    assert seq.format_name == "own" and seq.header["complete"] is True and len(seq) == 6
    for f, g in zip(frames, seq):
        assert g.frame_id == f.frame_id and g.timestamp_s == f.timestamp_s
        assert np.array_equal(g.rgb_hw3, f.rgb_hw3) and np.array_equal(g.K_33, f.K_33)
        assert (g.world_T_cam is None) == (f.world_T_cam is None)
        if f.world_T_cam is not None:
            assert np.array_equal(g.world_T_cam, f.world_T_cam)
    imu = seq.imu_samples()
    expect = np.concatenate([f.meta["imu_n7"] for f in frames])
    assert imu.shape == expect.shape
    np.testing.assert_allclose(imu[:, 0], expect[:, 0], atol=2e-5)   # imu.csv keeps 9 significant digits
    np.testing.assert_allclose(imu[:, 1:], expect[:, 1:], rtol=1e-8, atol=1e-12)
    # the simulated camera replays it
    from sim.camera import SimulatedCamera
    replayed = list(SimulatedCamera(seq))
    assert [f.frame_id for f in replayed] == list(range(6))
    assert sum(f.world_T_cam is not None for f in replayed) == 4


def test_record_rebase_time_keeps_imu_precision(tmp_path):
    frames = _frames_with_imu(t0=2.5e6)  # a host up for a month: imu.csv's 9 digits keep only 10 ms
    s = record(frames, tmp_path / "rb", rebase_time=True)
    seq = open_sequence(tmp_path / "rb")
    off = seq.header["time_offset_s"]
    assert off == s["time_offset_s"] == frames[0].timestamp_s
    assert [g.timestamp_s + off for g in seq] == pytest.approx([f.timestamp_s for f in frames], abs=1e-9)
    imu = seq.imu_samples()
    expect = np.concatenate([f.meta["imu_n7"] for f in frames])
    np.testing.assert_allclose(imu[:, 0] + off, expect[:, 0], atol=1e-6)
    assert np.all(np.diff(imu[:, 0]) > 0)
    assert frames[0].timestamp_s == 2.5e6  # the caller's frames are not modified


def test_record_stops_at_max_frames_and_duration(tmp_path):
    s = record(_frames_with_imu(), tmp_path / "a", max_frames=2)
    assert s["frames"] == 2 and s["stopped_by"] == "max_frames" and len(open_sequence(tmp_path / "a")) == 2
    ticks = iter(np.arange(0, 100, 0.4))
    s = record(_frames_with_imu(), tmp_path / "b", duration_s=1.0, clock=lambda: next(ticks))
    assert s["stopped_by"] == "duration" and 1 <= s["frames"] < 6
    with pytest.raises(ValueError):
        record([], tmp_path / "c", max_frames=0)
    with pytest.raises(ValueError, match="not empty"):   # DatasetError, before touching the source
        record(iter(()), tmp_path / "a")


def test_record_leaves_nothing_when_the_source_fails_to_start(tmp_path):
    def absent():
        raise DeviceError("no OAK device available (none attached)", retryable=True)
    with pytest.raises(DeviceError):
        record(OakSource(session_factory=absent), tmp_path / "none")
    assert not (tmp_path / "none").exists()


def test_record_keeps_everything_on_ctrl_c(tmp_path):
    class Source:
        name, stats, closed = "fake", {"yielded": 0}, False

        def __iter__(self):
            for f in _frames_with_imu()[:3]:
                self.stats["yielded"] += 1
                yield f
            raise KeyboardInterrupt

        def close(self):
            self.closed = True

        def calibration_json(self):
            return calibration_to_json(_calib())

    src = Source()
    s = record(src, tmp_path / "r")
    assert s["stopped_by"] == "interrupt" and s["frames"] == 3 and src.closed
    assert s["source_stats"] == {"yielded": 3}
    seq = open_sequence(tmp_path / "r")
    assert len(seq) == 3 and seq.header["complete"] is True and seq.header["source"] == "fake"
    assert len(seq.imu_samples()) == 3 * 13
    c = load_calibration_json(tmp_path / "r" / "calibration.json")
    assert np.allclose(color_T_left_from_calib(c), color_T_left_from_calib(_calib()))


def test_record_from_oak_source_logic(tmp_path):
    """OakSource (scripted session) -> record -> open_sequence: poses and IMU survive."""
    sess = ScriptedSession(t0=1000.0, n_polls=12, end="end", vio_from=0.0)
    src = OakSource(session_factory=lambda: sess)
    s = record(src, tmp_path / "oak", rgb_ext=".png")
    seq = open_sequence(tmp_path / "oak")
    assert len(seq) == s["frames"] == 12 and s["with_pose"] == 8 and sess.closed  # frames 2-9
    assert len(seq.imu_samples()) == 12 * 13
    for g in seq:
        if g.world_T_cam is not None:
            assert np.allclose(g.world_T_cam, color_truth(g.timestamp_s - 1000.0), atol=1e-3)


def test_cli_devices_answers_plainly_within_its_timeout_without_a_device():
    """`edge-app devices --timeout 2` answers after its 2 s search, not after depthai's ~11 s
    blocking default. The process start (Python, depthai import) is measured in the same run
    and allowed for: on a loaded machine it alone took over a second (CI, 2026-12-17)."""
    import subprocess
    import sys
    import time
    if list_devices(1.0):
        pytest.skip("an OAK is attached here: the no-device path cannot be shown")
    env = {**os.environ, "DEPTHAI_TELEMETRY": "0"}
    t0 = time.monotonic()
    subprocess.run([sys.executable, "-c", "import edge_app.cli, depthai"], check=True, timeout=60, env=env)
    start = time.monotonic() - t0
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "edge_app.cli", "devices", "--timeout", "2"], capture_output=True,
                       text=True, timeout=30, env=env)
    elapsed = time.monotonic() - t0
    assert r.returncode == 0, r.stderr[-1000:]
    assert "no OAK device found" in r.stdout
    assert elapsed < start + 2.0 + 1.0, f"edge-app devices took {elapsed:.2f} s (process start alone {start:.2f} s)"
