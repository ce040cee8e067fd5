"""The geometric relocaliser's feature-matching RANSAC in a child process.

Why a process and not the relocalise thread: Open3D's RANSAC is one call that cannot be
stopped (one run took 4.9-6.4 s in the 7-Scenes revisit and went on for seconds after a visual
alignment had made it useless), and it has to run on one thread to be reproducible, which
`open3d.utility.set_max_threads` sets for the whole process: the pipeline's hint renders and
fusion ran on one thread meanwhile (a stored-map render 8.6 -> 11.9 ms). A child process can
be stopped at once, keeps its thread setting to itself, and computes the stored map's FPFH
features (0.7 s for the kitchen) while the session starts. The results are those of the
same call in the parent (tested).

Protocol (pickled over a socket pair, `multiprocessing.connection`): the parent sends
("map", points_n3, normals_n3, config) once; the child answers ("ready", seconds taken) once
the map's features are made, then ("T", map_T_session_44) for each ("ransac", ...) job, or
("error", text). The child ends when the parent closes its end or exits.
"""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
import weakref
from multiprocessing.connection import Connection, Pipe
from pathlib import Path
from typing import Callable, Optional

import numpy as np


class RansacWorkerError(RuntimeError):
    """The child process failed to start, died or sent an error."""


def _stop(proc: subprocess.Popen, conn: Connection) -> None:
    try:
        conn.close()
    except OSError:
        pass
    if proc.poll() is None:
        proc.kill()
        proc.wait()


class RansacWorker:
    """One child process holding one stored map's FPFH features; `ransac` runs a job there."""

    def __init__(self, map_points_n3: np.ndarray, map_normals_n3: np.ndarray, config) -> None:
        self._conn, child = Pipe(duplex=True)
        # the child imports this very edge_app, installed or not
        env = dict(os.environ)
        here = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = os.pathsep.join([here] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "edge_app.ransac_worker", str(child.fileno())],
                pass_fds=(child.fileno(),), stdin=subprocess.DEVNULL, env=env)
        finally:
            child.close()
        self._stop = weakref.finalize(self, _stop, self._proc, self._conn)
        self._lock = threading.Lock()
        self._map_ready = False             # the child has answered "ready"
        # sent from a thread: the send blocks until the child has imported Open3D (about a second)
        msg = ("map", np.asarray(map_points_n3, np.float64), np.asarray(map_normals_n3, np.float64), config)
        self._map_error: Optional[Exception] = None
        self._map_sent = threading.Thread(target=self._send_map, args=(msg,), daemon=True, name="ransac-map")
        self._map_sent.start()

    def _send_map(self, msg) -> None:
        try:
            self._send(msg)
        except RansacWorkerError as e:      # e.g. closed while sending: raised at the first job
            self._map_error = e

    @property
    def alive(self) -> bool:
        return self._stop.alive and self._proc.poll() is None

    @property
    def closed(self) -> bool:
        """Stopped by `close` (or by a `ransac` asked to stop), not died."""
        return not self._stop.alive

    def close(self) -> None:
        """Stop the child now (whatever it is doing)."""
        self._stop()

    def _send(self, msg) -> None:
        try:
            self._conn.send(msg)
        except (OSError, ValueError, TypeError) as e:     # TypeError: closed meanwhile by another thread
            raise RansacWorkerError(f"RANSAC worker process died ({self._exit()}): {e}") from e

    def _exit(self) -> str:
        code = self._proc.poll()
        return "still running" if code is None else f"exit code {code}"

    def _recv(self, stop: Optional[Callable[[], bool]]):
        """The next message; None if `stop()` turned true first (the child is then stopped)."""
        while True:
            try:
                ready = self._conn.poll(0.02)
                if ready:
                    kind, value = self._conn.recv()
                    if kind == "error":
                        raise RansacWorkerError(f"RANSAC worker process failed: {value}")
                    return kind, value
            except (EOFError, OSError) as e:
                raise RansacWorkerError(f"RANSAC worker process died ({self._exit()})") from e
            if stop is not None and stop():
                self.close()
                return None
            if self._proc.poll() is not None:       # no more messages can come
                raise RansacWorkerError(f"RANSAC worker process died ({self._exit()})")

    def ransac(self, src_points_n3, src_fpfh_dn, dist_m: float, seed: int,
               stop: Optional[Callable[[], bool]] = None) -> Optional[np.ndarray]:
        """map_T_session (4x4) from the child's RANSAC on the session's downsampled cloud and
        its FPFH features (33 x N); None if `stop()` turned true first (the child is stopped,
        later calls raise)."""
        with self._lock:
            if not self._map_ready:
                self._map_sent.join()
                if self._map_error is not None:
                    raise self._map_error
                if self._recv(stop) is None:
                    return None
                self._map_ready = True
            self._send(("ransac", np.asarray(src_points_n3, np.float64), np.asarray(src_fpfh_dn, np.float64),
                        float(dist_m), int(seed)))
            r = self._recv(stop)
            return None if r is None else np.asarray(r[1], np.float64)


def _serve(conn: Connection) -> None:
    import signal
    # Ctrl-C at the terminal reaches this process too; the parent decides when it ends
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    import open3d as o3d
    from .relocalise import _cloud, _features, _ransac_one_thread
    o3d.utility.set_max_threads(1)           # this process only: RANSAC draws in a fixed order
    try:
        kind, pts, normals, cfg = conn.recv()
    except (EOFError, OSError):             # closed before the map came (no attempt was needed)
        return
    t0 = time.perf_counter()
    map_down, map_fpfh = _features(_cloud(pts, normals), cfg)
    conn.send(("ready", time.perf_counter() - t0))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):         # the parent closed its end or exited
            return
        try:
            _, pts, fpfh, dist_m, seed = msg
            src = _cloud(pts)
            f = o3d.pipelines.registration.Feature()
            f.data = fpfh
            reply = ("T", _ransac_one_thread(src, map_down, f, map_fpfh, dist_m, cfg, seed))
        except Exception as e:              # reported to the parent, which raises it
            reply = ("error", f"{type(e).__name__}: {e}")
        try:
            conn.send(reply)
        except OSError:                     # the parent is gone
            return


if __name__ == "__main__":
    _serve(Connection(int(sys.argv[1])))
