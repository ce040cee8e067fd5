"""Relocalisation against a stored location map from dense geometry (issue 6).

A new capture session starts in its own world frame (VIO starts at an arbitrary origin and
heading). Before a stored map can serve as a hint, the session must be expressed in the map's
frame: `map_T_session` (4x4, metres), so that `map_T_cam = map_T_session @ session_T_cam`.

Method (Open3D registration; deterministic for a given seed):
1. The stored map's surface (marching-cubes vertices with normals) and the session's first
   keyframes (their depth fused into a small TsdfMap, or back-projected) as point clouds.
2. FPFH features at 5 cm + RANSAC on feature matches (edge-length and distance checkers)
   give coarse hypotheses (`ransac_restarts` seeded runs).
3. Multi-scale point-to-plane ICP (8 -> 4 -> 2 cm) refines each; fitness (fraction of session
   points within `eval_distance_m` = 3 cm of the map), inlier RMSE and the smallest eigenvalue
   of the point-to-plane information matrix per inlier ("constraint": a lone wall or floor
   leaves the transform free to slide, ~0) are measured at that one fixed distance.
4. Visibility check (when the session's views are given and the map is a TsdfMap): the map is
   rendered from each session keyframe moved into the map frame and compared with that
   keyframe's depth away from depth edges. "agree": pixels within 5 cm + 2 % of depth;
   "see_through": the session sees more than 15 cm + 5 % *behind* a surface the map holds.
   A wrong place or pose puts the map's surfaces where the session saw something else;
   geometry the map never saw counts for nothing either way.
5. Accept only when every threshold in `RelocConfig` holds; else `accepted=False` with the
   reasons. The caller keeps predicting without the stored hint and retries after
   `retry_after_keyframes` more keyframes. `RevisitAligner` does that bookkeeping and also
   requires an accepted alignment to be confirmed by an independent attempt a few keyframes
   later (self-similar rooms can fool one attempt).

Processes: RANSAC runs in a child process (`edge_app.ransac_worker`) with Open3D on one
thread, for determinism, which it can only set process-wide; a run no longer needed is killed
there. Without the child (`ransac_process=False`, or it failed) each RANSAC run sets
`o3d.utility.set_max_threads(1)` for the whole process for its duration.

Thresholds: chosen from the distributions of correct and wrong alignments measured on the
7-Scenes dev frames and synthetic rooms (`edge_app/bench_reloc.py` prints them; the values and
margins are in `RelocConfig`'s comments). They were measured with ground-truth depth; predicted
depth is noisier: re-measure with the shipped model's depth before relying on them.
"""
from __future__ import annotations

import dataclasses
import threading
import time
from dataclasses import asdict, dataclass, field
from typing import Callable, Optional, Sequence

import cv2
import numpy as np
import open3d as o3d

from .geometry import backproject_depth, invert_T, rotation_angle_deg
from .map_file import utc_now
from .tsdf_map import TsdfConfig, TsdfMap
from .workers import worker

_reg = o3d.pipelines.registration

ALIGNMENT_META_KEY = "session_alignments"  # MapStore.save(meta={...}) key, see alignment_record


