"""Visual relocalisation against a location's stored landmarks (issue 6).

Why, next to the dense-geometry `Relocaliser`: that one needs the session's *predicted* depth
to fit the stored surface to ~3 cm, and a network with Abs Rel ~0.2 on real frames does not
give that (measured on 7-Scenes: 0 of 10 moved revisits accepted). Image features do not need
the predicted depth at all:

- **Landmarks** (`LandmarkBuilder`): every keyframe's ORB features (on the image at
  `feature_width_px`) are matched (ratio test) with those of the previous
  `triangulate_with` keyframes and triangulated from the two poses, which VIO gives metric
  and accurate relative to each other. A point is kept when it lies in front of both
  cameras, reprojects within `max_triangulation_px` in both and is seen under at least
  `min_parallax_deg`. They are stored in the map's frame next to the map (`Landmarks.save`).
- **Alignment** (`VisualAligner`): each revisit keyframe's features are matched with the stored
  landmarks; PnP RANSAC (OpenCV) gives the keyframe's pose in the map, and its session pose
  turns that into a candidate `map_T_session`. Candidates are scored on the matches of all
  recent keyframes together and the best is refined on their joint reprojection error.
  Accepted when `min_inliers` matches from at least `min_frames` keyframes (each with
  `min_frame_inliers`) agree on one transform within `max_rmse_px`: independent views
  agreeing on one pose; chance matches in another room do not. With the stored map given,
  the session's own landmarks must also sit at the depth of the map's surfaces (up to the
  map's scale error): repeated textures can fool the landmarks, not the room's shape.

OpenCV does the features, matching, triangulation and RANSAC. The joint refinement is written
here because OpenCV's PnP solvers take a single camera, and this is one unknown transform seen
through several cameras with known relative poses (Gauss-Newton, 6 parameters, numerical
Jacobian, a few hundred points).
"""
from __future__ import annotations

import hashlib
import io
import threading
import time
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from .frame import scale_K
from .geometry import invert_T, project_camera, transform_points
from .relocalise import AlignerProgress, Alignment, alignment_error

LANDMARKS_FILE = "landmarks.npz"
LANDMARKS_FORMAT = "edge-app-landmarks"
LANDMARKS_VERSION = 1
DESC_BYTES = 32                         # ORB descriptor, 256 bits


