"""The map file: one location's sparse TSDF on disk (format spec: `edge_app/MAP_FORMAT.md`).

Byte layout (all integers little-endian)::

    magic        8 bytes   b"\\x89EDT\\r\\n\\x1a\\n"
    version      uint32    FORMAT_VERSION (1)
    header_len   uint32    length of the JSON header in bytes
    header       UTF-8 JSON (format fields, TSDF config, provenance, payload description)
    payload      compressed bytes (zlib by default, lzma on request)
    checksum     32 bytes  SHA-256 of every byte before it

The decompressed payload is three streams, one after the other: block keys (int32, N x 3,
rows delta-coded against the previous row, rows sorted by key), weights (uint8, N x res³,
q = max(1, round(sqrt(w / cap) * 255)) where w > 0, 0 = never observed) and the TSDF of the
observed voxels only (int8, round(tsdf * 127), a small negative value kept at -1 so the
surface's sign pattern survives, in voxel order). Unobserved voxels reload as tsdf 0,
weight 0 exactly.

Units: metres (voxel size, truncation in voxels); keys are block coordinates in the map's
world frame (`world_frame_id`). No pickle anywhere: JSON + raw little-endian arrays.

Nothing in this module imports open3d at import time (only `read_map`, which builds a
`TsdfMap`), so a writer process can start quickly and save a `MapArrays` snapshot.
"""
from __future__ import annotations

import dataclasses
import errno
import hashlib
import json
import lzma
import math
import os
import struct
import zlib
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Optional

import numpy as np

MAGIC = b"\x89EDT\r\n\x1a\n"
FORMAT_VERSION = 1
SUPPORTED_VERSIONS = (1,)
FORMAT_NAME = "edge-app-tsdf-map"
SUFFIX = ".edt"
_PREFIX = struct.Struct("<8sII")          # magic, version, header length
_CHECKSUM_LEN = 32
_MAX_HEADER_LEN = 16 << 20               # a header beyond 16 MiB is corruption, not data
_COMPRESSIONS = ("zlib", "lzma")
_STREAMS = (
    {"name": "keys", "dtype": "<i4", "shape": "n_blocks x 3", "coding": "delta-rows",
     "note": "block coordinates (x, y, z), rows sorted; row 0 absolute, row i minus row i-1"},
    {"name": "weight", "dtype": "|u1", "shape": "n_blocks x res^3", "coding": "sqrt255",
     "note": "0 = never observed; else q = max(1, round(sqrt(w / weight_cap) * 255)), "
             "w = (q / 255)^2 * weight_cap"},
    {"name": "tsdf", "dtype": "|i1", "shape": "n_observed_voxels", "coding": "x127-observed",
     "note": "round(tsdf * 127) (negatives never 0: -1) of the voxels with weight q > 0, "
             "in block then voxel order"},
)


class MapFileError(ValueError):
    """A map file that cannot be used (missing, truncated, corrupt, unsupported, mismatched).
    The message names the file and the problem; the file is never modified by a refusal."""

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"map file {self.path}: {problem}")


def utc_now() -> str:
    """Current time as ISO-8601 UTC with milliseconds, e.g. 2025-01-31T12:00:00.000Z."""
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


@dataclasses.dataclass
class MapArrays:
    """A snapshot of a map's arrays that can be saved without open3d (e.g. from a writer
    thread or process): `config` is a TsdfConfig or a dict of its fields; keys N x 3 int32
    block coordinates, tsdf and weight N x res³ float32 (as `TsdfMap.to_arrays`)."""

    config: Any
    keys: np.ndarray
    tsdf: np.ndarray
    weight: np.ndarray
    frames_integrated: int = 0

    @classmethod
    def of(cls, tsdf_map) -> "MapArrays":
        keys, tsdf, weight = tsdf_map.to_arrays()
        return cls(tsdf_map.config, keys, tsdf, weight, int(getattr(tsdf_map, "frames_integrated", 0)))

    def to_arrays(self):
        return self.keys, self.tsdf, self.weight