@dataclass(frozen=True)
class RelocConfig:
    """Registration parameters and acceptance thresholds. Distances in metres.

    Measured with `bench_reloc` (ground-truth depth at 256x192; "correct" = within 5 cm and
    2 deg; 70 correct and 148 wrong candidates from 7-Scenes, two synthetic revisits and two
    wrong-room replays): correct had fitness >= 0.63, RMSE <= 1.34 cm, constraint >= 0.027,
    agree >= 0.94, see-through <= 0.0076, overlap >= 0.71 (earlier runs with other random
    transforms also had correct candidates at fitness 0.19-0.36, constraint 0.0126, agree
    0.915, overlap 0.21-0.27 in rooms whose revisited part was barely mapped). Wrong ones
    reached fitness 0.85, agree 0.93 and see-through 0.0, but not together: other rooms
    never passed (0 of 60 attempts); in one self-similar synthetic room whose revisited part
    was barely mapped, 2 of 148 wrong candidates passed (agree 0.86/0.87, see-through
    0.0007/0.0), and both were dropped by the RevisitAligner's confirmation."""

    feature_voxel_m: float = 0.05          # downsampling for FPFH + RANSAC
    normal_radius_vox: float = 2.0         # normal estimation radius, in feature voxels
    fpfh_radius_vox: float = 5.0           # FPFH radius, in feature voxels
    ransac_distance_vox: float = 1.5       # RANSAC inlier distance, in feature voxels
    ransac_edge_length: float = 0.9        # edge-length checker similarity
    ransac_n: int = 3
    ransac_max_iterations: int = 100_000   # one run found the right pose 6/8 times at low
    ransac_confidence: float = 0.9995      # overlap (25k: 3/8, 200k: 7/8); two runs ~ 15/16
    ransac_restarts: int = 2
    icp_scales_m: tuple = (0.08, 0.04, 0.02)  # max correspondence distance per ICP level
    icp_iterations: tuple = (30, 20, 10)
    eval_distance_m: float = 0.03          # fitness / RMSE / constraint are measured at this
    depth_max_m: float = 3.5               # session depth beyond this is ignored (as fusion)
    session_voxel_m: float = 0.02          # session cloud resolution
    vis_tolerance_m: float = 0.05          # visibility check: depths agree within this
    vis_tolerance_rel: float = 0.02        # ... plus this fraction of the depth
    see_through_m: float = 0.15            # "sees through" = session depth beyond the map's
    see_through_rel: float = 0.05          # surface by more than this + this fraction of depth
    vis_silhouette_px: int = 2             # pixels near depth edges (map or session) not counted
    # "enough seen" before any registration is tried
    min_session_points: int = 1500         # at session_voxel_m (one 256x192 view: 6-20k)
    min_extent_m: float = 1.0              # bounding-box diagonal of the session cloud
    # acceptance with views (visibility check available)
    min_fitness: float = 0.25              # correct >= 0.19 (a low-overlap room, 2-4 keyframes)
    max_rmse_m: float = 0.015              # correct <= 0.0134; wrong poses up to 0.019
    min_constraint: float = 0.005          # correct >= 0.0126; a plane or a corner: 0
    min_visible_overlap: float = 0.2       # correct >= 0.26: the map must be in view
    min_visible_agree: float = 0.85        # correct >= 0.918; wrong that passed see-through: 0.78-0.86
    max_see_through: float = 0.02          # correct <= 0.0076 (Kinect); wrong with agree > 0.9: 0.034
    # acceptance without views (cloud only): fitness must do the visibility check's job
    min_fitness_no_views: float = 0.6      # other rooms <= 0.45; 7-Scenes correct >= 0.61
    # optional gravity prior (VIO worlds are gravity-aligned): refuse transforms that tilt
    # the session's up axis further than this from the map's
    max_tilt_deg: Optional[float] = None
    up_session: tuple = (0.0, 0.0, 1.0)
    up_map: tuple = (0.0, 0.0, 1.0)
    # RevisitAligner policy
    first_attempt_keyframes: int = 3
    retry_after_keyframes: int = 2
    confirm_keyframes: int = 3             # an accepted attempt is confirmed by an independent
    confirm_max_shift_m: float = 0.05      # one this many keyframes later landing within
    confirm_max_rot_deg: float = 2.0       # these (0 keyframes: no confirmation)
    max_session_keyframes: int = 30        # the session cloud uses the last this many
    give_up_after_keyframes: Optional[int] = 60

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Alignment:
    """Outcome of one attempt. `map_T_session` (4x4 float64, metres) is the best estimate
    even when refused (for diagnostics); use it only when `accepted`."""

    accepted: bool
    reason: str
    map_T_session: np.ndarray = field(default_factory=lambda: np.eye(4))
    fitness: float = 0.0           # fraction of session points within eval_distance_m of the map
    rmse_m: float = float("inf")   # RMSE of those inliers
    constraint: float = 0.0        # smallest eigenvalue of the information matrix per inlier
    visible_agree: float = -1.0    # views: fraction of co-visible pixels whose depths agree (-1: not run)
    see_through: float = -1.0      # views: fraction where the session sees behind a map surface
    visible_overlap: float = 0.0   # views: co-visible pixels / session depth pixels
    tilt_deg: float = 0.0          # angle between the map's up and the moved session up
    n_session_points: int = 0
    session_extent_m: float = 0.0
    time_s: float = 0.0            # wall time of this attempt (RevisitAligner: incl. the cloud)
    keyframes: int = 0             # session keyframes seen at this attempt (RevisitAligner)
    ready_keyframes: int = 0       # RevisitAligner: keyframes seen when it took effect (background: later)
    kind: str = "attempt"          # "attempt" (RANSAC + ICP), "confirm" (RevisitAligner), "visual"
    confirmed: bool = False        # RevisitAligner: accepted and confirmed by later keyframes
    inliers: int = 0               # visual: landmark matches consistent with the transform
    reproj_rmse_px: float = -1.0   # visual: their reprojection RMSE (pixels at the feature scale)
    agreeing_frames: int = 0       # visual: keyframes with enough inliers of their own
    surface_samples: int = 0       # visual: session landmarks checked against the map's surfaces
    surface_ratio: float = 0.0     # visual: their median depth / the map's depth there
    inlier_thickness_m: float = 0.0  # visual: spread of the inlier landmarks off their best plane

    def to_dict(self) -> dict:
        d = asdict(self)
        d["map_T_session"] = np.asarray(self.map_T_session, float).tolist()
        d["rmse_m"] = float(self.rmse_m) if np.isfinite(self.rmse_m) else None
        d["reproj_rmse_px"] = float(self.reproj_rmse_px) if np.isfinite(self.reproj_rmse_px) else None
        return d


# ---------------------------------------------------------------- point clouds
def _cloud(pts_n3: np.ndarray, normals_n3: Optional[np.ndarray] = None) -> o3d.geometry.PointCloud:
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(pts_n3, np.float64)))
    if normals_n3 is not None:
        pc.normals = o3d.utility.Vector3dVector(np.asarray(normals_n3, np.float64))
    return pc