class LandmarkError(ValueError):
    """A landmarks file that cannot be used (missing parts, wrong version, bad checksum)."""

    def __init__(self, path, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path, self.problem = path, problem


@dataclass(frozen=True)
class VisualConfig:
    """Feature, triangulation and acceptance parameters (pixels at `feature_width_px`)."""

    feature_width_px: int = 640          # features on the image resized to this width (VGA)
    n_features: int = 1500               # ORB keypoints per image (2000: 19 ms per keyframe, no better)
    ratio: float = 0.8                   # Lowe ratio test on Hamming distances
    triangulate_with: int = 1            # previous keyframes each keyframe is triangulated with (2: +50 % time)
    max_triangulation_px: float = 2.0
    min_parallax_deg: float = 1.5
    min_depth_m: float = 0.2
    max_depth_m: float = 8.0
    max_landmarks: int = 60_000          # per location (newest kept): ~2.6 MB on disk
    pnp_reproj_px: float = 3.0
    pnp_iterations: int = 1000
    min_frame_inliers: int = 10          # a keyframe counts as agreeing with this many inliers
    min_frames: int = 2                  # independent keyframes that must agree
    min_inliers: int = 60                # joint inliers over the recent keyframes
    # the inlier landmarks' spread off their best-fit plane: a repeated texture (tiles,
    # wallpaper, the synthetic rooms' mirrored textures) supports a wrong transform from one
    # surface. Measured (bench_visual, 1500 features): right 0.20 m (7-Scenes, 127 inliers);
    # accepted-looking wrong ones 0.036-0.136 m with 30-167 inliers
    min_inlier_thickness_m: float = 0.15
    max_rmse_px: float = 2.0             # joint reprojection RMSE of the inliers
    max_frames: int = 10                 # recent keyframes scored together
    give_up_after_keyframes: Optional[int] = 60
    # check against the stored TSDF: the session's own landmarks (triangulated from its poses,
    # accurate to a few %) seen through the map rendered at the candidate transform. A repeated
    # texture (the synthetic rooms' mirrored tiles) can make the stored landmarks agree on a
    # wrong transform; the room's shape then puts the map's surfaces at the wrong depth. The
    # map is fused from *predicted* depth, so its surfaces can be off in scale: the test is the
    # median landmark-depth / map-depth ratio. Measured (`python -m edge_app.bench_visual`,
    # shipped step-3978 model): right transforms 1.01 (synthetic) and 1.22 (7-Scenes), wrong
    # ones 0.55 and 0.73 (85 cm / 15 deg and 127 cm / 15 deg off); a window of 0.8-1.3 keeps
    # both right ones, with margins of only 0.07-0.08 (see the README). It is not enough on its
    # own: a later candidate of the 85 cm one reached 0.84, which min_inlier_thickness_m
    # refuses. Absolute agreement
    # (5 cm + 3 %) did not separate (right 0.18 on 7-Scenes, wrong 0.03-0.04), nor did the
    # predicted depth of the session itself (wrong transforms agreed up to 0.73).
    verify_size_wh: tuple = (320, 240)   # render size of the check
    verify_tolerance_m: float = 0.05     # agree (diagnostic): |z - d_map| < 5 cm + 3 % of z
    verify_tolerance_rel: float = 0.03
    verify_behind_m: float = 0.10        # behind (diagnostic): z > d_map + 10 cm + 5 %
    verify_behind_rel: float = 0.05
    verify_min_samples: int = 20         # session landmarks where the map has a surface
    verify_ratio_range: tuple = (0.8, 1.3)


@dataclass
class FrameFeatures:
    """One keyframe's ORB features: pixel positions (at the feature scale, with `K_33` for
    that scale), descriptors (N, 32) uint8, and its pose (session world, metres)."""
    pts_n2: np.ndarray
    desc_n32: np.ndarray
    K_33: np.ndarray
    world_T_cam: np.ndarray
    size_wh: tuple = (640, 480)          # the feature image's size
    # the landmarks this keyframe triangulated with earlier ones, as seen from it: pixels (at
    # the feature scale) and camera z (metres); sparse but accurate depth, from poses alone
    sample_uv_n2: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    sample_z_n: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    # `match_features` results with this keyframe as the query: id(other) -> (weak ref to other,
    # ratio, pairs); weak, or every keyframe would keep the ones before it alive through its sources
    matched: dict = field(default_factory=dict, repr=False, compare=False)


def extract_features(rgb_hw3: np.ndarray, K_33: np.ndarray, world_T_cam: np.ndarray,
                     config: VisualConfig = VisualConfig(), orb=None) -> FrameFeatures:
    h, w = rgb_hw3.shape[:2]
    s = config.feature_width_px / w
    img = rgb_hw3 if s == 1 else cv2.resize(rgb_hw3, (config.feature_width_px, int(round(h * s))),
                                             interpolation=cv2.INTER_AREA)
    grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    orb = orb or cv2.ORB_create(nfeatures=config.n_features)
    kp, desc = orb.detectAndCompute(grey, None)
    K = scale_K(np.asarray(K_33, np.float64), (w, h), (grey.shape[1], grey.shape[0]))
    if desc is None:
        desc = np.zeros((0, DESC_BYTES), np.uint8)
    return FrameFeatures(np.float32([k.pt for k in kp]).reshape(-1, 2), desc, K,
                         np.asarray(world_T_cam, np.float64), (grey.shape[1], grey.shape[0]))


def same_features(a: VisualConfig, b: VisualConfig) -> bool:
    """Whether `extract_features` gives the same features under both configurations."""
    return (a.n_features, a.feature_width_px) == (b.n_features, b.feature_width_px)


def match(desc_a: np.ndarray, desc_b: np.ndarray, ratio: float) -> np.ndarray:
    """(M, 2) index pairs a -> b passing the ratio test (brute-force Hamming)."""
    if len(desc_a) == 0 or len(desc_b) < 2:
        return np.zeros((0, 2), np.int64)
    knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(desc_a, desc_b, k=2)
    out = [(m[0].queryIdx, m[0].trainIdx) for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    return np.array(out, np.int64).reshape(-1, 2)


MATCHES_KEPT = 8                        # per keyframe: its sources and the keyframe before it


def match_features(query: FrameFeatures, train: FrameFeatures, ratio: float) -> np.ndarray:
    """`match` of two keyframes' descriptors, kept on `query` (the last `MATCHES_KEPT` pairs) so
    that the next caller with the same pair and ratio gets the same pairs without matching
    again. Why: with the source-pose check on, it and the landmarks both match each keyframe
    with the one before it (and offline's pass 2 checks many of pass 1's pairs), and a
    brute-force match of 1,500 ORB features takes 3.7 ms (a Xeon with AVX-512) to 12-25 ms (an
    AMD EPYC with AVX2) per pair on 2 cores (README). The pairs are read-only: every caller
    gets the same array."""
    hit = query.matched.get(id(train))
    if hit is not None and hit[0]() is train and hit[1] == ratio:
        return hit[2]
    m = match(query.desc_n32, train.desc_n32, ratio)
    m.flags.writeable = False
    query.matched[id(train)] = (weakref.ref(train), ratio, m)
    while len(query.matched) > MATCHES_KEPT:
        del query.matched[next(iter(query.matched))]
    return m


def project(K_33: np.ndarray, cam_T_world: np.ndarray, pts_n3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) and camera depths (N,) of world points."""
    return project_camera(K_33, transform_points(cam_T_world, pts_n3))


# ---------------------------------------------------------------- landmarks
@dataclass
class Landmarks:
    """Triangulated feature points of a location: positions (N, 3) float32 metres in the map's
    world frame, ORB descriptors (N, 32) uint8."""
    points_n3: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    desc_n32: np.ndarray = field(default_factory=lambda: np.zeros((0, DESC_BYTES), np.uint8))

    def __len__(self) -> int:
        return len(self.points_n3)

    def transformed(self, map_T_session: np.ndarray) -> "Landmarks":
        pts = transform_points(np.asarray(map_T_session, np.float64), self.points_n3.astype(np.float64))
        return Landmarks(pts.astype(np.float32), self.desc_n32)

    def merged(self, newer: "Landmarks", max_n: int) -> "Landmarks":
        """These and `newer` (same frame); beyond `max_n` the oldest are dropped."""
        p = np.concatenate([self.points_n3, newer.points_n3])[-max_n:]
        d = np.concatenate([self.desc_n32, newer.desc_n32])[-max_n:]
        return Landmarks(p.astype(np.float32), d)

    def _digest(self) -> str:
        return hashlib.sha256(np.ascontiguousarray(self.points_n3).tobytes()
                              + np.ascontiguousarray(self.desc_n32).tobytes()).hexdigest()

    def to_bytes(self) -> bytes:
        """npz (no pickle): format, version, points, descriptors and their sha256."""
        buf = io.BytesIO()
        np.savez(buf, format=np.array(LANDMARKS_FORMAT), version=np.array(LANDMARKS_VERSION, np.int32),
                 points_n3=self.points_n3.astype("<f4"), desc_n32=self.desc_n32.astype(np.uint8),
                 sha256=np.array(self._digest()))
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes, path="<landmarks>") -> "Landmarks":
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as z:
                parts = {k: z[k] for k in z.files}
        except Exception as e:  # zipfile / numpy raise many kinds for damaged archives
            raise LandmarkError(path, f"not a readable landmarks file ({type(e).__name__}: {e})") from None
        need = {"format", "version", "points_n3", "desc_n32", "sha256"}
        if not need <= set(parts):
            raise LandmarkError(path, f"missing parts {sorted(need - set(parts))}")
        if str(parts["format"]) != LANDMARKS_FORMAT:
            raise LandmarkError(path, f"format {str(parts['format'])!r}, expected {LANDMARKS_FORMAT!r}")
        if int(parts["version"]) != LANDMARKS_VERSION:
            raise LandmarkError(path, f"version {int(parts['version'])}, this reader knows {LANDMARKS_VERSION}")
        p, d = parts["points_n3"], parts["desc_n32"]
        if p.ndim != 2 or p.shape[1] != 3 or p.dtype != np.float32 or d.shape != (len(p), DESC_BYTES) \
                or d.dtype != np.uint8:
            raise LandmarkError(path, f"bad shapes: points {p.shape} {p.dtype}, descriptors {d.shape} {d.dtype}")
        lm = cls(p, d)
        if lm._digest() != str(parts["sha256"]):
            raise LandmarkError(path, "checksum mismatch (corrupt file)")
        if not np.isfinite(p).all():
            raise LandmarkError(path, "non-finite landmark positions")
        return lm

    def save(self, path) -> None:
        """Crash-safe: a temporary file, fsynced, renamed over `path`, the folder fsynced; a
        failed write (e.g. disk full) leaves the old file as it was."""
        import os
        from .map_file import fsync_dir, write_bytes_durably
        path = Path(path)
        tmp = path.with_name(path.name + ".new")
        write_bytes_durably(tmp, self.to_bytes())
        os.replace(tmp, path)
        fsync_dir(path.parent)

    @classmethod
    def load(cls, path) -> "Landmarks":
        path = Path(path)
        try:
            data = path.read_bytes()
        except OSError as e:
            raise LandmarkError(path, f"cannot read ({e.strerror or e})") from None
        return cls.from_bytes(data, path)


class LandmarkBuilder:
    """A session's landmarks (session world frame), built keyframe by keyframe. `add_keyframe`
    returns the keyframe's features, so the aligner does not extract them again."""

    def __init__(self, config: VisualConfig = VisualConfig()):
        self.config = config
        self._orb = cv2.ORB_create(nfeatures=config.n_features)
        self.recent: list[FrameFeatures] = []
        self._pts: list[np.ndarray] = []
        self._desc: list[np.ndarray] = []

    @property
    def landmarks(self) -> Landmarks:
        if not self._pts:
            return Landmarks()
        return Landmarks(np.concatenate(self._pts).astype(np.float32), np.concatenate(self._desc))

    def add_keyframe(self, rgb_hw3: np.ndarray, K_33: np.ndarray, world_T_cam: np.ndarray,
                     features: Optional[FrameFeatures] = None) -> FrameFeatures:
        """`features`: the keyframe's, extracted already with the same feature settings
        (`same_features`; the source-pose check's), so they are not extracted again."""
        f = features if features is not None else extract_features(rgb_hw3, K_33, world_T_cam, self.config, self._orb)
        uv, z = [], []
        for old in self.recent[-self.config.triangulate_with:]:
            p, d, ib = self._triangulate(old, f)
            if len(p):
                self._pts.append(p)
                self._desc.append(d)
                uv.append(f.pts_n2[ib])
                z.append(project(f.K_33, invert_T(f.world_T_cam), p.astype(np.float64))[1].astype(np.float32))
        if uv:
            f.sample_uv_n2, f.sample_z_n = np.concatenate(uv), np.concatenate(z)
        self.recent = (self.recent + [f])[-self.config.triangulate_with:]
        return f

    def _triangulate(self, a: FrameFeatures, b: FrameFeatures) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points (world), descriptors and b's feature indices of the matches kept."""
        cfg = self.config
        m = match_features(b, a, cfg.ratio)
        if len(m) < 8:
            return np.zeros((0, 3), np.float32), np.zeros((0, DESC_BYTES), np.uint8), np.zeros(0, np.int64)
        ib, ia = m[:, 0], m[:, 1]
        a_T, b_T = invert_T(a.world_T_cam), invert_T(b.world_T_cam)
        X = cv2.triangulatePoints(a.K_33 @ a_T[:3], b.K_33 @ b_T[:3],
                                  a.pts_n2[ia].T.astype(np.float64), b.pts_n2[ib].T.astype(np.float64))
        with np.errstate(divide="ignore", invalid="ignore"):
            X = (X[:3] / X[3]).T
        ok = np.isfinite(X).all(1)
        X = np.where(ok[:, None], X, 0.0)
        for f, T, idx in ((a, a_T, ia), (b, b_T, ib)):
            uv, z = project(f.K_33, T, X)
            ok &= (z > cfg.min_depth_m) & (z < cfg.max_depth_m)
            ok &= np.linalg.norm(uv - f.pts_n2[idx], axis=1) < cfg.max_triangulation_px
        ra = X - a.world_T_cam[:3, 3]
        rb = X - b.world_T_cam[:3, 3]
        cos = (ra * rb).sum(1) / np.maximum(np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1), 1e-12)
        ok &= cos < np.cos(np.radians(cfg.min_parallax_deg))
        return X[ok].astype(np.float32), b.desc_n32[ib[ok]], ib[ok]


# ---------------------------------------------------------------- alignment
def _se3_exp(xi6: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(xi6[:3], np.float64).reshape(3, 1))[0]
    T[:3, 3] = xi6[3:]
    return T


@dataclass
class _FrameMatches:
    session_T_cam: np.ndarray
    K_33: np.ndarray
    uv_n2: np.ndarray          # pixels of the matched features
    X_n3: np.ndarray           # their landmarks (map frame)
    candidate: Optional[np.ndarray] = None    # map_T_session from this keyframe's own PnP
    size_wh: tuple = (640, 480)                # feature image size
    sample_uv: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))   # FrameFeatures.sample_*
    sample_z: np.ndarray = field(default_factory=lambda: np.zeros(0))


