"""Per-location map store: one folder per location under a maps root.

Root: `MapStore(root)`, else $EDGE_APP_MAPS, else $XDG_DATA_HOME/edge-app/maps, else
`~/.local/share/edge-app/maps`. A location folder holds::

    map.edt        the current generation (always a complete, verified file)
    map.prev.edt   the previous generation (kept until a newer one is verified)
    map.edt.new    a generation being written (only during `save`, or left by a crash)
    .lock          advisory lock serialising writers of this location

Save protocol (crash safe; see MAP_FORMAT.md): write `map.edt.new`, flush + fsync, re-read and
verify it (checksums, full decode); rename `map.edt` -> `map.prev.edt`, fsync the folder; rename
`map.edt.new` -> `map.edt`, fsync the folder. A crash at any moment leaves a loadable location:
before the first rename `map.edt` is the old map; between the renames `map.edt` is missing and
`map.prev.edt` is the old map (load uses it); after the second rename `map.edt` is the new map.

Load never falls back silently: a corrupt `map.edt` is refused with an error that says a
previous generation exists and how to restore it (`restore_previous`). Every method returns
plain dicts / values (JSON-able) for printing.
"""
from __future__ import annotations

import contextlib
import errno
import os
import re
import shutil
import uuid
from pathlib import Path
from typing import Optional

from .map_file import (SUFFIX, MapArrays, MapFileError, encode_map, fsync_dir, read_header, read_map,
                       utc_now, verify_map, write_bytes_durably)

CURRENT = "map" + SUFFIX
PREVIOUS = "map.prev" + SUFFIX
NEW = CURRENT + ".new"
LOCK = ".lock"
MAX_NAME_LEN = 64
_NAME_RE = re.compile(r"[A-Za-z0-9._-]+")


class MapStoreError(RuntimeError):
    """A store operation that cannot be done (unknown location, disk full, ...)."""


class LocationNotFound(MapStoreError):
    """No map saved under that location name."""


def default_root() -> Path:
    env = os.environ.get("EDGE_APP_MAPS")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_DATA_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".local" / "share"
    return base / "edge-app" / "maps"


def validate_name(name) -> str:
    """A location name: 1..64 characters of [A-Za-z0-9._-], not starting with '.', no '..'
    (so never a path separator or a path outside the root). Returns it; raises ValueError."""
    if not isinstance(name, str) or name == "":
        raise ValueError("location name must be a non-empty string")
    if len(name) > MAX_NAME_LEN:
        raise ValueError(f"location name must be at most {MAX_NAME_LEN} characters, got {len(name)}")
    if "/" in name or "\\" in name or os.sep in name or (os.altsep and os.altsep in name):
        raise ValueError(f"location name {name!r} must not contain path separators")
    if ".." in name:
        raise ValueError(f"location name {name!r} must not contain '..'")
    if name.startswith("."):
        raise ValueError(f"location name {name!r} must not start with '.'")
    if not _NAME_RE.fullmatch(name):
        raise ValueError(f"location name {name!r} may only contain letters, digits, '.', '_' and '-'")
    return name