def _config_dict(config) -> dict:
    if isinstance(config, dict):
        return dict(config)
    if hasattr(config, "to_dict"):
        return dict(config.to_dict())
    if dataclasses.is_dataclass(config):
        return dataclasses.asdict(config)
    raise TypeError(f"map config must be a TsdfConfig or a dict, got {type(config).__name__}")


# ---------------------------------------------------------------- quantisation
def quantise(tsdf: np.ndarray, weight: np.ndarray, weight_cap: float) -> tuple[np.ndarray, np.ndarray]:
    """(weight q uint8 N x V, tsdf q int8 of the observed voxels only). Non-finite values are
    treated as unobserved."""
    w = np.asarray(weight, dtype=np.float32)
    t = np.asarray(tsdf, dtype=np.float32)
    observed = np.isfinite(w) & (w > 0) & np.isfinite(t)
    wn = np.sqrt(np.clip(np.where(observed, w, 0) / np.float32(weight_cap), 0, 1))
    qw = np.where(observed, np.maximum(1, np.rint(wn * 255)), 0).astype(np.uint8)
    to = t[observed]
    qt = np.clip(np.rint(to * 127), -127, 127)
    # a negative value never rounds to 0: marching cubes counts 0 as outside, so keeping the
    # sign keeps the surface's topology (error <= 1/127 there, <= 0.5/127 elsewhere)
    qt[(qt == 0) & (to < 0)] = -1
    return qw, qt.astype(np.int8)


def weight_lut(weight_cap: float) -> np.ndarray:
    """float32[256]: the weight each uint8 code stands for (code 0 = 0 exactly)."""
    lut = (np.arange(256, dtype=np.float64) / 255.0) ** 2 * float(weight_cap)
    lut[0] = 0.0
    return lut.astype(np.float32)


def dequantise(qw: np.ndarray, qt_observed: np.ndarray, weight_cap: float) -> tuple[np.ndarray, np.ndarray]:
    """(tsdf float32, weight float32) of the same shape as `qw`; unobserved voxels 0, 0."""
    weight = weight_lut(weight_cap)[qw]
    tsdf_lut = np.arange(-128, 128, dtype=np.float32) / np.float32(127)
    tsdf = np.zeros(qw.shape, np.float32)
    tsdf[qw > 0] = tsdf_lut[qt_observed.astype(np.int16) + 128]
    return tsdf, weight


# ---------------------------------------------------------------- encode
def _session_records(sessions) -> list:
    out = []
    for s in sessions or []:
        if not isinstance(s, dict) or "id" not in s:
            raise ValueError(f"each session record must be a dict with an 'id', got {s!r}")
        out.append(dict(s))
    return out


_META_KEYS = ("world_frame_id", "created_utc", "updated_utc", "sessions", "model_id", "generation")


