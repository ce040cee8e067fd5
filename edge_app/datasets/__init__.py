"""Dataset readers, auto-detected by folder layout: `open_sequence(path)`."""
from __future__ import annotations

from pathlib import Path

from .base import DatasetError, SequenceReader
from .own import OwnSequence, SequenceWriter, write_sequence
from .sevenscenes import SevenScenesSequence

# Order matters: the most specific layouts first.
READERS: list[type[SequenceReader]] = [OwnSequence, SevenScenesSequence]


def _register_optional() -> None:
    """Readers written in their own modules; each is added when its module exists."""
    import importlib
    for mod, cls in (("scannet", "ScanNetSequence"), ("tum", "TumSequence"),
                     ("open3d_layout", "Open3DLayoutSequence")):
        try:
            m = importlib.import_module(f"{__name__}.{mod}")
        except ModuleNotFoundError as e:
            if e.name != f"{__name__}.{mod}":
                raise
            continue
        READERS.insert(1, getattr(m, cls))


_register_optional()


def detect_format(path: str | Path) -> type[SequenceReader]:
    p = Path(path)
    if not p.exists():
        raise DatasetError(f"{p}: no such folder")
    if not p.is_dir():
        raise DatasetError(f"{p}: not a folder")
    for reader in READERS:
        if reader.detect(p):
            return reader
    raise DatasetError(f"{p}: unknown dataset format (known: {', '.join(r.format_name for r in READERS)})")


def open_sequence(path: str | Path) -> SequenceReader:
    """Open a dataset folder with the reader its layout matches."""
    return detect_format(path)(path)


__all__ = ["DatasetError", "SequenceReader", "OwnSequence", "SequenceWriter", "write_sequence",
           "SevenScenesSequence", "READERS", "detect_format", "open_sequence"]