def _canonical(pc: o3d.geometry.PointCloud) -> o3d.geometry.PointCloud:
    """Points in a canonical order (sorted by position at 0.1 mm) with unit normals.
    Why: marching-cubes vertices come in Open3D's hash-map order, which differs between
    runs, RANSAC draws by index, and voxel_down_sample averages normals without
    renormalising them."""
    if len(pc.points) == 0:
        return pc
    pts = np.asarray(pc.points)
    q = np.round(pts * 1e4).astype(np.int64)
    order = np.lexsort((q[:, 2], q[:, 1], q[:, 0]))
    out = _cloud(pts[order])
    if pc.has_normals():
        n = np.asarray(pc.normals)[order]
        out.normals = o3d.utility.Vector3dVector(n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9))
    return out


def map_cloud(tsdf_map: TsdfMap, voxel_m: float = 0.02) -> o3d.geometry.PointCloud:
    """Surface points of a TSDF map (marching-cubes vertices, its world frame, metres) with
    vertex normals (pointing into observed free space), voxel-downsampled to `voxel_m`."""
    mesh = tsdf_map.extract_mesh()
    if len(mesh.vertices) == 0:
        return o3d.geometry.PointCloud()
    mesh.compute_vertex_normals()
    pc = _canonical(_cloud(np.asarray(mesh.vertices), np.asarray(mesh.vertex_normals)))
    return _canonical(pc.voxel_down_sample(voxel_m))


def session_cloud(depths: Sequence[np.ndarray], Ks: Sequence[np.ndarray], poses: Sequence[np.ndarray],
                  voxel_m: float = 0.02, depth_max_m: float = 3.5, method: str = "tsdf",
                  tsdf_config: Optional[TsdfConfig] = None) -> o3d.geometry.PointCloud:
    """Point cloud with normals (session world frame, metres) of a session's keyframes:
    depth maps (float32 metres, 0 = none), their intrinsics, and `world_T_cam` poses.

    method "tsdf" (default): fuse into a small TsdfMap (the same surface model and smoothing
    as the stored map; normals from its mesh; ~15 ms per 256x192 view); "backproject":
    back-project, downsample, estimate normals and orient them towards each view's camera."""
    if not (len(depths) == len(Ks) == len(poses)):
        raise ValueError(f"session_cloud: {len(depths)} depths, {len(Ks)} Ks and {len(poses)} poses")
    if method == "tsdf":
        m = TsdfMap(tsdf_config or TsdfConfig(depth_max_m=depth_max_m), block_count=2048)
        for d, K, T in zip(depths, Ks, poses):
            m.integrate(d, K, T)
        return map_cloud(m, voxel_m)
    if method != "backproject":
        raise ValueError(f"session_cloud: method must be 'tsdf' or 'backproject', got {method!r}")
    out = o3d.geometry.PointCloud()
    for d, K, T in zip(depths, Ks, poses):
        d = np.where(np.asarray(d) <= depth_max_m, d, 0).astype(np.float32)
        pts_cam_n3, _ = backproject_depth(d, np.asarray(K, np.float64))
        if len(pts_cam_n3) == 0:
            continue
        T = np.asarray(T, np.float64)
        pc = _cloud(pts_cam_n3 @ T[:3, :3].T + T[:3, 3]).voxel_down_sample(voxel_m)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel_m, max_nn=30))
        pc.orient_normals_towards_camera_location(T[:3, 3])
        out += pc
    return _canonical(out.voxel_down_sample(voxel_m)) if len(out.points) else out


def _features(pc: o3d.geometry.PointCloud, cfg: RelocConfig):
    """(cloud downsampled to feature_voxel_m with normals, its FPFH features)."""
    v = cfg.feature_voxel_m
    down = _canonical(pc.voxel_down_sample(v))
    if not down.has_normals():
        down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.normal_radius_vox * v, max_nn=30))
    fpfh = _reg.compute_fpfh_feature(
        down, o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.fpfh_radius_vox * v, max_nn=100))
    return down, fpfh


def _ransac_one_thread(src, dst, src_f, dst_f, dist_m: float, cfg: RelocConfig, seed: int) -> np.ndarray:
    """Open3D's feature-matching RANSAC, seeded; reproducible only with Open3D on one thread:
    on several TBB threads the draws from Open3D's shared generator interleave (and the early
    stop depends on timing), so one seed gave different transforms from run to run."""
    checkers = [_reg.CorrespondenceCheckerBasedOnEdgeLength(cfg.ransac_edge_length),
                _reg.CorrespondenceCheckerBasedOnDistance(dist_m)]
    criteria = _reg.RANSACConvergenceCriteria(cfg.ransac_max_iterations, cfg.ransac_confidence)
    o3d.utility.random.seed(int(seed))
    r = _reg.registration_ransac_based_on_feature_matching(
        src, dst, src_f, dst_f, False, dist_m, _reg.TransformationEstimationPointToPoint(False),
        cfg.ransac_n, checkers, criteria)
    return np.asarray(r.transformation)


