"""Sparse TSDF map on Open3D's VoxelBlockGrid (CPU) with DoubleTake's confidence-weighted fusion,
and the hint renderer (depth + confidence from the map at a pose).

World frame: the map's world, metres; poses are `world_T_cam` with OpenCV camera axes.

Why a hand-written integrate: Open3D's built-in `integrate` adds weight 1 per observation with no
cap and ignores extra channels, while DoubleTake needs per-observation confidence
c = clamp(1 - (d - 0.5)/(d_max - 0.5), 0.25, 1)² (times an optional per-pixel confidence), a
weight that grows by 0.025·c capped at 1, and the c-weighted running mean of the TSDF. The
update below runs on whole voxel blocks with numpy (about 5 ms at 256x192 on 2 cores); Open3D
still does the block allocation, hashing, ray casting and marching cubes.

Half-voxel offset: Open3D's ray cast and marching cubes place a voxel's value at its corner
(key·res + local)·voxel. The integrate here samples each voxel at exactly that point, so the
rendered surface agrees with the fused depth (see `tests/test_tsdf_map.py` for the measured bias
with and without the correction, `sample_offset_vox`).
"""
from __future__ import annotations

import functools
import threading
from dataclasses import asdict, dataclass
from typing import Optional

import cv2
import numpy as np
import open3d as o3d
import open3d.core as o3c

from .alloc import release_memory
from .geometry import invert_T

_CPU = o3c.Device("CPU:0")
BLOCK_NEAR_M = 0.05  # blocks closer to the camera plane than this are not ray cast
RANGE_MAP_DOWN = 8   # Open3D ray-cast range map: 1 pixel per 8x8 image pixels
LOOKUP_MAX_CELLS = 1 << 22  # dense block lookup table up to 16 MB (e.g. 65 x 65 x 4 m of 16 cm blocks)
FUSE_CHUNK_BLOCKS = 128  # blocks per pass of the per-voxel fusion update (cache-sized temporaries)


@dataclass(frozen=True)
class TsdfConfig:
    """Fusion parameters (DESIGN.md §3). Distances in metres."""

    voxel_size_m: float = 0.02
    block_resolution: int = 8
    trunc_voxels: float = 3.0
    depth_max_m: float = 3.5        # observations beyond are not fused
    depth_min_m: float = 0.1
    weight_step: float = 0.025      # weight added per observation at confidence 1
    weight_cap: float = 1.0
    conf_near_m: float = 0.5        # depth at which the depth confidence starts to fall
    conf_floor: float = 0.25        # depth confidence floor (before squaring)
    sample_offset_vox: float = 0.5  # where in a voxel its TSDF is sampled (voxels of a block)

    def __post_init__(self) -> None:
        for name in ("voxel_size_m", "trunc_voxels", "depth_max_m", "weight_step", "weight_cap"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"TsdfConfig.{name} must be a positive number, got {v}")
        if self.block_resolution not in (4, 8, 16):
            raise ValueError(f"TsdfConfig.block_resolution must be 4, 8 or 16, got {self.block_resolution}")
        if not 0 <= self.depth_min_m < self.conf_near_m < self.depth_max_m:
            raise ValueError("TsdfConfig needs 0 <= depth_min_m < conf_near_m < depth_max_m, got "
                             f"{self.depth_min_m}, {self.conf_near_m}, {self.depth_max_m}")

    @property
    def trunc_m(self) -> float:
        return self.trunc_voxels * self.voxel_size_m

    def depth_confidence(self, depth_m: np.ndarray) -> np.ndarray:
        """Per-observation confidence of a depth (DESIGN.md §3), float32 in [floor², 1]."""
        c = 1.0 - (depth_m - np.float32(self.conf_near_m)) * np.float32(1.0 / (self.depth_max_m - self.conf_near_m))
        c = np.clip(c, np.float32(self.conf_floor), np.float32(1.0))
        return c * c

    def to_dict(self) -> dict:
        return asdict(self)


def _rotate(pts_n3: np.ndarray, R_33: np.ndarray) -> np.ndarray:
    """pts @ R.T written out per column: numpy's matmul of tall N x 3 float32 arrays hit a slow
    BLAS path here (56 ms instead of 1 ms for 270k points)."""
    return (pts_n3[:, 0:1] * R_33[:, 0] + pts_n3[:, 1:2] * R_33[:, 1] + pts_n3[:, 2:3] * R_33[:, 2]).astype(np.float32)