def encode_map(tsdf_map, meta: Optional[dict] = None, compression: str = "zlib",
               level: Optional[int] = None) -> tuple[bytes, dict]:
    """The complete file bytes and the header written into them.

    `tsdf_map`: a TsdfMap or anything with `.config` and `.to_arrays()` (e.g. `MapArrays`).
    `meta`: world_frame_id, created_utc, updated_utc (ISO UTC strings, default now), sessions
    (list of {id, ...} records), model_id, generation (int); any other JSON-able keys go to
    the header's "extra" object. `compression`: "zlib" (default, level 6) or "lzma"."""
    meta = dict(meta or {})
    if compression not in _COMPRESSIONS:
        raise ValueError(f"compression must be one of {_COMPRESSIONS}, got {compression!r}")
    cfg = _config_dict(tsdf_map.config)
    res = int(cfg["block_resolution"])
    cap = float(cfg["weight_cap"])
    keys, tsdf, weight = tsdf_map.to_arrays()
    keys = np.asarray(keys)
    n = len(keys)
    nv = res ** 3
    if keys.shape != (n, 3) or np.shape(tsdf) != (n, nv) or np.shape(weight) != (n, nv):
        raise ValueError(f"map arrays do not fit together: keys {keys.shape}, tsdf {np.shape(tsdf)}, "
                         f"weight {np.shape(weight)} (block resolution {res})")
    keys = keys.astype(np.int64)
    order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
    keys, tsdf, weight = keys[order], np.asarray(tsdf)[order], np.asarray(weight)[order]
    if n > 1 and not np.all(np.any(keys[1:] != keys[:-1], axis=1)):
        raise ValueError("map arrays have duplicate block keys")
    if n and (keys.min() < -(2 ** 31) or keys.max() >= 2 ** 31):
        raise ValueError("block keys do not fit int32")
    dk = keys.copy()
    dk[1:] -= keys[:-1]
    qw, qt = quantise(tsdf, weight, cap)
    raw = b"".join([dk.astype("<i4").tobytes(), qw.tobytes(), qt.tobytes()])
    if compression == "zlib":
        level = 6 if level is None else int(level)
        payload = zlib.compress(raw, level)
    else:
        level = 6 if level is None else int(level)
        payload = lzma.compress(raw, format=lzma.FORMAT_XZ, check=lzma.CHECK_NONE, preset=level)
    now = utc_now()
    voxel = float(cfg["voxel_size_m"])
    block_m = voxel * res
    sessions = _session_records(meta.pop("sessions", []))
    header = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "voxel_size_m": voxel,
        "block_resolution": res,
        "trunc_voxels": float(cfg["trunc_voxels"]),
        "sample_offset_vox": float(cfg.get("sample_offset_vox", 0.5)),
        "weight_cap": cap,
        "tsdf_config": cfg,
        "world_frame_id": str(meta.pop("world_frame_id", None) or "unspecified"),
        "created_utc": str(meta.pop("created_utc", None) or now),
        "updated_utc": str(meta.pop("updated_utc", None) or now),
        "generation": int(meta.pop("generation", 1)),
        "n_sessions": len(sessions),
        "sessions": sessions,
        "model_id": meta.pop("model_id", None),
        "n_blocks": n,
        "n_observed_voxels": int(len(qt)),
        "bounds_m": ([(keys.min(0) * block_m).tolist(), ((keys.max(0) + 1) * block_m).tolist()]
                     if n else None),
        "payload": {
            "compression": compression,
            "level": level,
            "streams": list(_STREAMS),
            "raw_length": len(raw),
            "length": len(payload),
            "sha256": hashlib.sha256(payload).hexdigest(),
        },
        "writer": _writer_id(),
        "extra": meta,
    }
    hbytes = json.dumps(header, indent=1, allow_nan=False).encode("utf-8")
    body = _PREFIX.pack(MAGIC, FORMAT_VERSION, len(hbytes)) + hbytes + payload
    return body + hashlib.sha256(body).digest(), header


def _writer_id() -> str:
    try:
        from . import __version__
        return f"edge-app {__version__}"
    except Exception:  # pragma: no cover
        return "edge-app"


