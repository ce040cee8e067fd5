"""Optional marker anchor (issue 6): an ArUco marker of known size fixed at a site gives a
capture session its alignment to the location's map without any geometry.

On a visit that builds or extends a map, `MarkerAnchor` collects `world_T_marker` from every
frame that sees the marker (OpenCV's ArUco detector; pose from the four corners with
`solvePnP(SOLVEPNP_IPPE_SQUARE)`) and the location records the consensus in its map header
(`MARKER_META_KEY`). On a revisit the same marker seen from the new session gives
`map_T_session = map_T_marker @ session_T_marker⁻¹`.

A marker pose counts only when enough observations agree (`min_observations` within
`max_spread_m` / `max_spread_deg` of their consensus): a single view of a small marker has an
ambiguous tilt (the well-known planar pose flip), and a misdetection is one outlier among many.
Marker frame: x right, y up, z out of the printed face, origin at its centre (metres).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Optional

import cv2
import numpy as np

from .geometry import invert_T, rotation_angle_deg

MARKER_META_KEY = "markers"   # map header "extra" key: {str(id): record}


@dataclass(frozen=True)
class MarkerConfig:
    size_m: float = 0.16                 # printed side of the black square, metres
    dictionary: str = "DICT_4X4_50"      # cv2.aruco predefined dictionary name
    marker_id: Optional[int] = None      # only this id (None: any id of the dictionary)
    min_side_px: float = 18.0            # smaller detections give poor poses: ignored
    max_reproj_px: float = 1.5           # corner reprojection error of an accepted pose
    min_observations: int = 3            # agreeing views needed before a pose counts
    max_spread_m: float = 0.02           # an observation agrees within this of the consensus
    max_spread_deg: float = 2.0          # ... and this rotation
    max_observations: int = 40           # per id; more add nothing

    def to_dict(self) -> dict:
        return asdict(self)


def _mean_rotation(Rs: list) -> np.ndarray:
    """Chordal L2 mean of rotations (SVD projection of their sum)."""
    U, _, Vt = np.linalg.svd(np.sum(Rs, axis=0))
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    return R


class MarkerDetector:
    """ArUco detection and per-view pose (`cam_T_marker`, OpenCV camera axes, metres)."""

    def __init__(self, config: MarkerConfig = MarkerConfig()):
        if not hasattr(cv2.aruco, config.dictionary):
            raise ValueError(f"unknown ArUco dictionary {config.dictionary!r} (e.g. DICT_4X4_50)")
        if not config.size_m > 0:
            raise ValueError(f"marker size must be > 0 m, got {config.size_m}")
        self.config = config
        self.dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, config.dictionary))
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self.detector = cv2.aruco.ArucoDetector(self.dictionary, params)
        s = config.size_m / 2
        # corner order of the detector: top-left, top-right, bottom-right, bottom-left
        self.object_pts = np.array([[-s, s, 0], [s, s, 0], [s, -s, 0], [-s, -s, 0]], np.float64)

    def detect(self, rgb_hw3: np.ndarray, K_33: np.ndarray) -> list[tuple[int, np.ndarray, float]]:
        """[(id, cam_T_marker 4x4, reprojection error px)] of the usable markers in a frame."""
        gray = cv2.cvtColor(np.asarray(rgb_hw3, np.uint8), cv2.COLOR_RGB2GRAY)
        corners, ids, _ = self.detector.detectMarkers(gray)
        out = []
        if ids is None:
            return out
        K = np.asarray(K_33, np.float64)
        for c, mid in zip(corners, ids.reshape(-1)):
            if self.config.marker_id is not None and int(mid) != self.config.marker_id:
                continue
            img = c.reshape(4, 2).astype(np.float64)
            side = float(np.mean(np.linalg.norm(img - np.roll(img, 1, axis=0), axis=1)))
            if side < self.config.min_side_px:
                continue
            ok, rvec, tvec = cv2.solvePnP(self.object_pts, img, K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
            if not ok:
                continue
            proj, _ = cv2.projectPoints(self.object_pts, rvec, tvec, K, None)
            err = float(np.sqrt(np.mean(np.sum((proj.reshape(4, 2) - img) ** 2, axis=1))))
            if err > self.config.max_reproj_px:
                continue
            T = np.eye(4)
            T[:3, :3] = cv2.Rodrigues(rvec)[0]
            T[:3, 3] = tvec.reshape(3)
            out.append((int(mid), T, err))
        return out


class MarkerAnchor:
    """Collects `world_T_marker` observations of one capture session (its world frame)."""

    def __init__(self, config: MarkerConfig = MarkerConfig()):
        self.config = config
        self.detector = MarkerDetector(config)
        self.observations: dict[int, list[np.ndarray]] = {}
        self.frames_seen = 0

    def observe(self, rgb_hw3: np.ndarray, K_33: np.ndarray, world_T_cam: np.ndarray) -> int:
        """Detect in one frame with a valid pose; returns how many markers it added."""
        self.frames_seen += 1
        n = 0
        for mid, cam_T_marker, _ in self.detector.detect(rgb_hw3, K_33):
            obs = self.observations.setdefault(mid, [])
            if len(obs) < self.config.max_observations:
                obs.append(np.asarray(world_T_cam, np.float64) @ cam_T_marker)
                n += 1
        return n

    @property
    def wants_more(self) -> bool:
        want = self.config.max_observations
        return not self.observations or any(len(v) < want for v in self.observations.values())

    def estimate(self, marker_id: int) -> Optional[dict]:
        """Consensus `world_T_marker` of one id, or None while fewer than `min_observations`
        agree. {"world_T_marker", "observations" (agreeing), "seen", "spread_m", "spread_deg"}."""
        obs = self.observations.get(marker_id, [])
        cfg = self.config
        if len(obs) < cfg.min_observations:
            return None
        t = np.median([T[:3, 3] for T in obs], axis=0)
        R = _mean_rotation([T[:3, :3] for T in obs])
        for _ in range(2):   # re-centre on the observations that agree with the consensus
            dist = [np.linalg.norm(T[:3, 3] - t) for T in obs]
            ang = [rotation_angle_deg(R.T @ T[:3, :3]) for T in obs]
            good = [T for T, d, a in zip(obs, dist, ang) if d <= cfg.max_spread_m and a <= cfg.max_spread_deg]
            if len(good) < cfg.min_observations:
                return None
            t = np.mean([T[:3, 3] for T in good], axis=0)
            R = _mean_rotation([T[:3, :3] for T in good])
        W = np.eye(4)
        W[:3, :3], W[:3, 3] = R, t
        return {"world_T_marker": W, "observations": len(good), "seen": len(obs),
                "spread_m": float(max(np.linalg.norm(T[:3, 3] - t) for T in good)),
                "spread_deg": float(max(rotation_angle_deg(R.T @ T[:3, :3]) for T in good))}

    def records(self, map_T_session: Optional[np.ndarray] = None) -> dict:
        """{str(id): record} of every marker with a consensus pose, in the map frame
        (`map_T_session` @ this session's estimate; None: the session's frame is the map's),
        for the map header."""
        if map_T_session is None:
            map_T_session = np.eye(4)
        out = {}
        for mid in sorted(self.observations):
            e = self.estimate(mid)
            if e is not None:
                out[str(mid)] = {"map_T_marker": (np.asarray(map_T_session) @ e["world_T_marker"]).tolist(),
                                 "size_m": self.config.size_m, "dictionary": self.config.dictionary,
                                 "observations": e["observations"], "spread_m": round(e["spread_m"], 4),
                                 "spread_deg": round(e["spread_deg"], 3)}
        return out

    def alignment_to(self, stored: dict) -> Optional[dict]:
        """`map_T_session` from a marker both the stored location (`records()` as read from its
        header) and this session have a consensus pose for, or None. Stored records of another
        size or dictionary are not used (a different marker)."""
        for key, rec in sorted((stored or {}).items()):
            if float(rec.get("size_m", -1)) != self.config.size_m or rec.get("dictionary") != self.config.dictionary:
                continue
            e = self.estimate(int(key))
            if e is None:
                continue
            map_T_session = np.asarray(rec["map_T_marker"], np.float64) @ invert_T(e["world_T_marker"])
            return {"map_T_session": map_T_session, "marker_id": int(key), "observations": e["observations"],
                    "spread_m": e["spread_m"], "spread_deg": e["spread_deg"]}
        return None
