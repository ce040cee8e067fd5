"""Texture sources for the procedural scene generator: real-photo textures from a folder, and
procedural ones (numpy only) when no folder is available.

Every texture is returned as an RGB uint8 square tile of `size` x `size` pixels. Tiles are used
with mirrored repeat by the renderer, so photos that are not seamless still tile without hard
seams. Everything here is deterministic given the `numpy.random.Generator` passed in.

Categories (what a texture may be used for): floor, wall, ceiling, furniture, clutter, poster,
door. A real texture's categories come from keywords in its path (see `_KEYWORDS`); files that
match nothing are used as clutter only.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

CATEGORIES = ("floor", "wall", "ceiling", "furniture", "clutter", "poster", "door")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")

# keyword (matched against the lower-case relative path) -> categories; first match wins
_KEYWORDS: list[tuple[str, tuple[str, ...]]] = [
    ("paintings", ("poster",)),
    ("posters", ("poster",)),
    ("gemalde", ("poster",)),
    ("door", ("door",)),
    ("sky", ("poster",)),           # blueSky: a "window"
    ("cloudy", ("poster",)),
    ("ceiling", ("ceiling",)),
    ("floor", ("floor",)),
    ("wood-tiles", ("floor",)),
    ("planks", ("floor", "wall")),
    ("panels", ("floor", "wall", "furniture")),
    ("walltile", ("wall",)),
    ("wallbeige", ("wall",)),
    ("marblewall", ("wall",)),
    ("stonewall", ("wall",)),
    ("stone2wall", ("wall",)),
    ("stone3wall", ("wall",)),
    ("stonetiles", ("floor",)),
    ("tile", ("floor", "wall")),
    ("marble", ("floor", "wall", "furniture")),
    ("white-plaster", ("wall", "ceiling")),
    ("cream-plaster", ("wall", "ceiling")),
    ("light-gray-plaster", ("wall", "ceiling")),
    ("plaster", ("wall",)),
    ("drywall", ("wall", "ceiling")),
    ("stucco", ("wall", "ceiling")),
    ("roughcast", ("wall", "ceiling")),
    ("brick", ("wall",)),
    ("cinder", ("wall",)),
    ("concrete", ("wall", "floor")),
    ("felt", ("floor", "furniture")),
    ("wood", ("furniture",)),
    ("metal_grill", ("clutter",)),
    ("metal", ("furniture", "clutter")),
    ("steel", ("furniture", "clutter")),
    ("brass", ("furniture", "clutter")),
    ("ceramic", ("furniture", "clutter")),
    ("clay", ("furniture", "clutter")),
    ("cardboard", ("clutter", "furniture")),
    ("astronaut", ("poster", "clutter")),
    ("chelsea", ("poster", "clutter")),
    ("coffee", ("poster", "clutter")),
    ("rocket", ("poster", "clutter")),
    ("hubble", ("poster", "clutter")),
    ("camera", ("poster", "clutter")),
    ("coins", ("poster", "clutter")),
    ("retina", ("poster", "clutter")),
    ("clock", ("poster", "clutter")),
    ("page", ("poster", "clutter")),
    ("text", ("poster", "clutter")),
    ("glass", ()),                  # near-uniform, not useful
]


def categories_for(rel_path: str) -> tuple[str, ...]:
    """Categories of a real texture, from keywords in its (relative) path."""
    p = rel_path.lower().replace("\\", "/")
    for key, cats in _KEYWORDS:
        if key in p:
            return cats
    return ("clutter",)


@dataclass
class TextureSpec:
    """One texture: a real file (`path`) or a procedural recipe (`kind` + `seed`)."""
    name: str
    categories: tuple[str, ...]
    path: Optional[Path] = None
    kind: str = ""
    seed: int = 0
    aspect_wh: float = 1.0          # width / height of the original image (posters keep it)

    @property
    def procedural(self) -> bool:
        return self.path is None


@dataclass
class TextureLibrary:
    """The textures available to a scene, by category."""
    source: str                                     # "files", "files+procedural" or "procedural"
    root: Optional[Path]
    specs: list[TextureSpec] = field(default_factory=list)

    def of(self, category: str) -> list[TextureSpec]:
        return [s for s in self.specs if category in s.categories]


def scan_textures(textures_dir) -> TextureLibrary:
    """Index the image files under `textures_dir` (recursively, sorted, so the result is
    deterministic). Returns a procedural library when the folder is None, missing or holds no
    images; categories no file covers are filled with procedural textures (source
    "files+procedural" when that includes floors, walls or furniture)."""
    if textures_dir is None:
        return procedural_library()
    root = Path(textures_dir)
    if not root.is_dir():
        return procedural_library()
    specs = []
    for p in sorted(root.rglob("*")):
        if not p.is_file() or p.suffix.lower() not in IMAGE_SUFFIXES or p.name.startswith("."):
            continue
        rel = p.relative_to(root).as_posix()
        cats = categories_for(rel)
        if not cats:
            continue
        specs.append(TextureSpec(name=rel, categories=cats, path=p))
    if not specs:
        return procedural_library()
    lib = TextureLibrary(source="files", root=root, specs=specs)
    missing = [c for c in CATEGORIES if not lib.of(c)]
    if missing:
        # too few real textures to dress every surface: fill the gaps procedurally
        for s in procedural_library().specs:
            cats = tuple(c for c in s.categories if c in missing)
            if cats:     # used only where no real texture exists
                lib.specs.append(replace(s, categories=cats))
        if any(c in missing for c in ("floor", "wall", "furniture")):
            lib.source = "files+procedural"
    return lib


# ------------------------------------------------------------------------------------------
# loading

def load_tile(spec: TextureSpec, size: int, rng_seed: int = 0) -> np.ndarray:
    """RGB uint8 size x size tile of a texture (files resized with INTER_AREA / INTER_CUBIC;
    greyscale files become 3-channel). Procedural textures use `spec.seed` (+ `rng_seed`)."""
    if spec.procedural:
        return procedural_texture(spec.kind, size, np.random.default_rng([spec.seed, rng_seed]))
    buf = np.fromfile(str(spec.path), dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
    if img is None:
        raise OSError(f"{spec.path}: cannot decode texture image")
    h, w = img.shape[:2]
    spec.aspect_wh = w / h
    interp = cv2.INTER_AREA if max(h, w) > size else cv2.INTER_CUBIC
    img = cv2.resize(img, (size, size), interpolation=interp)
    return np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))


# ------------------------------------------------------------------------------------------
# procedural textures

_PROC_KINDS: dict[str, tuple[str, ...]] = {
    "plaster": ("wall", "ceiling"),
    "concrete": ("wall", "floor"),
    "wallpaper": ("wall",),
    "bricks": ("wall",),
    "tiles": ("floor", "wall"),
    "wood": ("floor", "furniture", "door"),
    "carpet": ("floor",),
    "marble": ("floor", "furniture"),
    "fabric": ("furniture", "clutter"),
    "painted": ("furniture", "clutter"),
    "checker": ("clutter",),
    "poster": ("poster", "clutter"),
}


def procedural_library(variants: int = 4) -> TextureLibrary:
    """A library of procedural textures only (`variants` seeds per kind)."""
    specs = []
    for ki, (kind, cats) in enumerate(_PROC_KINDS.items()):
        for v in range(variants):
            specs.append(TextureSpec(name=f"proc:{kind}{v}", categories=cats, kind=kind,
                                     seed=1000 * ki + v))
    return TextureLibrary(source="procedural", root=None, specs=specs)


def _fbm(size: int, rng: np.random.Generator, beta: float = 2.0, lo: float = 1.0,
         hi: Optional[float] = None) -> np.ndarray:
    """Periodic (tileable) 1/f^beta noise in [0, 1], float32 size x size, band-limited to
    spatial frequencies [lo, hi] cycles per tile."""
    white = rng.standard_normal((size, size)).astype(np.float32)
    f = np.fft.rfft2(white)
    fy = np.fft.fftfreq(size)[:, None] * size
    fx = np.fft.rfftfreq(size)[None, :] * size
    r = np.sqrt(fx * fx + fy * fy)
    amp = np.where(r >= lo, 1.0 / np.maximum(r, 1e-6) ** (beta / 2.0), 0.0)
    if hi is not None:
        amp = amp * np.exp(-(r / hi) ** 2)
    out = np.fft.irfft2(f * amp, s=(size, size)).astype(np.float32)
    out -= out.min()
    out /= max(float(out.max()), 1e-9)
    return out


def _colour(rng: np.random.Generator, lo: float = 0.2, hi: float = 0.9) -> np.ndarray:
    """A random colour with channels in [lo, hi], pulled toward its grey (interiors are
    rarely fully saturated)."""
    c = rng.uniform(lo, hi, 3)
    sat = rng.uniform(0.25, 0.8)
    return (c.mean() + (c - c.mean()) * sat).astype(np.float32)


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    return a[None, None, :] * (1 - t[..., None]) + b[None, None, :] * t[..., None]


def _to_u8(img: np.ndarray) -> np.ndarray:
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


def procedural_texture(kind: str, size: int, rng: np.random.Generator) -> np.ndarray:
    """RGB uint8 size x size tileable texture of the given kind (see `_PROC_KINDS`)."""
    s = size
    yy, xx = np.mgrid[0:s, 0:s].astype(np.float32) / s
    if kind == "plaster":
        base = _colour(rng, 0.6, 0.95)
        n = _fbm(s, rng, 2.2, 2) * 0.6 + _fbm(s, rng, 1.0, 16) * 0.4
        img = base[None, None, :] * (0.85 + 0.25 * n[..., None])
    elif kind == "concrete":
        g = rng.uniform(0.35, 0.7)
        base = np.array([g, g * rng.uniform(0.95, 1.02), g * rng.uniform(0.9, 1.0)], np.float32)
        n = _fbm(s, rng, 2.0, 1) * 0.5 + _fbm(s, rng, 0.5, 30) * 0.5
        specks = (rng.random((s, s)) < 0.01).astype(np.float32)
        specks = cv2.GaussianBlur(specks, (0, 0), 0.8) * 3
        img = base[None, None, :] * (0.7 + 0.5 * n[..., None] - 0.3 * specks[..., None])
    elif kind == "wallpaper":
        a, b = _colour(rng, 0.5, 0.95), _colour(rng, 0.3, 0.9)
        reps = int(rng.integers(4, 12))
        if rng.random() < 0.5:
            t = (np.sin(2 * np.pi * reps * xx) > rng.uniform(-0.5, 0.5)).astype(np.float32)
        else:
            t = 0.5 + 0.5 * np.sin(2 * np.pi * reps * xx) * np.sin(2 * np.pi * reps * yy)
        t = cv2.GaussianBlur(t, (0, 0), 1.0)
        img = _mix(a, b, t) * (0.9 + 0.15 * _fbm(s, rng, 1.0, 20))[..., None]
    elif kind in ("bricks", "tiles"):
        rows = int(rng.integers(4, 9)) if kind == "bricks" else int(rng.integers(2, 6))
        cols = rows // 2 if kind == "bricks" else rows
        cols = max(cols, 1)
        mortar = _colour(rng, 0.5, 0.85) if kind == "bricks" else _colour(rng, 0.3, 0.9)
        base = (np.array([rng.uniform(0.45, 0.75), rng.uniform(0.2, 0.4), rng.uniform(0.12, 0.3)],
                         np.float32) if kind == "bricks" else _colour(rng, 0.3, 0.95))
        r = np.floor(yy * rows).astype(np.int32)
        shift = (r % 2) * 0.5 if kind == "bricks" else 0.0
        cx = (xx * cols + shift) % cols
        c = np.floor(cx).astype(np.int32)
        cell_var = rng.uniform(0.8, 1.15, (rows, cols + 1)).astype(np.float32)
        fx, fy = cx - c, yy * rows - r
        w = 0.06 if kind == "bricks" else 0.03
        line = ((fx < w / 2 * rows / cols) | (fx > 1 - w / 2 * rows / cols) | (fy < w) | (fy > 1 - w))
        n = _fbm(s, rng, 1.0, 8)
        tile = base[None, None, :] * (cell_var[r, c] * (0.85 + 0.3 * n))[..., None]
        img = np.where(line[..., None], mortar[None, None, :] * (0.9 + 0.2 * n[..., None]), tile)
    elif kind == "wood":
        base = np.array([rng.uniform(0.35, 0.75), rng.uniform(0.2, 0.45), rng.uniform(0.08, 0.25)],
                        np.float32)
        warp = _fbm(s, rng, 2.0, 1)
        freq = rng.uniform(10, 30)
        rings = 0.5 + 0.5 * np.sin(2 * np.pi * (freq * yy + 2.0 * warp))
        grain = _fbm(s, rng, 0.5, 40)
        t = 0.75 + 0.2 * rings + 0.15 * grain
        planks = int(rng.integers(1, 5))
        edge = (np.abs(((xx * planks) % 1.0) - 0.5) > 0.49).astype(np.float32)
        img = base[None, None, :] * (t * (1 - 0.4 * edge))[..., None]
    elif kind == "carpet":
        base = _colour(rng, 0.15, 0.7)
        n = _fbm(s, rng, 0.2, 60) * 0.6 + _fbm(s, rng, 2.0, 2) * 0.4
        img = base[None, None, :] * (0.7 + 0.5 * n[..., None])
    elif kind == "marble":
        a, b = _colour(rng, 0.75, 0.98), _colour(rng, 0.2, 0.6)
        turb = _fbm(s, rng, 2.2, 1)
        v = np.abs(np.sin(2 * np.pi * (xx * rng.integers(1, 4) + yy * rng.integers(1, 4) + 3 * turb)))
        t = np.clip(1 - v, 0, 1) ** 6
        img = _mix(a, b, t)
    elif kind == "fabric":
        a, b = _colour(rng, 0.2, 0.9), _colour(rng, 0.2, 0.9)
        reps = int(rng.integers(16, 64))
        weave = 0.5 + 0.25 * (np.sin(2 * np.pi * reps * xx) + np.sin(2 * np.pi * reps * yy))
        stripes = (np.sin(2 * np.pi * int(rng.integers(2, 8)) * xx) > 0.6).astype(np.float32)
        img = _mix(a, b, stripes * 0.8) * (0.8 + 0.3 * weave)[..., None]
    elif kind == "painted":
        base = _colour(rng, 0.15, 0.95)
        n = _fbm(s, rng, 1.5, 4) * 0.5 + _fbm(s, rng, 0.3, 50) * 0.5
        img = base[None, None, :] * (0.88 + 0.2 * n[..., None])
    elif kind == "checker":
        a, b = _colour(rng, 0.05, 0.95), _colour(rng, 0.05, 0.95)
        reps = int(rng.integers(2, 9))
        t = ((np.floor(xx * reps) + np.floor(yy * reps)) % 2).astype(np.float32)
        img = _mix(a, b, t) * (0.9 + 0.2 * _fbm(s, rng, 1.0, 8))[..., None]
    elif kind == "poster":
        img = np.empty((s, s, 3), np.float32)
        img[:] = _colour(rng, 0.3, 1.0)
        canvas = (img * 255).astype(np.uint8)
        for _ in range(int(rng.integers(8, 30))):
            col = tuple(int(c) for c in rng.integers(0, 256, 3))
            shape = rng.integers(0, 3)
            p = rng.integers(0, s, 2)
            if shape == 0:
                cv2.circle(canvas, (int(p[0]), int(p[1])), int(rng.integers(s // 40, s // 4)), col, -1,
                           cv2.LINE_AA)
            elif shape == 1:
                q = rng.integers(0, s, 2)
                cv2.rectangle(canvas, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), col, -1)
            else:
                q = rng.integers(0, s, 2)
                cv2.line(canvas, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), col,
                         int(rng.integers(1, max(2, s // 30))), cv2.LINE_AA)
        img = canvas.astype(np.float32) / 255.0
    else:
        raise ValueError(f"unknown procedural texture kind {kind!r}")
    return _to_u8(np.asarray(img, np.float32))


def texture_env_dir() -> Optional[Path]:
    """The folder named by EDGE_APP_TEXTURES, or None when unset/empty."""
    v = os.environ.get("EDGE_APP_TEXTURES", "")
    return Path(v) if v else None
