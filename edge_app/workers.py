"""Named background threads: one per kind of job (landmarks with the visual aligner's attempts
on them, geometric relocalisation), so that jobs of a kind run one at a time and in order, and
never queue behind a job of another kind (a geometric attempt takes seconds)."""
from __future__ import annotations

import functools
from concurrent.futures import ThreadPoolExecutor


@functools.lru_cache(maxsize=None)
def worker(name: str) -> ThreadPoolExecutor:
    """The process's single thread for jobs of kind `name`, started on first use."""
    return ThreadPoolExecutor(1, thread_name_prefix=name)