@contextlib.contextmanager
def _locked(folder: Path):
    """Exclusive advisory lock on folder/.lock (released by the OS if the process dies)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - non-POSIX
        yield
        return
    fd = os.open(str(folder / LOCK), os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _is_disk_full(e: OSError) -> bool:
    return e.errno in (errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC))


class MapStore:
    """Maps of named locations under `root` (see module docstring for layout and protocol).

    `session_id`: the id recorded for saves from this store object unless `meta` names one
    (so periodic saves during one capture count as one session)."""

    def __init__(self, root=None, session_id: Optional[str] = None, compression: str = "zlib"):
        self.root = Path(root).expanduser() if root is not None else default_root()
        self.session_id = session_id or f"s-{uuid.uuid4().hex[:12]}"
        self.compression = compression

    # ------------------------------------------------------------------ paths
    def folder(self, name: str) -> Path:
        return self.root / validate_name(name)

    def _existing_folder(self, name: str) -> Path:
        folder = self.folder(name)
        if not folder.is_dir():
            raise LocationNotFound(f"no location {name!r} in {self.root}")
        return folder

    def exists(self, name: str) -> bool:
        folder = self.folder(name)
        return (folder / CURRENT).exists() or (folder / PREVIOUS).exists()

    # ------------------------------------------------------------------ listing
    def list(self) -> list[dict]:
        """One dict per location folder, sorted by name: name, blocks, size_bytes, updated_utc,
        sessions, model_id, generation, voxel_size_m, world_frame_id, has_previous, error
        (None, or why the location cannot be loaded). Headers and checksums only."""
        if not self.root.is_dir():
            return []
        out = []
        for entry in sorted(self.root.iterdir(), key=lambda p: p.name):
            if not entry.is_dir() or entry.name.startswith("."):
                continue
            row = {"name": entry.name, "blocks": None, "size_bytes": None, "updated_utc": None,
                   "sessions": None, "model_id": None, "generation": None, "voxel_size_m": None,
                   "world_frame_id": None, "has_previous": (entry / PREVIOUS).is_file(), "error": None}
            try:
                validate_name(entry.name)
                h, which = self._current_header(entry, verify=True)
                row.update(blocks=h["n_blocks"], size_bytes=h["file_size_bytes"],
                           updated_utc=h.get("updated_utc"), sessions=h.get("n_sessions"),
                           model_id=h.get("model_id"), generation=h.get("generation"),
                           voxel_size_m=h.get("voxel_size_m"), world_frame_id=h.get("world_frame_id"))
                if which != CURRENT:
                    row["error"] = (f"{CURRENT} missing (interrupted save); loading uses {which}")
            except (MapFileError, MapStoreError, ValueError) as e:
                row["error"] = str(e)
            out.append(row)
        return out

    def _current_header(self, folder: Path, verify: bool) -> tuple[dict, str]:
        """Header of the file `load` would use and that file's name (no silent fallback)."""
        cur, prev = folder / CURRENT, folder / PREVIOUS
        if cur.exists():
            try:
                return read_header(cur, verify=verify), CURRENT
            except MapFileError as e:
                raise self._refusal(folder, e) from None
        if prev.exists():
            return read_header(prev, verify=verify), PREVIOUS
        raise LocationNotFound(f"location {folder.name!r} has no map file ({CURRENT}) in {folder}")

    def _refusal(self, folder: Path, err: MapFileError) -> MapFileError:
        prev = folder / PREVIOUS
        hint = "no previous generation exists"
        if prev.exists():
            try:
                ph = read_header(prev, verify=True)
                hint = (f"a previous generation exists ({PREVIOUS}, generation {ph.get('generation')}, "
                        f"updated {ph.get('updated_utc')}): restore it with "
                        f"`edge-app maps restore {folder.name}` (MapStore.restore_previous); "
                        f"the refused file is kept")
            except MapFileError as pe:
                hint = f"the previous generation is unusable too ({pe.problem})"
        e = MapFileError(err.path, f"{err.problem}; refusing to load location {folder.name!r}: {hint}")
        return e

    def info(self, name: str) -> dict:
        """Everything known about a location: the header of the map `load` would use (checksum
        verified), "file" (which one), "folder", "previous" (its generation/updated/size or
        None) and "pending_new" (a leftover map.edt.new from an interrupted save)."""
        folder = self._existing_folder(name)
        h, which = self._current_header(folder, verify=True)
        info = dict(h)
        info.update(name=name, folder=str(folder), file=which, previous=None,
                    pending_new=(folder / NEW).exists())
        prev = folder / PREVIOUS
        if which == CURRENT and prev.exists():
            try:
                ph = read_header(prev, verify=True)
                info["previous"] = {"generation": ph.get("generation"), "updated_utc": ph.get("updated_utc"),
                                    "size_bytes": ph["file_size_bytes"], "blocks": ph["n_blocks"], "error": None}
            except MapFileError as e:
                info["previous"] = {"error": str(e)}
        return info

    # ------------------------------------------------------------------ landmarks
    def load_landmarks(self, name: str):
        """The location's `visual_reloc.Landmarks` (map frame), or None when it has none yet.
        A damaged file raises `LandmarkError` and is left as it is."""
        from .visual_reloc import LANDMARKS_FILE, Landmarks
        path = self._existing_folder(name) / LANDMARKS_FILE
        return Landmarks.load(path) if path.exists() else None

    def save_landmarks(self, name: str, landmarks) -> int:
        """Replace the location's landmarks (crash-safe write); returns the bytes written. The
        landmarks live in the map's world frame, which no save changes, so they stay valid
        with either map generation."""
        from .visual_reloc import LANDMARKS_FILE
        folder = self.folder(name)
        folder.mkdir(parents=True, exist_ok=True)
        with _locked(folder):
            try:
                landmarks.save(folder / LANDMARKS_FILE)
            except OSError as e:
                if _is_disk_full(e):
                    raise OSError(e.errno, f"disk full while saving the landmarks of {name!r}: the old "
                                           f"landmarks file is kept; free space and save again") from e
                raise
        return (folder / LANDMARKS_FILE).stat().st_size

    # ------------------------------------------------------------------ load
    def load(self, name: str, expect_voxel_size_m: Optional[float] = None):
        """(TsdfMap, header) of the location. `map.edt` when present (refused with a clear
        MapFileError when corrupt: no silent fallback); `map.prev.edt` only when `map.edt` is
        missing (a save interrupted between its two renames)."""
        folder = self._existing_folder(name)
        cur, prev = folder / CURRENT, folder / PREVIOUS
        for attempt in range(3):  # a concurrent save may rename files between check and open
            if cur.exists():
                try:
                    m, h = read_map(cur, expect_voxel_size_m)
                except MapFileError as e:
                    if not cur.exists() and attempt < 2:
                        continue
                    raise self._refusal(folder, e) from None
                h["file"] = CURRENT
                return m, h
            if prev.exists():
                try:
                    m, h = read_map(prev, expect_voxel_size_m)
                except MapFileError:
                    if cur.exists() and attempt < 2:
                        continue
                    raise
                h["file"] = PREVIOUS
                return m, h
        raise LocationNotFound(f"location {name!r} has no map file ({CURRENT}) in {folder}")

    # ------------------------------------------------------------------ save
    def save(self, name: str, tsdf_map, meta: Optional[dict] = None) -> dict:
        """Save `tsdf_map` (TsdfMap or MapArrays) as the location's new generation with the
        crash-safe protocol. `meta` may give session_id, frames (fused this session; default
        the map's frames_integrated), model_id, world_frame_id, and other JSON-able keys
        (kept in the header's "extra"). Created time, world frame, session records and the
        previous "extra" (merged with the new keys) are carried over from the previous
        generation; the generation number increments.
        Returns {name, file, generation, size_bytes, blocks, sessions, updated_utc}."""
        meta = dict(meta or {})
        folder = self.folder(name)
        self.root.mkdir(parents=True, exist_ok=True)
        folder.mkdir(exist_ok=True)
        with _locked(folder):
            cur, prev, new = folder / CURRENT, folder / PREVIOUS, folder / NEW
            old, cur_ok = None, False
            if cur.exists():
                try:
                    old = read_header(cur, verify=True)
                    cur_ok = True
                except MapFileError:
                    old = None
            if old is None and prev.exists():
                try:
                    old = read_header(prev, verify=True)
                except MapFileError:
                    old = None
            now = utc_now()
            header_meta = self._merge_meta(old, meta, tsdf_map, now)
            data, header = encode_map(tsdf_map, header_meta, compression=self.compression)
            try:
                write_bytes_durably(new, data)
            except OSError as e:
                if _is_disk_full(e):
                    raise MapStoreError(
                        f"disk full (ENOSPC) while saving location {name!r} to {new} "
                        f"({len(data)} bytes needed): nothing was replaced, the previous map "
                        f"{'(generation %s) ' % old.get('generation') if old else ''}is intact") from e
                raise MapStoreError(f"cannot write {new}: {e}; the previous map is intact") from e
            try:
                verify_map(new)
            except MapFileError as e:
                with contextlib.suppress(OSError):
                    new.unlink()
                raise MapStoreError(f"saving location {name!r}: the written file failed verification "
                                    f"({e.problem}); the previous map is intact") from e
            if cur.exists():
                if cur_ok:
                    os.replace(cur, prev)
                else:  # never let a corrupt current displace a good previous generation
                    os.replace(cur, folder / f"map.corrupt-{now.replace(':', '')}{SUFFIX}")
                fsync_dir(folder)
            os.replace(new, cur)
            fsync_dir(folder)
        return {"name": name, "file": str(cur), "generation": header["generation"],
                "size_bytes": len(data), "blocks": header["n_blocks"], "sessions": header["n_sessions"],
                "updated_utc": header["updated_utc"]}

    def _merge_meta(self, old: Optional[dict], meta: dict, tsdf_map, now: str) -> dict:
        session_id = str(meta.pop("session_id", None) or self.session_id)
        frames = meta.pop("frames", None)
        if frames is None:
            frames = int(getattr(tsdf_map, "frames_integrated", 0))
        model_id = meta.pop("model_id", None)
        world = meta.pop("world_frame_id", None)
        sessions = [dict(s) for s in (old or {}).get("sessions", [])]
        if model_id is None:
            model_id = (old or {}).get("model_id")
        rec = next((s for s in sessions if s.get("id") == session_id), None)
        if rec is None:
            rec = {"id": session_id, "started_utc": now}
            sessions.append(rec)
        rec.update(updated_utc=now, frames=int(frames), model_id=model_id)
        out = {
            "world_frame_id": world or (old or {}).get("world_frame_id") or f"wf-{uuid.uuid4().hex[:12]}",
            "created_utc": (old or {}).get("created_utc") or now,
            "updated_utc": now,
            "sessions": sessions,
            "model_id": model_id,
            "generation": int((old or {}).get("generation", 0)) + 1,
        }
        # anything else ends up in the header's "extra": carried over from the previous
        # generation, updated by this save (dict values merged one level, so records keyed
        # by session, e.g. alignments, accumulate across sessions)
        extra = dict((old or {}).get("extra") or {})
        for k, v in meta.items():
            extra[k] = {**extra[k], **v} if isinstance(v, dict) and isinstance(extra.get(k), dict) else v
        out.update(extra)
        return out

    # ------------------------------------------------------------------ other operations
    def export(self, name: str, out_ply, colour_by_confidence: bool = True) -> dict:
        """Write the location's mesh (marching cubes, world frame, metres) to `out_ply`
        (vertex colours = fused confidence when asked). Returns {path, vertices, triangles}."""
        import open3d as o3d
        m, h = self.load(name)
        mesh = m.extract_mesh(colour_by_confidence=colour_by_confidence)
        out = Path(out_ply)
        if out.parent and not out.parent.exists():
            out.parent.mkdir(parents=True, exist_ok=True)
        if not o3d.io.write_triangle_mesh(str(out), mesh):
            raise MapStoreError(f"could not write mesh to {out}")
        return {"name": name, "path": str(out), "vertices": len(mesh.vertices),
                "triangles": len(mesh.triangles), "generation": h.get("generation")}

    def delete(self, name: str) -> dict:
        """Remove the location folder and everything in it. Returns {name, folder, files}."""
        folder = self._existing_folder(name)
        if folder.is_symlink():
            raise MapStoreError(f"location folder {folder} is a symlink; refusing to delete through it")
        files = sorted(p.name for p in folder.iterdir() if p.name != LOCK)
        with _locked(folder):
            shutil.rmtree(folder)
        fsync_dir(self.root)
        return {"name": name, "folder": str(folder), "files": files}

    def restore_previous(self, name: str) -> dict:
        """Make the previous generation current again (after a refused load, or to undo the
        last save). The previous file is verified first and stays in place; the current file,
        if any, is kept beside it as `map.replaced-<time>.edt` (nothing is deleted).
        Returns {name, generation, replaced}."""
        folder = self._existing_folder(name)
        cur, prev, new = folder / CURRENT, folder / PREVIOUS, folder / NEW
        with _locked(folder):
            if not prev.exists():
                raise MapStoreError(f"location {name!r} has no previous generation ({prev})")
            ph = verify_map(prev)  # raises MapFileError when it is unusable too
            data = prev.read_bytes()
            try:
                write_bytes_durably(new, data)
            except OSError as e:
                raise MapStoreError(f"cannot restore location {name!r}: {e}; nothing was changed") from e
            verify_map(new)
            replaced = None
            if cur.exists():
                replaced = folder / f"map.replaced-{utc_now().replace(':', '')}{SUFFIX}"
                os.replace(cur, replaced)
                fsync_dir(folder)
            os.replace(new, cur)
            fsync_dir(folder)
        return {"name": name, "generation": ph.get("generation"),
                "replaced": str(replaced) if replaced else None}


__all__ = ["MapStore", "MapStoreError", "LocationNotFound", "validate_name", "default_root",
           "CURRENT", "PREVIOUS", "NEW", "MAX_NAME_LEN", "MapArrays"]