def _deterministic_ransac(src, dst, src_f, dst_f, dist_m: float, cfg: RelocConfig, seed: int) -> np.ndarray:
    """`_ransac_one_thread` in this process (no worker process): Open3D is held to one thread
    meanwhile, for the whole process."""
    prev = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    try:
        return _ransac_one_thread(src, dst, src_f, dst_f, dist_m, cfg, seed)
    finally:
        o3d.utility.set_max_threads(prev)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def alignment_error(map_T_session_est: np.ndarray, map_T_session_true: np.ndarray,
                    pts_session_n3: Optional[np.ndarray] = None) -> tuple[float, float]:
    """(translation metres, rotation degrees) of the map-frame correction
    E = est @ true⁻¹. The translation is the displacement E makes at the centroid of
    `pts_session_n3` (session frame; default the session origin), i.e. where the hint is
    used: the translation parts of the 4x4s themselves depend on where the session origin
    lies and mix in rotation error times that lever arm."""
    E = np.asarray(map_T_session_est, float) @ invert_T(np.asarray(map_T_session_true, float))
    c_s = np.zeros(3) if pts_session_n3 is None or len(pts_session_n3) == 0 else np.asarray(pts_session_n3).mean(0)
    T = np.asarray(map_T_session_true, float)
    c_m = T[:3, :3] @ c_s + T[:3, 3]
    return float(np.linalg.norm(E[:3, :3] @ c_m + E[:3, 3] - c_m)), rotation_angle_deg(E[:3, :3])