# ---------------------------------------------------------------- write
def _write_fully(fd: int, data: bytes) -> None:
    """Write all of `data` to `fd` (a separate function so tests can simulate a full disk)."""
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def fsync_dir(path) -> None:
    """fsync a directory so renames inside it are durable (no-op where unsupported)."""
    try:
        fd = os.open(str(path), os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_bytes_durably(path, data: bytes) -> None:
    """Create/replace `path` with `data`, flushed and fsynced (not atomic by itself: write to a
    name nobody reads, then rename). On failure the partial file is removed and the OSError
    re-raised (ENOSPC / EDQUOT with a message that says the disk is full)."""
    path = Path(path)
    fd = os.open(str(path), os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_BINARY", 0), 0o644)
    try:
        try:
            _write_fully(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError as e:
        try:
            path.unlink()
        except OSError:
            pass
        if e.errno in (errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)):
            raise OSError(e.errno, f"disk full while writing {path} ({len(data)} bytes needed): "
                          f"{e.strerror or e}", str(path)) from e
        raise


def write_map(path, tsdf_map, meta: Optional[dict] = None, compression: str = "zlib",
              atomic: bool = True) -> dict:
    """Write `tsdf_map` (TsdfMap or MapArrays) with `meta` (see `encode_map`) to `path`.

    atomic=True: written to `path.tmp-PID`, flushed, fsynced, re-read and verified, then
    renamed over `path` and the folder fsynced: `path` is always either the old or the new
    complete file. atomic=False writes `path` itself (fsynced and verified), for callers with
    their own rename protocol (MapStore). Returns the header. Raises OSError on I/O errors
    (the old `path` is untouched) and MapFileError if verification fails."""
    path = Path(path)
    data, header = encode_map(tsdf_map, meta, compression=compression)
    target = path.with_name(f"{path.name}.tmp-{os.getpid()}") if atomic else path
    write_bytes_durably(target, data)
    try:
        verify_map(target)
    except MapFileError:
        try:
            target.unlink()
        except OSError:
            pass
        raise
    if atomic:
        os.replace(target, path)
        fsync_dir(path.parent)
    return header


# ---------------------------------------------------------------- read
def _parse(f, path, size: int, verify: bool) -> tuple[int, dict, int]:
    """Check prefix, header, length and (verify=True) the trailing SHA-256, in the order that
    names the root cause: bad magic / version first, then truncation, then the checksum, then
    the header's contents. `f` is positioned at 0. Returns (version, header, header length)."""
    head = f.read(_PREFIX.size)
    if head[:len(MAGIC)] != MAGIC[:len(head)]:
        raise MapFileError(path, f"bad magic {head[:8]!r}: not an edge-app map file (expected {MAGIC!r})")
    if len(head) < _PREFIX.size:
        raise MapFileError(path, f"truncated: {size} bytes, too short for the {_PREFIX.size}-byte prefix")
    _, version, hlen = _PREFIX.unpack(head)
    if version not in SUPPORTED_VERSIONS:
        newer = " (written by a newer edge-app?)" if version > FORMAT_VERSION else ""
        raise MapFileError(path, f"format version {version} not supported{newer}; this reader "
                           f"supports version(s) {', '.join(map(str, SUPPORTED_VERSIONS))}")
    if hlen > _MAX_HEADER_LEN:
        raise MapFileError(path, f"corrupt: header length {hlen} is implausible")
    if size < _PREFIX.size + hlen + _CHECKSUM_LEN:
        raise MapFileError(path, f"truncated: {size} bytes, the header alone needs "
                           f"{_PREFIX.size + hlen + _CHECKSUM_LEN}")
    hbytes = f.read(hlen)
    header, json_error = None, None
    try:
        header = json.loads(hbytes.decode("utf-8"))
        if not isinstance(header, dict):
            raise ValueError("not a JSON object")
    except (UnicodeDecodeError, ValueError) as e:
        header, json_error = None, str(e)
    if header is not None:
        try:
            plen = int(header["payload"]["length"])
        except (KeyError, TypeError, ValueError):
            plen = None
        if plen is not None:
            expected = _PREFIX.size + hlen + plen + _CHECKSUM_LEN
            if size < expected:
                raise MapFileError(path, f"truncated: {size} bytes of {expected} (payload incomplete)")
            if size > expected:
                raise MapFileError(path, f"corrupt: {size - expected} unexpected bytes after the "
                                   f"checksum ({size} bytes, expected {expected})")
    if verify:
        f.seek(0)
        _verify_stream(f, path, size, also=f" (and its header is unreadable: {json_error})" if json_error else "")
    if json_error is not None:
        raise MapFileError(path, f"corrupt header (not valid UTF-8 JSON: {json_error})")
    _check_header(path, header, version)
    return version, header, hlen


def _check_header(path, header: dict, version: int) -> None:
    if header.get("format") != FORMAT_NAME:
        raise MapFileError(path, f"corrupt header: format is {header.get('format')!r}, expected {FORMAT_NAME!r}")
    if header.get("format_version") != version:
        raise MapFileError(path, f"corrupt header: format_version {header.get('format_version')!r} "
                           f"disagrees with the binary version {version}")
    try:
        int(header["payload"]["length"])
        voxel = float(header["voxel_size_m"])
        res = int(header["block_resolution"])
        int(header["n_blocks"])
        float(header["weight_cap"])
    except (KeyError, TypeError, ValueError) as e:
        raise MapFileError(path, f"corrupt header: missing or invalid field ({e!r})") from None
    if not (math.isfinite(voxel) and voxel > 0) or res not in (4, 8, 16):
        raise MapFileError(path, f"corrupt header: voxel size {voxel} / block resolution {res} invalid")
    if header["payload"].get("compression") not in _COMPRESSIONS:
        raise MapFileError(path, f"unsupported payload compression {header['payload'].get('compression')!r}")


def _check_voxel(path, header: dict, expect_voxel_size_m: Optional[float]) -> None:
    if expect_voxel_size_m is None:
        return
    voxel = float(header["voxel_size_m"])
    if not math.isclose(voxel, float(expect_voxel_size_m), rel_tol=1e-6, abs_tol=1e-12):
        raise MapFileError(path, f"voxel size {voxel:g} m differs from expected {float(expect_voxel_size_m):g} m")


def _open_error(path, e: OSError) -> MapFileError:
    if isinstance(e, FileNotFoundError):
        return MapFileError(path, "no such file")
    if isinstance(e, IsADirectoryError):
        return MapFileError(path, "is a directory, not a map file")
    return MapFileError(path, f"cannot be read ({e.strerror or e})")


def read_header(path, expect_voxel_size_m: Optional[float] = None, verify: bool = False) -> dict:
    """The JSON header of a map file, checked for magic, version, plausibility and length
    (truncation); with verify=True also the trailing SHA-256 of the whole file (no payload
    decode either way). The header gets "file_size_bytes" added. Raises MapFileError."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            header = _parse(f, path, size, verify)[1]
    except OSError as e:
        raise _open_error(path, e) from None
    _check_voxel(path, header, expect_voxel_size_m)
    header["file_size_bytes"] = size
    return header


def _verify_stream(f, path, size: int, also: str = "") -> None:
    h = hashlib.sha256()
    remaining = size - _CHECKSUM_LEN
    while remaining > 0:
        chunk = f.read(min(remaining, 1 << 20))
        if not chunk:
            raise MapFileError(path, "truncated while reading (file shrank?)")
        h.update(chunk)
        remaining -= len(chunk)
    if f.read(_CHECKSUM_LEN) != h.digest():
        raise MapFileError(path, "checksum mismatch: the file is corrupt (SHA-256 of its contents "
                           f"does not match the stored checksum){also}")


def read_arrays(path, expect_voxel_size_m: Optional[float] = None
                ) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray, dict]:
    """Fully checked decode without open3d: (tsdf config dict, keys N x 3 int32, tsdf and
    weight N x res³ float32, header). Raises MapFileError."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise _open_error(path, e) from None
    size = len(data)
    import io
    version, header, hlen = _parse(io.BytesIO(data), path, size, verify=True)
    _check_voxel(path, header, expect_voxel_size_m)
    header["file_size_bytes"] = size
    start = _PREFIX.size + hlen
    pinfo = header["payload"]
    payload = memoryview(data)[start:start + int(pinfo["length"])]
    if hashlib.sha256(payload).hexdigest() != pinfo.get("sha256"):
        raise MapFileError(path, "checksum mismatch: payload SHA-256 differs from the header's")
    n = int(header["n_blocks"])
    res = int(header["block_resolution"])
    nv = res ** 3
    n_obs = int(header.get("n_observed_voxels", -1))
    expected_raw = n * 12 + n * nv + n_obs
    if n < 0 or n_obs < 0 or n_obs > n * nv or int(pinfo.get("raw_length", -1)) != expected_raw:
        raise MapFileError(path, f"corrupt header: {n} blocks / {n_obs} observed voxels do not match "
                           f"the payload's raw length {pinfo.get('raw_length')}")
    try:
        if pinfo["compression"] == "zlib":
            d = zlib.decompressobj()
            raw = d.decompress(payload, expected_raw + 1)
            if not d.eof:
                raise ValueError("compressed stream incomplete or longer than declared")
        else:
            d = lzma.LZMADecompressor()
            raw = d.decompress(payload, expected_raw + 1)
            if not d.eof:
                raise ValueError("compressed stream incomplete or longer than declared")
    except (zlib.error, lzma.LZMAError, ValueError) as e:
        raise MapFileError(path, f"corrupt payload: cannot decompress ({e})") from None
    if len(raw) != expected_raw:
        raise MapFileError(path, f"corrupt payload: {len(raw)} bytes after decompression, expected {expected_raw}")
    dk = np.frombuffer(raw, dtype="<i4", count=n * 3).reshape(n, 3).astype(np.int64)
    keys64 = np.cumsum(dk, axis=0)
    if n and (keys64.min() < -(2 ** 31) or keys64.max() >= 2 ** 31):
        raise MapFileError(path, "corrupt payload: block keys out of int32 range")
    keys = keys64.astype(np.int32)
    qw = np.frombuffer(raw, dtype=np.uint8, count=n * nv, offset=n * 12).reshape(n, nv)
    qt = np.frombuffer(raw, dtype=np.int8, count=n_obs, offset=n * 12 + n * nv)
    if int(np.count_nonzero(qw)) != n_obs:
        raise MapFileError(path, f"corrupt payload: {np.count_nonzero(qw)} observed voxels, header says {n_obs}")
    if n > 1 and not _strictly_increasing(dk[1:]):
        raise MapFileError(path, "corrupt payload: block keys not strictly sorted (duplicates?)")
    tsdf, weight = dequantise(qw, qt, float(header["weight_cap"]))
    cfg = dict(header.get("tsdf_config") or {})
    for k in ("voxel_size_m", "block_resolution", "trunc_voxels", "sample_offset_vox", "weight_cap"):
        cfg[k] = header[k]
    return cfg, keys, tsdf, weight, header


def _strictly_increasing(row_deltas: np.ndarray) -> bool:
    """True when every delta row's first non-zero component is positive (rows sorted
    lexicographically by x, y, z without duplicates)."""
    nz = row_deltas != 0
    first = np.argmax(nz, axis=1)
    return bool(nz.any(axis=1).all() and
                (row_deltas[np.arange(len(row_deltas)), first] > 0).all())


def verify_map(path, expect_voxel_size_m: Optional[float] = None) -> dict:
    """Full check of a file (checksums, decompression, stream sizes); returns its header."""
    return read_arrays(path, expect_voxel_size_m)[4]


def config_from_dict(cfg: dict, path="<map>"):
    """A TsdfConfig from a header's config dict (unknown fields from newer writers ignored)."""
    from .tsdf_map import TsdfConfig
    names = {f.name for f in dataclasses.fields(TsdfConfig)}
    try:
        return TsdfConfig(**{k: v for k, v in cfg.items() if k in names})
    except (TypeError, ValueError) as e:
        raise MapFileError(path, f"invalid TSDF configuration in header: {e}") from None


def read_map(path, expect_voxel_size_m: Optional[float] = None):
    """Load a map file: (TsdfMap, header). `expect_voxel_size_m` refuses a map of another
    voxel size. Raises MapFileError (the file is left as it is)."""
    from .tsdf_map import TsdfMap
    cfg, keys, tsdf, weight, header = read_arrays(path, expect_voxel_size_m)
    return TsdfMap.from_arrays(config_from_dict(cfg, path), keys, tsdf, weight), header


__all__ = ["MAGIC", "FORMAT_VERSION", "SUPPORTED_VERSIONS", "SUFFIX", "MapFileError", "MapArrays",
           "encode_map", "write_map", "read_header", "read_arrays", "read_map", "verify_map",
           "quantise", "dequantise", "weight_lut", "utc_now", "fsync_dir", "write_bytes_durably",
           "config_from_dict"]