class VisualAligner(AlignerProgress):
    """Aligns a session to stored `Landmarks`, keyframe by keyframe (same interface as
    `relocalise.RevisitAligner`: `add_keyframe`, `accepted`, `gave_up`, `attempts`, `time_s`).
    Needs each keyframe's `FrameFeatures` (from the session's `LandmarkBuilder`)."""

    by = "visual"          # what `FirstAccepted.accepted_by` reports when this one accepts

    def __init__(self, landmarks: Landmarks, config: VisualConfig = VisualConfig(), stored_map=None):
        """`stored_map`: the location's `TsdfMap` (same world frame as `landmarks`); a
        transform the landmarks agree on is then also checked against its surfaces (see
        VisualConfig; 6-10 ray casts, 0.3-0.45 s on the 7-Scenes revisit: the pipeline calls
        `observe` in its landmark worker, after the keyframe's depth). None: landmarks alone
        decide."""
        self.lm = landmarks
        self.config = config
        self.stored_map = stored_map
        self.frames: list[_FrameMatches] = []
        self.attempts: list[Alignment] = []
        self.accepted: Optional[Alignment] = None
        self.keyframes_seen = 0
        self.gave_up = False
        self._cancelled = False

    def add_keyframe(self, depth_hw, K_33, session_T_cam) -> None:
        """A predicted keyframe's depth: not used (see `observe`)."""
        return None

    def cancel(self) -> None:
        """No alignment is needed any more (another aligner accepted): a verdict still to
        come is recorded but changes nothing, and no new attempt is made."""
        self._cancelled = True
        self.gave_up = self.accepted is None

    def surface_check(self, map_T_session: np.ndarray, frames=None) -> tuple[int, float, float, float]:
        """(samples, agree, behind, ratio) of the recent keyframes' (or `frames`') own
        landmark depths z against the stored map's depth d rendered at map_T_session: samples
        = landmarks where the map has a surface; agree / behind = fractions of those
        (diagnostics, see VisualConfig); ratio = median z / d, the test (a map fused from
        predicted depth can be off in scale, not in shape)."""
        cfg = self.config
        n = agree = behind = 0
        log_ratio = []
        for fm in self.frames if frames is None else frames:
            if not len(fm.sample_z):
                continue
            K = scale_K(fm.K_33, fm.size_wh, cfg.verify_size_wh)
            # the depth alone (the render's confidence, 6-12 % of its time, is not used here)
            r = self.stored_map.ray_cast_depth(K, map_T_session @ fm.session_T_cam, cfg.verify_size_wh)
            r = np.where(np.isfinite(r) & (r > 0), r, np.float32(0))
            s = np.array(cfg.verify_size_wh, np.float64) / fm.size_wh
            uv = np.floor((fm.sample_uv + 0.5) * s).astype(int)
            inside = (uv[:, 0] >= 0) & (uv[:, 0] < r.shape[1]) & (uv[:, 1] >= 0) & (uv[:, 1] < r.shape[0])
            d = np.zeros(len(uv), np.float32)
            d[inside] = r[uv[inside, 1], uv[inside, 0]]
            z = fm.sample_z
            has = d > 0
            n += int(has.sum())
            agree += int(np.count_nonzero(has & (np.abs(z - d) < cfg.verify_tolerance_m + cfg.verify_tolerance_rel * z)))
            behind += int(np.count_nonzero(has & (z > d + cfg.verify_behind_m + cfg.verify_behind_rel * z)))
            log_ratio.append(np.log(z[has] / d[has]))
        lr = np.concatenate(log_ratio) if log_ratio else np.zeros(0)
        ratio = float(np.exp(np.median(lr))) if len(lr) else 0.0
        return n, agree / max(n, 1), behind / max(n, 1), ratio

    def observe(self, features: FrameFeatures) -> Optional[Alignment]:
        """One keyframe's features (every keyframe, predicted or not). Returns this keyframe's
        attempt (None once done)."""
        if self.done:
            return None
        cfg = self.config
        t0 = time.perf_counter()
        self.keyframes_seen += 1
        m = match(features.desc_n32, self.lm.desc_n32, cfg.ratio)
        fm = _FrameMatches(features.world_T_cam, features.K_33, features.pts_n2[m[:, 0]].astype(np.float64),
                           self.lm.points_n3[m[:, 1]].astype(np.float64), size_wh=features.size_wh,
                           sample_uv=features.sample_uv_n2, sample_z=features.sample_z_n)
        fm.candidate = self._frame_candidate(fm)
        self.frames = (self.frames + [fm])[-cfg.max_frames:]
        a = self._attempt(fm)
        a.time_s = time.perf_counter() - t0
        a.keyframes = self.keyframes_seen
        self.attempts.append(a)
        self._conclude(a)
        return a

    def _conclude(self, a: Alignment) -> None:
        cfg = self.config
        if self._cancelled:         # also when another thread cancelled it during this attempt
            a.accepted = False
            a.reason = "stopped: no alignment needed any more (it would have been: " + a.reason + ")"
            return
        if a.accepted:
            a.confirmed = True
            self.accepted = a
        if (self.accepted is None and cfg.give_up_after_keyframes is not None
                and self.keyframes_seen >= cfg.give_up_after_keyframes):
            self.gave_up = True

    def _frame_candidate(self, fm: _FrameMatches) -> Optional[np.ndarray]:
        """map_T_session from one keyframe's PnP RANSAC, or None."""
        cfg = self.config
        if len(fm.X_n3) < max(6, cfg.min_frame_inliers):
            return None
        try:
            ok, rvec, tvec, inl = cv2.solvePnPRansac(fm.X_n3, fm.uv_n2, fm.K_33, None,
                                                     iterationsCount=cfg.pnp_iterations,
                                                     reprojectionError=cfg.pnp_reproj_px,
                                                     confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
        except cv2.error:
            return None
        if not ok or inl is None or len(inl) < cfg.min_frame_inliers:
            return None
        cam_T_map = np.eye(4)
        cam_T_map[:3, :3] = cv2.Rodrigues(rvec)[0]
        cam_T_map[:3, 3] = tvec.ravel()
        return invert_T(cam_T_map) @ invert_T(fm.session_T_cam)

    def _residuals(self, session_T_map: np.ndarray, frames) -> list[np.ndarray]:
        """Per frame: reprojection error (px) of each match; inf behind the camera."""
        out = []
        for fm in frames:
            cam_T_map = invert_T(fm.session_T_cam) @ session_T_map
            p, z = project(fm.K_33, cam_T_map, fm.X_n3)
            e = np.linalg.norm(p - fm.uv_n2, axis=1)
            out.append(np.where(z > 0.05, e, np.inf))
        return out

    def _refine(self, session_T_map: np.ndarray, masks: list) -> np.ndarray:
        """Gauss-Newton on the joint reprojection error of the masked matches (left-multiplied
        update in the session frame)."""
        T = session_T_map
        frames = self.frames

        def stacked(Tc):
            rs = []
            for fm, mk in zip(frames, masks):
                if not mk.any():
                    continue
                cam_T_map = invert_T(fm.session_T_cam) @ Tc
                p, _ = project(fm.K_33, cam_T_map, fm.X_n3[mk])
                rs.append((p - fm.uv_n2[mk]).ravel())
            return np.concatenate(rs) if rs else np.zeros(0)

        for _ in range(10):
            r0 = stacked(T)
            if r0.size < 12:
                break
            J = np.empty((r0.size, 6))
            for i in range(6):
                d = np.zeros(6)
                d[i] = 1e-6
                J[:, i] = (stacked(_se3_exp(d) @ T) - r0) / 1e-6
            step, *_ = np.linalg.lstsq(J, -r0, rcond=None)
            T = _se3_exp(step) @ T
            if np.linalg.norm(step) < 1e-8:
                break
        return T

    def _attempt(self, newest: _FrameMatches) -> Alignment:
        """The attempt from the landmarks, judged (with the stored map's check where they agree)."""
        cfg = self.config
        cands = [fm.candidate for fm in self.frames if fm.candidate is not None]
        if not cands:
            return Alignment(False, f"no keyframe has {cfg.min_frame_inliers} PnP inliers among its "
                                    f"{len(newest.X_n3)} landmark matches yet", kind="visual")
        best, best_n = None, -1
        for c in cands:
            res = self._residuals(invert_T(c), self.frames)
            n = sum(int(np.count_nonzero(e < cfg.pnp_reproj_px)) for e in res)
            if n > best_n:
                best, best_n = c, n
        session_T_map = invert_T(best)
        for _ in range(2):
            masks = [e < cfg.pnp_reproj_px for e in self._residuals(session_T_map, self.frames)]
            session_T_map = self._refine(session_T_map, masks)
        res = self._residuals(session_T_map, self.frames)
        masks = [e < cfg.pnp_reproj_px for e in res]
        per_frame = [int(m.sum()) for m in masks]
        n_in = int(sum(per_frame))
        n_all = int(sum(len(e) for e in res))
        rmse = float(np.sqrt(np.mean(np.concatenate([e[m] for e, m in zip(res, masks)]) ** 2))) if n_in else float("inf")
        agreeing = sum(1 for n in per_frame if n >= cfg.min_frame_inliers)
        inl_X = np.concatenate([fm.X_n3[m] for fm, m in zip(self.frames, masks)]) if n_in else np.zeros((0, 3))
        # spread of the supporting landmarks off their best-fit plane (metres): a repeated
        # texture supports a wrong transform from one surface only
        thickness = float(np.sqrt(max(np.linalg.eigvalsh(np.cov(inl_X.T))[0], 0.0))) if n_in >= 4 else 0.0
        a = Alignment(False, "", map_T_session=invert_T(session_T_map), fitness=n_in / max(n_all, 1),
                      kind="visual", inliers=n_in, reproj_rmse_px=rmse, agreeing_frames=agreeing,
                      inlier_thickness_m=thickness)
        why = []
        if n_in < cfg.min_inliers:
            why.append(f"{n_in} joint inliers < {cfg.min_inliers}")
        if agreeing < cfg.min_frames:
            why.append(f"{agreeing} keyframes with {cfg.min_frame_inliers}+ inliers < {cfg.min_frames}")
        if rmse > cfg.max_rmse_px:
            why.append(f"reprojection RMSE {rmse:.2f} px > {cfg.max_rmse_px}")
        if n_in and thickness < cfg.min_inlier_thickness_m:
            why.append(f"the supporting landmarks lie on one surface ({thickness * 100:.1f} cm off their plane "
                       f"< {cfg.min_inlier_thickness_m * 100:.0f} cm: a repeated texture can do that)")
        self._judge(a, why, self.surface_check(a.map_T_session) if not why and self.stored_map is not None else None)
        return a

    def _judge(self, a: Alignment, why: list, surface) -> None:
        """The verdict and its reason, from the landmarks' refusals `why` and the stored
        map's check `surface` (samples, agree, behind, ratio; None: not run)."""
        cfg = self.config
        if surface is not None:
            n_s, agree, behind, ratio = surface
            a.visible_agree, a.see_through, a.surface_samples, a.surface_ratio = agree, behind, n_s, ratio
            if n_s < cfg.verify_min_samples:
                why.append(f"only {n_s} of the session's landmarks fall on the map's surfaces "
                           f"(need {cfg.verify_min_samples} to check the map's shape)")
            elif not cfg.verify_ratio_range[0] <= ratio <= cfg.verify_ratio_range[1]:
                why.append(f"landmarks agree but the map's shape does not: the session's landmarks are at "
                           f"{ratio:.2f} x the map's depth (need {cfg.verify_ratio_range[0]}-"
                           f"{cfg.verify_ratio_range[1]}; {n_s} landmarks)")
        a.accepted = not why
        checked = (f"; landmarks at {a.surface_ratio:.2f} x the map's depth ({a.surface_samples} landmarks)"
                   if self.stored_map is not None else "")
        a.reason = (f"accepted: {a.inliers} inliers from {a.agreeing_frames} keyframes, RMSE {a.reproj_rmse_px:.2f} "
                    f"px{checked}" if not why else "; ".join(why))


class FirstAccepted:
    """Several aligners on the same keyframes (e.g. visual and geometric); the first to accept
    wins, and the session gives up when all of them have."""

    def __init__(self, *aligners):
        self.aligners = [a for a in aligners if a is not None]
        if not self.aligners:
            raise ValueError("FirstAccepted needs at least one aligner")
        self.accepted: Optional[Alignment] = None
        self.accepted_by: Optional[str] = None     # "visual" or "geometry"
        # `observe` may be called from another thread than `add_keyframe` (the pipeline's
        # landmark worker): the first acceptance and the cancelling of the others are atomic
        self._lock = threading.Lock()

    @property
    def gave_up(self) -> bool:
        return self.accepted is None and all(a.gave_up for a in self.aligners)

    @property
    def done(self) -> bool:
        return self.accepted is not None or self.gave_up

    @property
    def attempts(self) -> list:
        return [x for a in self.aligners for x in a.attempts]

    @property
    def time_s(self) -> float:
        return float(sum(a.time_s for a in self.aligners))

    @property
    def keyframes_seen(self) -> int:
        return max(a.keyframes_seen for a in self.aligners)

    @property
    def in_flight(self) -> bool:
        """An aligner's work runs in the background (`finish` waits for it)."""
        return any(getattr(a, "in_flight", False) for a in self.aligners)

    def _each(self, call):
        last = None
        for a in self.aligners:
            if self.accepted is not None:
                break
            if a.done:
                continue
            r = call(a)
            last = r if r is not None else last
            self._check(a)
        return last

    def _check(self, a) -> None:
        with self._lock:
            if self.accepted is None and a.accepted is not None:
                self.accepted_by = getattr(a, "by", "geometry")
                self.accepted = a.accepted          # last: a reader that sees it sees accepted_by
                for other in self.aligners:         # what the others still compute is not needed
                    if other is not a and hasattr(other, "cancel"):
                        other.cancel()

    def cancel(self) -> None:
        """No alignment is needed any more (e.g. a marker aligned the session)."""
        for a in self.aligners:
            if hasattr(a, "cancel"):
                a.cancel()

    def finish(self) -> None:
        """End of the session: each aligner's work in flight is waited for (and may accept)."""
        for a in self.aligners:
            if hasattr(a, "finish"):
                a.finish()
                self._check(a)

    def add_keyframe(self, depth_hw, K_33, session_T_cam):
        """A predicted keyframe's depth, for the aligners that use it."""
        return self._each(lambda a: a.add_keyframe(depth_hw, K_33, session_T_cam))

    def observe(self, features: FrameFeatures):
        """A keyframe's image features, for the aligners that use them."""
        return self._each(lambda a: a.observe(features) if hasattr(a, "observe") else None)


__all__ = ["VisualConfig", "FrameFeatures", "same_features", "match_features", "Landmarks", "LandmarkBuilder",
           "LandmarkError", "VisualAligner", "FirstAccepted", "extract_features", "project", "LANDMARKS_FILE",
           "alignment_error"]