# ---------------------------------------------------------------- relocaliser
class Relocaliser:
    """Aligns session clouds to one stored map. The map's ICP pyramid is computed once here,
    its FPFH features once in the RANSAC worker process (`edge_app.ransac_worker`; here they
    took 0.7-0.8 s of 1.6-1.7 s for the 7-Scenes kitchen)."""

    def __init__(self, stored_map, config: RelocConfig = RelocConfig(), seed: int = 0,
                 ransac_process: bool = True):
        """`stored_map`: the location's TsdfMap (its world frame), or a PointCloud of its
        surface with normals (then no visibility check: cloud-only thresholds apply).
        `ransac_process`: RANSAC in a child process (stopped at once when an attempt is no
        longer needed); False, or if the process cannot start or dies: in the calling
        thread, with the same results."""
        self.config = config
        self.seed = int(seed)
        self.tsdf_map = stored_map if isinstance(stored_map, TsdfMap) else None
        pc = map_cloud(stored_map, 0.01) if self.tsdf_map is not None else _canonical(stored_map)
        if len(pc.points) == 0:
            raise ValueError("Relocaliser: the stored map has no surface")
        if not pc.has_normals():
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.05, max_nn=30))
        self.map_pc = pc
        self._map_levels = {s: _canonical(pc.voxel_down_sample(s / 2)) for s in config.icp_scales_m}
        self._map_eval = self._map_levels[min(config.icp_scales_m)]
        self._map_features = None       # (downsampled cloud, FPFH) for RANSAC in this thread
        self.ransac_worker = None
        self.ransac_fallback: Optional[str] = None   # why RANSAC runs in this thread, if it does
        self._use_process = ransac_process
        if ransac_process:
            self._start_worker()

    def _start_worker(self) -> None:
        from .ransac_worker import RansacWorker, RansacWorkerError
        try:
            self.ransac_worker = RansacWorker(np.asarray(self.map_pc.points), np.asarray(self.map_pc.normals),
                                              self.config)
        except (OSError, ValueError, RansacWorkerError) as e:     # ValueError: no pass_fds (not POSIX)
            self._fall_back(f"the RANSAC worker process did not start: {e}")

    def close(self) -> None:
        """Stop the RANSAC worker process now (a later attempt starts another)."""
        if self.ransac_worker is not None:
            self.ransac_worker.close()

    def _fall_back(self, why: str) -> None:
        import warnings
        warnings.warn(f"relocalisation: {why}; RANSAC runs in the relocalising thread", RuntimeWarning)
        self.ransac_fallback = why
        self.ransac_worker = None

    def _ransac(self, src_down, src_fpfh, dist_m: float, seed: int,
                stop: Optional[Callable[[], bool]]) -> Optional[np.ndarray]:
        """map_T_session from one seeded RANSAC run; None if `stop()` turned true meanwhile."""
        if self._use_process and self.ransac_fallback is None and self.ransac_worker.closed:
            self._start_worker()            # stopped (`close`, or an attempt asked to stop)
        if self.ransac_worker is not None:
            from .ransac_worker import RansacWorkerError
            try:
                return self.ransac_worker.ransac(np.asarray(src_down.points), np.asarray(src_fpfh.data),
                                                 dist_m, seed, stop)
            except RansacWorkerError as e:
                if (stop is not None and stop()) or self.ransac_worker.closed:     # stopped, not died
                    return None
                self._fall_back(str(e))
        if self._map_features is None:
            self._map_features = _features(self.map_pc, self.config)
        map_down, map_fpfh = self._map_features
        return _deterministic_ransac(src_down, map_down, src_fpfh, map_fpfh, dist_m, self.config, seed)

    @property
    def retry_after_keyframes(self) -> int:
        """How many more keyframes to collect after a refused attempt before the next one."""
        return self.config.retry_after_keyframes

    # ------------------------------------------------------------------ pieces
    def refine(self, src: o3d.geometry.PointCloud, map_T_session: np.ndarray) -> np.ndarray:
        """Multi-scale point-to-plane ICP from an initial map_T_session."""
        cfg = self.config
        T = map_T_session
        for s, iters in zip(cfg.icp_scales_m, cfg.icp_iterations):
            s_down = src.voxel_down_sample(max(s / 2, cfg.session_voxel_m))
            T = _reg.registration_icp(s_down, self._map_levels[s], s, T,
                                      _reg.TransformationEstimationPointToPlane(),
                                      _reg.ICPConvergenceCriteria(1e-4, 1e-4, iters)).transformation
        return np.asarray(T)

    def _score(self, src: o3d.geometry.PointCloud, map_T_session: np.ndarray) -> tuple[float, float, float]:
        """(fitness, inlier RMSE metres, constraint) at eval_distance_m."""
        d = self.config.eval_distance_m
        ev = _reg.evaluate_registration(src, self._map_eval, d, map_T_session)
        n_in = len(ev.correspondence_set)
        constraint = 0.0
        if n_in >= 6:
            info = _reg.get_information_matrix_from_point_clouds(src, self._map_eval, d, map_T_session)
            constraint = float(np.linalg.eigvalsh(np.asarray(info))[0] / n_in)
        return float(ev.fitness), (float(ev.inlier_rmse) if n_in else float("inf")), constraint

    def visibility(self, views, map_T_session: np.ndarray) -> tuple[float, float, float]:
        """(agree, see_through, overlap) of session views [(depth_hw metres, K_33,
        session_T_cam)] against the stored map rendered at map_T_session @ session_T_cam.
        Over the pixels where both have depth (away from depth edges, where a sub-pixel
        shift flips between two surfaces): agree = |d_s - d_map| < 5 cm + 2 %, see_through =
        d_s > d_map + 15 cm + 5 % (the session sees well behind a surface the map holds;
        the wide margin keeps real sensor noise out of it), as fractions of those pixels;
        overlap = those pixels / session depth pixels. d_s < d_map is no evidence (space the
        map never observed, or a new object)."""
        if self.tsdf_map is None:
            raise ValueError("visibility needs the stored map as a TsdfMap")
        cfg = self.config
        band = int(cfg.vis_silhouette_px)
        kernel = np.ones((2 * band + 1, 2 * band + 1), np.uint8) if band > 0 else None
        agree = behind = both_n = valid_n = 0
        for depth_hw, K_33, session_T_cam in views:
            d = np.asarray(depth_hw, np.float32)
            d = np.where(np.isfinite(d) & (d > 0) & (d <= cfg.depth_max_m), d, np.float32(0))
            h, w = d.shape
            r, _ = self.tsdf_map.render(np.asarray(K_33, np.float64),
                                        map_T_session @ np.asarray(session_T_cam, np.float64),
                                        size_wh=(w, h), depth_max_m=cfg.depth_max_m + 1.0,
                                        silhouette_band_px=band)
            ok = d > 0
            valid_n += int(np.count_nonzero(ok))
            if kernel is not None:
                hi = cv2.dilate(d, kernel)
                lo = cv2.erode(np.where(ok, d, np.float32(1e4)), kernel)
                ok &= (hi - lo) <= np.float32(0.1) * d
            both = ok & (r > 0)
            diff = d - r
            agree += int(np.count_nonzero(both & (np.abs(diff) < cfg.vis_tolerance_m + cfg.vis_tolerance_rel * d)))
            behind += int(np.count_nonzero(both & (diff > cfg.see_through_m + cfg.see_through_rel * d)))
            both_n += int(np.count_nonzero(both))
        if both_n == 0:
            return 0.0, 0.0, 0.0
        return agree / both_n, behind / both_n, both_n / max(valid_n, 1)

    def _judge(self, a: Alignment, with_views: bool) -> list[str]:
        """Reasons to refuse `a` (empty: accept)."""
        cfg = self.config
        why = []
        min_fit = cfg.min_fitness if with_views else cfg.min_fitness_no_views
        if a.fitness < min_fit:
            why.append(f"fitness {a.fitness:.3f} < {min_fit}")
        if a.rmse_m > cfg.max_rmse_m:
            why.append(f"rmse {a.rmse_m * 100:.2f} cm > {cfg.max_rmse_m * 100:.2f} cm")
        if a.constraint < cfg.min_constraint:
            why.append(f"geometry does not pin down all 6 DoF (constraint {a.constraint:.4f} "
                       f"< {cfg.min_constraint})")
        if with_views:
            if a.visible_overlap < cfg.min_visible_overlap:
                why.append(f"map visible in {a.visible_overlap:.2f} of the session's pixels "
                           f"< {cfg.min_visible_overlap}")
            if a.visible_agree < cfg.min_visible_agree:
                why.append(f"depth agrees with the map in {a.visible_agree:.3f} of co-visible pixels "
                           f"< {cfg.min_visible_agree}")
            if a.see_through > cfg.max_see_through:
                why.append(f"session sees through map surfaces in {a.see_through:.3f} > {cfg.max_see_through}")
        if cfg.max_tilt_deg is not None and a.tilt_deg > cfg.max_tilt_deg:
            why.append(f"tilt {a.tilt_deg:.1f} deg > {cfg.max_tilt_deg} deg (gravity prior)")
        return why

    # ------------------------------------------------------------------ attempt
    def try_align(self, session_pc: o3d.geometry.PointCloud, views=None, seed: Optional[int] = None,
                  stop: Optional[Callable[[], bool]] = None) -> Alignment:
        """One attempt: `map_T_session` for a session cloud (session world frame, metres, with
        normals, e.g. from `session_cloud`). `views`: optional [(depth_hw, K_33,
        session_T_cam)] of the keyframes in the cloud, enabling the visibility check (and the
        lower fitness floor). Never raises for "not found": returns accepted=False with the
        reasons. Deterministic for a given seed (default: the Relocaliser's). `stop`: asked
        before and after each RANSAC run; True ends the attempt there, refused ("stopped")."""
        t0 = time.perf_counter()
        cfg = self.config
        n = len(session_pc.points)
        extent = 0.0
        if n:
            b = session_pc.get_axis_aligned_bounding_box()
            extent = float(np.linalg.norm(b.get_max_bound() - b.get_min_bound()))
        out = Alignment(False, "", n_session_points=n, session_extent_m=extent)
        if n < cfg.min_session_points or extent < cfg.min_extent_m:
            out.reason = (f"not enough seen yet: {n} points (need {cfg.min_session_points}), extent "
                          f"{extent:.2f} m (need {cfg.min_extent_m:.2f} m)")
            out.time_s = time.perf_counter() - t0
            return out
        session_pc = _canonical(session_pc)
        if not session_pc.has_normals():
            session_pc.estimate_normals(
                o3d.geometry.KDTreeSearchParamHybrid(radius=3 * cfg.session_voxel_m, max_nn=30))
        with_views = views is not None and self.tsdf_map is not None
        src_down, src_fpfh = _features(session_pc, cfg)
        dist = cfg.ransac_distance_vox * cfg.feature_voxel_m
        base_seed = self.seed if seed is None else int(seed)
        best, best_key = None, None
        for k in range(max(1, cfg.ransac_restarts)):
            if stop is not None and stop():
                break
            T = self._ransac(src_down, src_fpfh, dist, base_seed + k, stop)
            if T is None or (stop is not None and stop()):
                break
            T = self.refine(session_pc, T)
            cand = Alignment(False, "", map_T_session=T, n_session_points=n, session_extent_m=extent)
            cand.fitness, cand.rmse_m, cand.constraint = self._score(session_pc, T)
            cand.tilt_deg = float(np.degrees(np.arccos(np.clip(
                (T[:3, :3] @ _unit(cfg.up_session)) @ _unit(cfg.up_map), -1.0, 1.0))))
            if with_views:
                cand.visible_agree, cand.see_through, cand.visible_overlap = self.visibility(views, T)
            why = self._judge(cand, with_views)
            cand.accepted, cand.reason = not why, ("accepted" if not why else "; ".join(why))
            key = (cand.accepted, cand.fitness)  # an accepted candidate first, then fitness
            if best is None or key > best_key:
                best, best_key = cand, key
        if stop is not None and stop():
            out.reason = "stopped: no alignment needed any more"
            best = out
        best.time_s = time.perf_counter() - t0
        return best