def _locked(method):
    """Run the method under the map's lock. Why: a revisit's geometric relocalisation renders
    the stored map in a background thread (`relocalise.RevisitAligner(background=True)`) while
    the pipeline may fuse into it or render it; Open3D's ray cast keeps a per-grid buffer and
    the block caches here are reset by `integrate`."""
    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        with self._lock:
            return method(self, *args, **kwargs)
    return wrapper


class TsdfMap:
    """A growing sparse TSDF (voxel blocks allocated where depth is seen). Safe to share
    between threads: fusing, rendering, meshing and sampling hold the map's lock."""

    def __init__(self, config: TsdfConfig = TsdfConfig(), block_count: int = 4096):
        self.config = config
        res = config.block_resolution
        self.vbg = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32),
            attr_channels=((1), (1)), voxel_size=config.voxel_size_m, block_resolution=res,
            block_count=block_count, device=_CPU)
        i = np.arange(res ** 3)
        # Open3D's voxel order inside a block: x fastest, then y, then z.
        local = np.stack([i % res, (i // res) % res, i // (res * res)], axis=1).astype(np.float32)
        self._local_m = (local + np.float32(config.sample_offset_vox)) * np.float32(config.voxel_size_m)
        self.frames_integrated = 0
        self.fuse_chunk_blocks = FUSE_CHUNK_BLOCKS   # `bench map` sets it huge for a one-pass baseline
        self._fragment_capacity = 0  # what Open3D's ray-cast fragment buffer is known to hold
        self._keys_cache: Optional[tuple[np.ndarray, np.ndarray]] = None  # reset when blocks are added
        self._lookup_cache: Optional[tuple] = None                            # likewise
        self._rays_cache: dict = {}   # (K, size) -> camera-frame pixel rays with z = 1
        self._lock = threading.RLock()

    # ------------------------------------------------------------------ state
    @property
    def num_blocks(self) -> int:
        return int(self.vbg.hashmap().size())

    def _views(self) -> tuple[np.ndarray, np.ndarray]:
        """numpy views (capacity x res³) on the tsdf and weight buffers (shared memory)."""
        n = self.config.block_resolution ** 3
        tsdf = self.vbg.attribute("tsdf").numpy().reshape(-1, n)
        weight = self.vbg.attribute("weight").numpy().reshape(-1, n)
        return tsdf, weight

    def block_keys_and_indices(self) -> tuple[np.ndarray, np.ndarray]:
        """Active block keys (N,3 int32, block units) and their buffer indices (N, int64).
        Cached until a block is added (every render needs them for culling)."""
        if self._keys_cache is None:
            hm = self.vbg.hashmap()
            buf = hm.active_buf_indices().numpy().astype(np.int64)
            keys = hm.key_tensor().numpy()[buf].astype(np.int32)
            self._keys_cache = (keys, buf)
        return self._keys_cache

    def _block_lookup(self) -> Optional[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """(origin 3 int32, dims 3 int32, table) with table[((kx-ox)·dy + ky-oy)·dz + kz-oz] the
        buffer index of block k (int32, -1 = none) over the allocated blocks' bounding box; None
        when that box exceeds `LOOKUP_MAX_CELLS`. Why: a per-pixel weight lookup through this
        table is plain numpy indexing, ~2 ms cheaper per 256x192 render than Open3D's hash map
        `find` (which also needs the keys copied into a tensor). Cached until a block is added."""
        if self._lookup_cache is None:
            keys, buf = self.block_keys_and_indices()
            if len(keys) == 0:
                return None
            origin = keys.min(0)
            dims = keys.max(0) - origin + 1
            cells = int(np.prod(dims.astype(np.int64)))
            self._lookup_cache = ()                      # too large: callers use the hash map
            if cells <= LOOKUP_MAX_CELLS:
                table = np.full(cells, -1, np.int32)
                k = keys - origin
                table[(k[:, 0] * dims[1] + k[:, 1]) * dims[2] + k[:, 2]] = buf
                self._lookup_cache = (origin, dims, table)
        return self._lookup_cache or None

    @_locked
    def to_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(keys N,3 int32, tsdf N,res³ float32, weight N,res³ float32), sorted by key."""
        keys, buf = self.block_keys_and_indices()
        order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
        keys, buf = keys[order], buf[order]
        tsdf, weight = self._views()
        return keys, tsdf[buf].copy(), weight[buf].copy()

    @classmethod
    def from_arrays(cls, config: TsdfConfig, keys: np.ndarray, tsdf: np.ndarray,
                    weight: np.ndarray) -> "TsdfMap":
        n = config.block_resolution ** 3
        if keys.ndim != 2 or keys.shape[1] != 3 or tsdf.shape != (len(keys), n) or weight.shape != (len(keys), n):
            raise ValueError(f"map arrays do not fit together: keys {keys.shape}, tsdf {tsdf.shape}, "
                             f"weight {weight.shape} (block resolution {config.block_resolution})")
        m = cls(config, block_count=max(1024, int(len(keys) * 1.3)))
        if len(keys):
            buf = m._activate(keys.astype(np.int32))
            t, w = m._views()
            t[buf] = tsdf
            w[buf] = weight
        return m

    def _activate(self, keys_n3: np.ndarray) -> np.ndarray:
        """Buffer indices of the blocks `keys_n3`, allocating missing ones. Open3D leaves a new
        block's memory uninitialised (garbage or NaN, which can make its ray cast spin forever),
        so new blocks are zeroed here: weight 0 = never observed."""
        hm = self.vbg.hashmap()
        keys32 = np.ascontiguousarray(keys_n3, dtype=np.int32)
        kt = o3c.Tensor(keys32)
        # only the missing keys are activated: Open3D grows the hash map when size + the number
        # of keys asked for exceeds its capacity, found or not (a revisit's carving asks for
        # 1-2k stored blocks; the rehash took 143 of a 220 ms fusion, 7-Scenes keyframe 183)
        buf, found = hm.find(kt)
        missing = ~found.numpy().astype(bool)
        if not missing.any():
            return buf.numpy().astype(np.int64)
        capacity = hm.capacity()
        new_buf, new_mask = hm.activate(o3c.Tensor(keys32[missing]))
        if hm.capacity() != capacity:
            # the hash map doubled and freed its old buffers: hand them back to the system, or
            # with the CLI's allocator settings (edge_app/alloc.py) RSS keeps them (measured on
            # a growing map: +132 MB instead of +66 MB at the 16k -> 32k block step)
            release_memory()
        new_buf = new_buf.numpy().astype(np.int64)[new_mask.numpy().astype(bool)]
        if len(new_buf):
            self._keys_cache = self._lookup_cache = None
            tsdf, weight = self._views()
            tsdf[new_buf] = 0
            weight[new_buf] = 0
        buf, found = hm.find(kt)
        if not found.numpy().all():
            raise MemoryError("TSDF hash map could not allocate blocks")
        return buf.numpy().astype(np.int64)

    # ------------------------------------------------------------------ fusion
    @_locked
    def integrate(self, depth_hw: np.ndarray, K_33: np.ndarray, world_T_cam: np.ndarray,
                  confidence_hw: Optional[np.ndarray] = None, conflict_decay: float = 1.0) -> int:
        """Fuse one depth map (float32 metres, 0 = none; K for its size; camera-to-world pose).
        `confidence_hw` (0..1, same size) multiplies each observation's confidence.

        `conflict_decay` < 1 lets new observations overrule stale geometry (revisits of a
        scene that changed): where the observation and the stored TSDF disagree in sign by more
        than one truncation (a ray now passes through where a surface was, or a surface now
        stands in what was free space) the stored weight is first multiplied by it. With 1 (the
        default, the paper's rule) a voxel at the weight cap needs hundreds of frames to move.
        Returns the number of voxels updated."""
        cfg = self.config
        depth = np.ascontiguousarray(depth_hw, dtype=np.float32)
        if depth.ndim != 2:
            raise ValueError(f"depth must be HxW, got shape {depth.shape}")
        if not np.all(np.isfinite(world_T_cam)):
            raise ValueError("integrate: pose is not finite")
        h, w = depth.shape
        depth = np.where(np.isfinite(depth) & (depth >= cfg.depth_min_m) & (depth <= cfg.depth_max_m),
                         depth, np.float32(0))
        conf = None
        if confidence_hw is not None:
            conf = np.asarray(confidence_hw, dtype=np.float32)
            if conf.shape != depth.shape:
                raise ValueError(f"confidence {conf.shape} does not match depth {depth.shape}")
            conf = np.clip(np.nan_to_num(conf), 0, 1)
        if not depth.any():
            self.frames_integrated += 1
            return 0
        cam_T_world = invert_T(np.asarray(world_T_cam, dtype=np.float64))
        blocks = self.vbg.compute_unique_block_coordinates(
            o3d.t.geometry.Image(o3c.Tensor(depth)), o3c.Tensor(np.asarray(K_33, dtype=np.float64)),
            o3c.Tensor(cam_T_world), 1.0, cfg.depth_max_m, cfg.trunc_voxels)
        block_keys = blocks.numpy()
        if conflict_decay < 1.0 and self.num_blocks:
            # carving needs the stored blocks that lie wholly in front of the observed surface
            # (Open3D only lists blocks near it): the rays now pass through them
            block_keys = np.unique(np.concatenate([block_keys, self._blocks_in_front(depth, K_33, cam_T_world)]),
                                   axis=0)
        if block_keys.shape[0] == 0:
            self.frames_integrated += 1
            return 0
        keys = block_keys.astype(np.float32)
        buf = self._activate(block_keys)
        # camera-frame coordinates of the touched blocks' origins and of the voxels within a block
        R = cam_T_world[:3, :3].astype(np.float32)
        base = _rotate(keys * np.float32(cfg.block_resolution * cfg.voxel_size_m), R) \
            + cam_T_world[:3, 3].astype(np.float32)
        off = _rotate(self._local_m, R)
        # in chunks of blocks, so that the per-voxel temporaries stay in the CPU's cache: one
        # pass over all blocks made ~20 arrays of blocks x res³ (3.8 MB each for the 1,900
        # blocks a carving revisit keyframe touches)
        updated = 0
        step = max(1, int(self.fuse_chunk_blocks))
        views = self._views()
        for s in range(0, len(buf), step):
            updated += self._fuse_blocks(views, buf[s:s + step], base[s:s + step], off,
                                         depth, K_33, conf, conflict_decay)
        self.frames_integrated += 1
        return updated

    def _fuse_blocks(self, views: tuple[np.ndarray, np.ndarray], buf: np.ndarray, base_b3: np.ndarray,
                     off_v3: np.ndarray, depth_hw: np.ndarray, K_33: np.ndarray, conf_hw: Optional[np.ndarray],
                     conflict_decay: float) -> int:
        """The per-voxel update of `integrate` for the blocks at buffer indices `buf` of the
        (tsdf, weight) `views`, whose origins are `base_b3` in camera coordinates (metres).
        Returns the voxels updated."""
        cfg = self.config
        h, w = depth_hw.shape
        x = base_b3[:, 0:1] + off_v3[None, :, 0]
        y = base_b3[:, 1:2] + off_v3[None, :, 1]
        z = base_b3[:, 2:3] + off_v3[None, :, 2]
        zi = np.float32(1.0) / np.maximum(z, np.float32(1e-3))
        u = x * zi * np.float32(K_33[0, 0]) + np.float32(K_33[0, 2] + 0.5)
        v = y * zi * np.float32(K_33[1, 1]) + np.float32(K_33[1, 2] + 0.5)
        ok = (z > 1e-3) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        pix = np.where(ok, v.astype(np.int32) * w + u.astype(np.int32), 0)
        d = depth_hw.reshape(-1).take(pix)
        sdf = d - z
        trunc = np.float32(cfg.trunc_m)
        ok &= (d > 0) & (sdf >= -trunc)
        obs = np.minimum(np.float32(1.0), sdf / trunc)
        c = cfg.depth_confidence(d)
        if conf_hw is not None:
            c = c * conf_hw.reshape(-1).take(pix)
        w_obs = np.where(ok, np.float32(cfg.weight_step) * c, np.float32(0))
        tsdf, weight = views
        t_old = tsdf[buf]
        w_old = weight[buf]
        if conflict_decay < 1.0:
            conflict = ok & (w_old > 0) & (np.abs(obs - t_old) > 1.0) & ((obs > 0) != (t_old > 0))
            w_old = np.where(conflict, w_old * np.float32(conflict_decay), w_old)
        w_sum = w_old + w_obs
        upd = ok & (w_obs > 0)
        tsdf[buf] = np.where(upd, (t_old * w_old + obs * w_obs) / np.where(upd, w_sum, 1), t_old)
        weight[buf] = np.minimum(np.float32(cfg.weight_cap), w_sum)
        return int(np.count_nonzero(upd))

    def _blocks_in_front(self, depth_hw: np.ndarray, K_33: np.ndarray, cam_T_world: np.ndarray) -> np.ndarray:
        """Allocated blocks in view whose centre lies in front of the observed depth at the
        pixel it projects to (their voxels then get the usual per-voxel update)."""
        h, w = depth_hw.shape
        cand, _ = self._frustum_blocks(K_33, cam_T_world, (w, h), self.config.depth_max_m)
        if len(cand) == 0:
            return cand.reshape(0, 3)
        cfg = self.config
        bs = cfg.block_resolution * cfg.voxel_size_m
        c = (cand.astype(np.float64) + 0.5) * bs @ cam_T_world[:3, :3].T + cam_T_world[:3, 3]
        u = np.round(c[:, 0] / c[:, 2] * K_33[0, 0] + K_33[0, 2]).astype(np.int64)
        v = np.round(c[:, 1] / c[:, 2] * K_33[1, 1] + K_33[1, 2]).astype(np.int64)
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        d = np.zeros(len(cand))
        d[inside] = depth_hw[v[inside], u[inside]]
        front = inside & (d > 0) & (c[:, 2] < d)
        return cand[front]

    # ------------------------------------------------------------------ rendering
    @_locked
    def render(self, K_33: np.ndarray, world_T_cam: np.ndarray, size_wh: tuple[int, int] = (256, 192),
               min_confidence: float = 0.0, depth_max_m: float = 10.0, silhouette_band_px: int = 0,
               silhouette_rel: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
        """Depth hint (float32 metres, 0 where nothing) and confidence (the weight of the voxel
        at the rendered point, 0 where nothing) seen from `world_T_cam` with `K_33` for
        `size_wh`. Pixels with confidence below `min_confidence` get no hint (0, 0).

        `silhouette_band_px` > 0 also withholds the hint within that many pixels of a depth
        discontinuity (rendered depths in the (2b+1)² window spanning more than
        `silhouette_rel` x depth): there a sub-pixel pose error flips the hint between two
        surfaces, so it is often wrong by tens of percent (on 7-Scenes half of the render's
        error sat in 1 % of the pixels, at silhouettes). 0 keeps the paper's renderer."""
        w, h = size_wh
        depth = self.ray_cast_depth(K_33, world_T_cam, size_wh, depth_max_m)
        hit = (depth > 0) & np.isfinite(depth)
        depth = np.where(hit, depth, np.float32(0))
        # confidence: the weight of the voxel nearest to each back-projected pixel (a lookup per
        # pixel is 3 ms cheaper here than Open3D's trilinear index/ratio outputs); all pixels are
        # looked up, misses (at the camera centre) zeroed after: cheaper than selecting the hits
        pts_world = cv2.transform((self._rays(K_33, size_wh) * depth.reshape(-1, 1))[:, None, :],
                                  np.asarray(world_T_cam, np.float64)[:3]).reshape(-1, 3)
        conf = np.where(hit, self.sample_weight(pts_world).reshape(h, w), np.float32(0))
        drop = conf < min_confidence if min_confidence > 0 else np.zeros_like(hit)
        if silhouette_band_px > 0:
            k = np.ones((2 * silhouette_band_px + 1,) * 2, np.uint8)
            hi = cv2.dilate(depth, k)
            lo = cv2.erode(np.where(hit, depth, np.float32(1e4)), k)
            drop |= (hi - lo) > np.float32(silhouette_rel) * depth
        depth[drop] = 0
        conf[drop] = 0
        return depth, conf

    @_locked
    def ray_cast_depth(self, K_33: np.ndarray, world_T_cam: np.ndarray, size_wh: tuple[int, int],
                       depth_max_m: float = 10.0) -> np.ndarray:
        """Open3D's ray-cast depth over the culled blocks (float32 metres, (h, w), 0 or non-finite
        where nothing), without confidence: `render` before its own per-pixel work, timed by
        `bench map` as the baseline `render` is compared with."""
        w, h = size_wh
        if self.num_blocks == 0:
            return np.zeros((h, w), np.float32)
        cam_T_world = invert_T(np.asarray(world_T_cam, dtype=np.float64))
        blocks, fragments = self._frustum_blocks(K_33, cam_T_world, size_wh, depth_max_m)
        if len(blocks) == 0:
            return np.zeros((h, w), np.float32)

        def cast(keys_m3: np.ndarray, attrs: list[str]):
            return self.vbg.ray_cast(
                block_coords=o3c.Tensor(keys_m3), intrinsic=o3c.Tensor(np.asarray(K_33, dtype=np.float64)),
                extrinsic=o3c.Tensor(cam_T_world), width=w, height=h, render_attributes=attrs,
                depth_scale=1.0, depth_min=self.config.depth_min_m, depth_max=depth_max_m,
                weight_threshold=1e-6, trunc_voxel_multiplier=self.config.trunc_voxels,
                range_map_down_factor=RANGE_MAP_DOWN)

        # 1.25: our estimate runs a few % under Open3D's count (seen: 3033 needed, 3003 held)
        if fragments * 1.25 > self._fragment_capacity:
            # Open3D's ray cast keeps a buffer of range-map fragments and, when a call needs more
            # than it holds, grows it but returns that call's image empty or in part. Grow it
            # ahead of need with a throw-away cast over the blocks listed three times (at the
            # full size: a 1/8-size warm-up made the next cast stall).
            level = o3d.utility.get_verbosity_level()
            o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)  # its growth warning is expected
            try:
                cast(np.concatenate([blocks] * 3), ["depth"])
            finally:
                o3d.utility.set_verbosity_level(level)
            self._fragment_capacity = 3 * fragments
        return cast(blocks, ["depth"])["depth"].numpy().reshape(h, w)

    def _rays(self, K_33: np.ndarray, size_wh: tuple[int, int]) -> np.ndarray:
        """Camera-frame ray (x/z, y/z, 1) of every pixel centre, (h·w, 3) float32, cached per
        K and size (the pipeline renders with one K)."""
        key = (np.asarray(K_33, np.float64).tobytes(), tuple(size_wh))
        if key not in self._rays_cache:
            w, h = size_wh
            u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
            r = np.stack([(u - K_33[0, 2]) / K_33[0, 0], (v - K_33[1, 2]) / K_33[1, 1], np.ones_like(u)], -1)
            if len(self._rays_cache) > 8:
                self._rays_cache.clear()
            self._rays_cache[key] = r.reshape(-1, 3).astype(np.float32)
        return self._rays_cache[key]

    def _frustum_blocks(self, K_33: np.ndarray, cam_T_world: np.ndarray, size_wh: tuple[int, int],
                        depth_max_m: float) -> tuple[np.ndarray, int]:
        """Keys (M,3 int32) of the blocks that lie wholly in front of the camera (nearest corner
        beyond `BLOCK_NEAR_M`) and whose projection overlaps the image, and an upper estimate
        of the range-map fragments (16x16 range-map pixels) Open3D's ray cast will need.

        Why: Open3D's ray cast projects every block it is given into a range map; a block
        straddling the camera plane projects to enormous pixel ranges and the call can then run
        for minutes (seen on the 7-Scenes dev map). Culling also halves the render time."""
        cfg = self.config
        keys, _ = self.block_keys_and_indices()
        bs = cfg.block_resolution * cfg.voxel_size_m
        R, t = cam_T_world[:3, :3], cam_T_world[:3, 3]
        corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.float64) * bs @ R.T
        base = keys @ (R.T * bs) + t                                        # B,3 block origins, camera frame
        z_near = base[:, 2] + corners[:, 2].min()                           # exact nearest-corner depth
        front = np.flatnonzero((z_near > BLOCK_NEAR_M) & (z_near < depth_max_m))
        base = base[front]
        # corners as (8, B): the min/max over the 8 corners then run along contiguous rows
        x = corners[:, 0:1] + base[:, 0]
        y = corners[:, 1:2] + base[:, 1]
        zi = 1.0 / (corners[:, 2:3] + base[:, 2])                         # > 0: all corners beyond BLOCK_NEAR_M
        u = x * zi * K_33[0, 0] + K_33[0, 2]
        v = y * zi * K_33[1, 1] + K_33[1, 2]
        u_lo, u_hi, v_lo, v_hi = u.min(0), u.max(0), v.min(0), v.max(0)
        w, h = size_wh
        inside = (u_hi >= 0) & (u_lo < w) & (v_hi >= 0) & (v_lo < h)
        span_u = (np.clip(u_hi, 0, w) - np.clip(u_lo, 0, w))[inside] / RANGE_MAP_DOWN
        span_v = (np.clip(v_hi, 0, h) - np.clip(v_lo, 0, h))[inside] / RANGE_MAP_DOWN
        fragments = int((np.ceil((span_u + 2) / 16) * np.ceil((span_v + 2) / 16)).sum())
        return np.ascontiguousarray(keys[front[inside]], dtype=np.int32), fragments

    # ------------------------------------------------------------------ surfaces
    @_locked
    def extract_mesh(self, weight_threshold: float = 1e-6, colour_by_confidence: bool = False
                     ) -> o3d.geometry.TriangleMesh:
        """Marching-cubes surface (legacy TriangleMesh, metres, world frame); optionally each
        vertex coloured by the fused weight (confidence) at it, dark = low."""
        if self.num_blocks == 0:
            return o3d.geometry.TriangleMesh()
        mesh = self.vbg.extract_triangle_mesh(weight_threshold=weight_threshold).to_legacy()
        # marching cubes puts a voxel's value at its corner; ours was sampled `sample_offset_vox`
        # into the voxel (where the ray cast reads it)
        mesh.translate(np.full(3, self.config.sample_offset_vox * self.config.voxel_size_m))
        if colour_by_confidence and len(mesh.vertices):
            conf = self.sample_weight(np.asarray(mesh.vertices))
            lut = cv2.applyColorMap(np.clip(conf * 255, 0, 255).astype(np.uint8)[:, None], cv2.COLORMAP_VIRIDIS)
            mesh.vertex_colors = o3d.utility.Vector3dVector(lut[:, 0, ::-1] / 255.0)
        return mesh

    @_locked
    def sample_weight(self, pts_world_n3: np.ndarray) -> np.ndarray:
        """Nearest-voxel weight (0..1) at world points; 0 where no block is allocated."""
        cfg = self.config
        res = cfg.block_resolution
        if len(pts_world_n3) == 0 or self.num_blocks == 0:
            return np.zeros(len(pts_world_n3), np.float32)
        vox = np.rint(np.asarray(pts_world_n3, np.float32) * np.float32(1 / cfg.voxel_size_m)
                      - np.float32(cfg.sample_offset_vox)).astype(np.int32)
        shift = res.bit_length() - 1                     # res is 4, 8 or 16: floor division by a shift
        keys = vox >> shift
        local = vox & np.int32(res - 1)
        flat = local[:, 0] + (local[:, 1] << shift) + (local[:, 2] << (2 * shift))
        lookup = self._block_lookup()
        if lookup is not None:
            origin, dims, table = lookup
            kx, ky, kz = (keys[:, i] - origin[i] for i in range(3))
            inside = ((kx >= 0) & (kx < dims[0]) & (ky >= 0) & (ky < dims[1])
                      & (kz >= 0) & (kz < dims[2]))
            buf = table.take(np.where(inside, (kx * dims[1] + ky) * dims[2] + kz, 0))
            found = inside & (buf >= 0)
        else:
            b, f = self.vbg.hashmap().find(o3c.Tensor(np.ascontiguousarray(keys)))
            buf, found = b.numpy(), f.numpy().astype(bool)
        _, weight = self._views()
        idx = np.where(found, buf.astype(np.int64) * (res ** 3) + flat, 0)
        return np.where(found, weight.reshape(-1).take(idx), np.float32(0))

    @_locked
    def sample_points(self, n_points: int = 200_000, seed: int = 0) -> o3d.geometry.PointCloud:
        """Points sampled uniformly on the extracted surface (for mesh metrics)."""
        mesh = self.extract_mesh()
        if len(mesh.triangles) == 0:
            return o3d.geometry.PointCloud()
        o3d.utility.random.seed(seed)
        return mesh.sample_points_uniformly(number_of_points=n_points)
