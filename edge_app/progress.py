"""Progress bars over frames (tqdm), one definition for the CLI and the demo."""
from __future__ import annotations


def frame_bar(iterable, total=None, desc="", disable=False):
    """`iterable` with a tqdm bar counting frames (rate and ETA); imports tqdm only when used."""
    from tqdm import tqdm
    return tqdm(iterable, total=total, desc=desc, unit="frame", disable=disable, dynamic_ncols=True)