# ---------------------------------------------------------------- session bookkeeping
class AlignerProgress:
    """What every aligner reports (`RevisitAligner`, `visual_reloc.VisualAligner`): `accepted`
    (the Alignment once accepted), `gave_up`, and `attempts`, from which `done` and `time_s`."""
    accepted: Optional[Alignment]
    gave_up: bool
    attempts: list

    @property
    def done(self) -> bool:
        return self.accepted is not None or self.gave_up

    @property
    def time_s(self) -> float:
        """Total wall time spent in attempts (and confirmations) so far."""
        return float(sum(a.time_s for a in self.attempts))


class RevisitAligner(AlignerProgress):
    """Collects a session's keyframes and aligns them to the stored map.

    Policy: the first attempt at `first_attempt_keyframes`, then one after every
    `retry_after_keyframes` more. An accepted attempt is only *tentative*: after
    `confirm_keyframes` more keyframes an independent attempt (fresh RANSAC seed, grown
    cloud) must be accepted too and land within confirm_max_shift_m / confirm_max_rot_deg
    of it, and the new keyframes alone must not contradict the map under it. Why: in a
    self-similar room whose revisited part is barely mapped, a wrong pose that lays the
    session onto a similar, well-mapped part explains the views *better* than the truth
    (measured: 97 % of session points on map surfaces, agree 0.85, see-through 0.01 at
    100 deg off); such poses are not re-found by independent attempts, the true one is.
    Confirmed -> `accepted` (later keyframes are ignored); not confirmed -> dropped (if the
    independent attempt passed on its own elsewhere, it becomes the tentative one), the next
    attempt after `retry_after_keyframes`. After `give_up_after_keyframes` without a
    confirmed alignment, `gave_up` is set. Each attempt uses the last `max_session_keyframes`.

    `background=True`: attempts and confirmations run in a worker thread on a snapshot of
    the keyframes, and `add_keyframe` returns at once; a finished one takes effect at the
    next `add_keyframe` (its `ready_keyframes`), and `finish` waits for the one in flight.
    Why: one attempt took 8.8-14.7 s on 2 cores in the 7-Scenes revisit (README; RANSAC and
    ICP, which release the GIL), and a live session must go on predicting meanwhile. What it finds is the same as in line; only
    the keyframe at which it lands depends on the machine's speed. False (in line): every
    result lands at the keyframe that started it (reproducible replays and tests)."""

    def __init__(self, relocaliser: Relocaliser, method: str = "tsdf", background: bool = False):
        self.reloc = relocaliser
        self.method = method
        self.background = background
        self.depths: list = []
        self.Ks: list = []
        self.poses: list = []
        self.attempts: list[Alignment] = []   # every attempt and confirmation, in order
        self.accepted: Optional[Alignment] = None
        self.tentative: Optional[Alignment] = None
        self.keyframes_seen = 0
        self.gave_up = False
        self._next_at = relocaliser.config.first_attempt_keyframes
        self._job = None                       # background: (Future, apply) of the one in flight
        self._cancelled = threading.Event()

    @property
    def in_flight(self) -> bool:
        """A background attempt or confirmation is running."""
        return self._job is not None

    def add_keyframe(self, depth_hw: np.ndarray, K_33: np.ndarray, session_T_cam: np.ndarray) -> Optional[Alignment]:
        """Add one keyframe (depth float32 metres at any size with its K, pose in the session
        world). Returns the Alignment of the attempt or confirmation that took effect at this
        keyframe, else None. `accepted` is set once an alignment is confirmed."""
        if self.done:
            return None
        cfg = self.reloc.config
        self.depths.append(np.asarray(depth_hw, np.float32))
        self.Ks.append(np.asarray(K_33, np.float64))
        self.poses.append(np.asarray(session_T_cam, np.float64))
        self.keyframes_seen += 1
        if len(self.depths) > cfg.max_session_keyframes:
            del self.depths[0], self.Ks[0], self.poses[0]
        out = self._collect(wait=False)
        if self._job is None and self.tentative is not None and self.keyframes_seen >= self._next_at:
            out = self._start(self._confirm, self._apply_confirm, self.tentative) or out
        if (self._job is None and self.tentative is None and self.accepted is None
                and self.keyframes_seen >= self._next_at):
            out = self._start(self._attempt, self._apply_attempt) or out
        if (self.accepted is None and self._job is None and cfg.give_up_after_keyframes is not None
                and self.keyframes_seen >= cfg.give_up_after_keyframes):
            self.gave_up = True
        return out

    def finish(self) -> Optional[Alignment]:
        """End of the session: wait for the attempt in flight and let it take effect (no
        further keyframes come, so a tentative alignment stays unconfirmed)."""
        return self._collect(wait=True)

    def wait(self) -> None:
        """Block until the attempt in flight (if any) has finished; it still takes effect only
        at the next `add_keyframe` or `finish`, as it would have without the wait."""
        if self._job is not None:
            self._job[0].exception()

    def cancel(self) -> None:
        """No alignment is needed any more (another aligner accepted): the attempt in flight
        stops at its next step, is refused, and no new one starts."""
        self._cancelled.set()
        self.gave_up = self.accepted is None

    # ------------------------------------------------------------------ running
    def _start(self, compute, apply, *args) -> Optional[Alignment]:
        """Compute on a snapshot of the keyframes: in line (then applied and returned) or in
        the background worker (None now; applied by `_collect`)."""
        snap = (list(self.depths), list(self.Ks), list(self.poses), self.keyframes_seen,
                self.reloc.seed + 1000 * len(self.attempts))
        if not self.background:
            return apply(compute(snap, *args))
        # one attempt at a time per process: they share the Relocaliser's RANSAC process (and
        # without it each pins all of Open3D to one thread, `_deterministic_ransac`)
        self._job = (worker("relocalise").submit(compute, snap, *args), apply)
        return None

    def _collect(self, wait: bool) -> Optional[Alignment]:
        if self._job is None or not (wait or self._job[0].done()):
            return None
        (future, apply), self._job = self._job, None
        result = future.result()
        if self._cancelled.is_set():            # recorded as it came out, but it changes nothing now
            a = result[0] if isinstance(result, tuple) else result
            a.ready_keyframes = self.keyframes_seen
            self.attempts.append(a)
            return a
        return apply(result)

    def _session_cloud(self, snap):
        cfg = self.reloc.config
        depths, Ks, poses = snap[:3]
        return session_cloud(depths, Ks, poses, cfg.session_voxel_m, cfg.depth_max_m, self.method)

    def _attempt(self, snap) -> Alignment:
        t0 = time.perf_counter()
        a = self.reloc.try_align(self._session_cloud(snap), views=list(zip(*snap[:3])),
                                 stop=self._cancelled.is_set)
        a.time_s = time.perf_counter() - t0
        a.keyframes = snap[3]
        return a

    def _apply_attempt(self, a: Alignment) -> Alignment:
        cfg = self.reloc.config
        a.ready_keyframes = self.keyframes_seen
        self.attempts.append(a)
        if a.accepted and cfg.confirm_keyframes > 0:
            self.tentative = a
            self._next_at = max(a.keyframes + cfg.confirm_keyframes, self.keyframes_seen + 1)
        elif a.accepted:
            a.confirmed = True
            self.accepted = a
        else:
            self._next_at = max(a.keyframes + cfg.retry_after_keyframes, self.keyframes_seen + 1)
        return a

    def _confirm(self, snap, tent: Alignment) -> tuple[Alignment, str]:
        """An independent attempt (fresh RANSAC seed) on the grown cloud must be accepted and
        land within confirm_max_shift_m / confirm_max_rot_deg of the tentative alignment,
        and the keyframes added since must agree with the map under it on their own.
        (the confirmation, "confirmed" | "relocated" | "dropped")."""
        cfg = self.reloc.config
        t0 = time.perf_counter()
        views = list(zip(*snap[:3]))
        seen = snap[3]
        n_new = min(seen - tent.keyframes, len(views))
        pc = self._session_cloud(snap)
        c = self.reloc.try_align(pc, views=views, seed=snap[4], stop=self._cancelled.is_set)
        c.kind, c.keyframes = "confirm", seen
        shift_m, rot_deg = alignment_error(c.map_T_session, tent.map_T_session, np.asarray(pc.points))
        agree, see, overlap = self.reloc.visibility(views[len(views) - n_new:], c.map_T_session)
        why = []
        if not c.accepted:
            why.append(f"the independent attempt was refused ({c.reason})")
        elif shift_m > cfg.confirm_max_shift_m or rot_deg > cfg.confirm_max_rot_deg:
            why.append(f"the independent attempt landed {shift_m * 100:.1f} cm / {rot_deg:.2f} deg away")
        elif overlap >= cfg.min_visible_overlap and (agree < cfg.min_visible_agree or see > cfg.max_see_through):
            why.append(f"the {n_new} new keyframes disagree with the map (agree {agree:.2f}, "
                       f"see-through {see:.3f})")
        if why:
            relocated = c.accepted and (shift_m > cfg.confirm_max_shift_m or rot_deg > cfg.confirm_max_rot_deg)
            c.accepted = False
            c.reason = "tentative alignment not confirmed: " + "; ".join(why)
            verdict = "dropped"
            if relocated:  # the independent attempt passed on its own: it becomes the tentative one
                c.reason += "; that attempt is now the tentative alignment"
                verdict = "relocated"
        else:
            c.confirmed = True
            c.reason = (f"accepted at {tent.keyframes} keyframes, confirmed at {seen} by an "
                        f"independent attempt ({shift_m * 100:.1f} cm / {rot_deg:.2f} deg apart)")
            verdict = "confirmed"
        c.time_s = time.perf_counter() - t0
        return c, verdict

    def _apply_confirm(self, result: tuple[Alignment, str]) -> Alignment:
        cfg = self.reloc.config
        c, verdict = result
        c.ready_keyframes = self.keyframes_seen
        if verdict == "confirmed":
            self.accepted = c
            self.tentative = None
        elif verdict == "relocated":
            self.tentative = dataclasses.replace(c, accepted=True, kind="attempt", reason="accepted")
            self._next_at = max(c.keyframes + cfg.confirm_keyframes, self.keyframes_seen + 1)
        else:
            self.tentative = None
            self._next_at = max(c.keyframes + cfg.retry_after_keyframes, self.keyframes_seen + 1)
        self.attempts.append(c)
        return c


# ---------------------------------------------------------------- metadata
def alignment_record(result: Alignment, session_id: str) -> dict:
    """JSON-able record of an alignment for the map header (see ALIGNMENT_META_KEY):
    session_id, map_T_session (4x4 nested list, metres), fitness, rmse_m, constraint,
    visible_agree, see_through, visible_overlap, accepted, reason, keyframes, kind, the visual
    aligner's inliers / reproj_rmse_px / agreeing_frames / surface_samples, time_s, and
    time_utc (ISO-8601 UTC, when this record was made)."""
    return {
        "session_id": str(session_id),
        "map_T_session": np.asarray(result.map_T_session, float).tolist(),
        "fitness": float(result.fitness),
        "rmse_m": float(result.rmse_m) if np.isfinite(result.rmse_m) else None,
        "constraint": float(result.constraint),
        "visible_agree": float(result.visible_agree),
        "see_through": float(result.see_through),
        "visible_overlap": float(result.visible_overlap),
        "accepted": bool(result.accepted),
        "reason": str(result.reason),
        "keyframes": int(result.keyframes),
        "kind": str(result.kind),
        "inliers": int(result.inliers),
        "reproj_rmse_px": float(result.reproj_rmse_px) if np.isfinite(result.reproj_rmse_px) else None,
        "agreeing_frames": int(result.agreeing_frames),
        "surface_samples": int(result.surface_samples),
        "surface_ratio": float(result.surface_ratio),
        "inlier_thickness_m": float(result.inlier_thickness_m),
        "time_s": float(result.time_s),
        "time_utc": utc_now(),
    }


def merged_alignment_meta(header: Optional[dict], record: dict) -> dict:
    """The `meta` entry for MapStore.save with this session's record added to those of earlier
    sessions in `header` (as read by `MapStore.load(...)[1]`): {ALIGNMENT_META_KEY:
    {session_id: record, ...}}. (MapStore also merges it into the stored records itself.)"""
    old = dict(((header or {}).get("extra") or {}).get(ALIGNMENT_META_KEY) or {})
    old[str(record["session_id"])] = record
    return {ALIGNMENT_META_KEY: old}


__all__ = ["RelocConfig", "Alignment", "Relocaliser", "RevisitAligner", "AlignerProgress", "map_cloud",
           "session_cloud", "alignment_record", "merged_alignment_meta", "alignment_error", "ALIGNMENT_META_KEY"]
