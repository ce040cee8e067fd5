"""Benchmarks (CLI `edge-app bench ...`): print figures and write JSON. Medians and p95 over
repeated runs, because these machines are noisy; never used as pass/fail unit tests."""
from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path
from typing import Optional

import numpy as np

from .datasets.base import SequenceReader
from .frame import scale_K
from .fuse import FUSE_SIZE_WH, depth_for_fusion
from .machine import format_machine, machine_info
from .tsdf_map import TsdfMap


REVISIT_DEPTH_SCALE = 1.3   # bench map's revisit: depth this much farther than the stored map


def _stats_ms(seconds: list[float]) -> dict:
    a = np.asarray(seconds) * 1000.0
    return {"median_ms": round(float(np.median(a)), 3), "p95_ms": round(float(np.percentile(a, 95)), 3),
            "n": int(len(a))}


def bench_map(seq: SequenceReader, repeats: int = 3, size_wh: tuple[int, int] = FUSE_SIZE_WH,
              progress: bool = True, hint_wh: tuple[int, int] = (128, 96)) -> dict:
    """Integrate every frame's ground truth (timed per frame), render a hint with confidence at
    every frame's pose (at `size_wh`, and at `hint_wh`, the edge model's output size, which is
    what its pipeline renders), extract the mesh, save and reload the map file (`repeats` times
    each); and time a revisit's fusion with conflict decay against the one-pass update."""
    from tqdm import tqdm
    from .map_store import MapStore
    from .pipeline import REVISIT_CONFLICT_DECAY
    frames = []
    for i in tqdm(range(len(seq)), desc="read", unit="frame", disable=not progress):
        f = seq.read(i)
        if f.has_valid_pose and f.depth_hw is not None:
            d, K = depth_for_fusion(f, None, None, size_wh)
            frames.append((d, K, f.world_T_cam))
    if not frames:
        raise ValueError(f"{seq.path}: no frame with a pose and depth to benchmark")
    # Two passes, each on a fresh map: the first ("cold") runs while the process's allocator
    # and caches settle and was up to 2x slower here; the second is the steady state of a
    # long-running pipeline and is what the goals are checked against.
    # Each render is preceded by the culled Open3D ray cast alone for the same frame (the
    # baseline `render` is compared with), so that both see the same machine load.
    passes = []
    for name in ("cold", "steady"):
        t_int, t_ren, t_cast = [], [], []
        m = TsdfMap()
        for d, K, T in tqdm(frames, desc=f"integrate ({name})", unit="frame", disable=not progress):
            t0 = time.perf_counter()
            m.integrate(d, K, T)
            t_int.append(time.perf_counter() - t0)
        for d, K, T in tqdm(frames, desc=f"ray cast alone, render ({name})", unit="frame", disable=not progress):
            t0 = time.perf_counter()
            m.ray_cast_depth(K, T, size_wh)
            t1 = time.perf_counter()
            m.render(K, T, size_wh, min_confidence=0.025)
            t_cast.append(t1 - t0)
            t_ren.append(time.perf_counter() - t1)
        passes.append((t_int, t_ren, t_cast))
    (cold_int, cold_ren, _), (t_int, t_ren, t_cast) = passes
    # a revisit along the same frames into two copies of the map, with conflict decay, its depth
    # 1.3x the stored surfaces (as the model's on 7-Scenes keyframes 131, 183, 193), so that the
    # rays carve through the stored blocks in front: the fusion as shipped, in chunks of blocks,
    # and interleaved with it the same update in one pass over all blocks (the code before
    # 2026-12-18); both copies stay bit-identical (tests/test_tsdf_map.py)
    copies = [TsdfMap.from_arrays(m.config, *m.to_arrays()) for _ in range(2)]
    copies[1].fuse_chunk_blocks = 1 << 30
    t_rev, t_rev_one = [], []
    for d, K, T in tqdm(frames, desc="revisit integrate, conflict decay", unit="frame", disable=not progress):
        for mc, ts in zip(copies, (t_rev, t_rev_one)):
            t0 = time.perf_counter()
            mc.integrate(d * np.float32(REVISIT_DEPTH_SCALE), K, T, conflict_decay=REVISIT_CONFLICT_DECAY)
            ts.append(time.perf_counter() - t0)
    del copies
    t_small = []
    for d, K, T in tqdm(frames, desc=f"render {hint_wh[0]}x{hint_wh[1]}", unit="frame", disable=not progress):
        Ks = scale_K(K, size_wh, hint_wh)
        t0 = time.perf_counter()
        m.render(Ks, T, hint_wh, min_confidence=0.025)
        t_small.append(time.perf_counter() - t0)
    t_mesh, t_save, t_load, t_first = [], [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        store = MapStore(Path(tmp) / "maps")
        for _ in range(repeats):
            t0 = time.perf_counter()
            mesh = m.extract_mesh()
            t_mesh.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            store.save("bench", m, {"model_id": "ground-truth", "frames": len(frames)})
            t_save.append(time.perf_counter() - t0)
            d, K, T = frames[0]
            t0 = time.perf_counter()
            m2, _ = store.load("bench")
            t1 = time.perf_counter()
            m2.render(K, T, size_wh, min_confidence=0.025)
            t_load.append(t1 - t0)
            t_first.append(time.perf_counter() - t0)
        map_bytes = (store.folder("bench") / "map.edt").stat().st_size
        npz = Path(tmp) / "open3d.npz"
        m.vbg.save(str(npz))
        npz_bytes = npz.stat().st_size
    return {
        "machine": machine_info(), "dataset": str(seq.path), "frames": len(frames), "size_wh": list(size_wh),
        "voxel_size_m": m.config.voxel_size_m, "blocks": m.num_blocks, "mesh_triangles": len(mesh.triangles),
        "integrate": _stats_ms(t_int), "render_with_confidence": _stats_ms(t_ren),
        "render_with_confidence_at_hint_size": {**_stats_ms(t_small), "size_wh": list(hint_wh)},
        "open3d_ray_cast_alone": _stats_ms(t_cast),
        "render_vs_ray_cast_alone": round(float(np.median(t_ren) / np.median(t_cast)), 3),
        "revisit_integrate": {**_stats_ms(t_rev), "conflict_decay": REVISIT_CONFLICT_DECAY,
                              "depth_scale": REVISIT_DEPTH_SCALE},
        "revisit_integrate_one_pass": _stats_ms(t_rev_one),
        "revisit_integrate_vs_one_pass": round(float(np.median(t_rev) / np.median(t_rev_one)), 3),
        "cold_first_pass": {"integrate": _stats_ms(cold_int), "render_with_confidence": _stats_ms(cold_ren)},
        "mesh_extraction": _stats_ms(t_mesh), "save": _stats_ms(t_save), "load": _stats_ms(t_load),
        "load_and_first_render": _stats_ms(t_first), "map_file_bytes": int(map_bytes),
        "open3d_npz_bytes": int(npz_bytes), "size_ratio_vs_open3d_npz": round(map_bytes / npz_bytes, 4),
    }


def format_bench_map(r: dict) -> str:
    rows = [("integrate", r["integrate"]),
            (f"revisit integrate (x{r['revisit_integrate']['depth_scale']:g})", r["revisit_integrate"]),
            ("  baseline: in one pass", r["revisit_integrate_one_pass"]),
            ("hint render + confidence", r["render_with_confidence"]),
            (f"  same at {r['render_with_confidence_at_hint_size']['size_wh'][0]}x"
             f"{r['render_with_confidence_at_hint_size']['size_wh'][1]}", r["render_with_confidence_at_hint_size"]),
            ("  baseline: ray cast alone", r["open3d_ray_cast_alone"]),
            ("mesh extraction", r["mesh_extraction"]), ("save map file", r["save"]),
            ("load map file", r["load"]), ("load + first render", r["load_and_first_render"])]
    out = [f"map benchmark: {r['dataset']} ({r['frames']} frames at {r['size_wh'][0]}x{r['size_wh'][1]}, "
           f"{r['blocks']} blocks of 8³ x {r['voxel_size_m'] * 100:.0f} cm)",
           f"{'stage':<26}{'median ms':>10}{'p95 ms':>10}{'n':>6}", "-" * 52]
    out += [f"{name:<26}{s['median_ms']:>10.2f}{s['p95_ms']:>10.2f}{s['n']:>6}" for name, s in rows]
    cold = r["cold_first_pass"]
    out.append(f"(first pass in a fresh process: integrate {cold['integrate']['median_ms']:.2f} ms, "
               f"render {cold['render_with_confidence']['median_ms']:.2f} ms median)")
    out.append(f"revisit integrate in chunks of blocks / in one pass (interleaved): "
               f"{r['revisit_integrate_vs_one_pass']:.3f}")
    out.append(f"render + confidence / culled Open3D ray cast alone (interleaved): "
               f"{r['render_vs_ray_cast_alone']:.3f}")
    out.append(f"map file {r['map_file_bytes'] / 1e6:.2f} MB vs Open3D npz {r['open3d_npz_bytes'] / 1e6:.2f} MB "
               f"(ratio {r['size_ratio_vs_open3d_npz']:.3f})")
    out.append(format_machine(r["machine"]))
    return "\n".join(out)


def write_json(path, obj: dict) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(obj, indent=1))


def _feed(pipe, frames, realtime: bool, bar) -> list[float]:
    """Hand `frames` to `pipe` back to back, or (`realtime`) each no earlier than its
    timestamp after the first, as a live camera would; returns how late each frame was handed
    over (s; 0 when on time): the lag of a pipeline that does not keep up."""
    t0, ts0, lags = time.perf_counter(), frames[0].timestamp_s, []
    for f in frames:
        if realtime:
            wait = t0 + (f.timestamp_s - ts0) - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            lags.append(max(0.0, -wait))
        pipe.process(f)
        bar.update()
    pipe.wait_landmarks()
    return lags


def bench_pipeline(seq: SequenceReader, model_dir, repeats: int = 3, paper_dir=None, threads: int = 2,
                   progress: bool = True, landmarks: bool = True, realtime: bool = False,
                   refine_poses: Optional[str] = None, map_scale: bool = False) -> dict:
    """Incremental mode over the whole sequence `repeats` times per model variant (edge int8,
    edge fp32, and a paper-size model folder when given), frames decoded once beforehand;
    with the landmark stage as `run` has it, in the background after each keyframe's depth, and
    edge int8 once more with the landmarks in line after it (`landmarks=False`: without them), and
    edge int8 with onnxruntime's spinning worker threads (its default, which `DepthModel` turns
    off). Reports per variant the median over repeats of each stage's median and of the
    per-keyframe wall time, and the ratios int8/fp32, landmarks background/in line, without/with
    spinning and edge/paper measured in the same run; the runs of the variants alternate, so a
    machine's slow minute is shared. `realtime`: frames are handed over at the sequence's own
    rate (its timestamps) instead of back to back, so that work done between keyframes, e.g.
    the landmarks, happens while a live pipeline would be waiting for frames; the frames'
    largest lag is reported too. `refine_poses` ("pnp" or "epipolar"): edge int8 once more with
    the source poses checked and refined that way (`edge_app.source_poses`), and its ratio to
    edge int8; `map_scale`: edge int8 once more with the hinted predictions scaled to the map
    (`edge_app.map_scale`), and its ratio."""
    from tqdm import tqdm
    from .depth_model import DepthModel
    from .map_scale import MapScaleConfig
    from .pipeline import DepthPipeline
    from .source_poses import SourcePoseConfig, SourcePoseRefiner
    from .visual_reloc import LandmarkBuilder
    frames, t_dec = [], []
    for i in tqdm(range(len(seq)), desc="decode", unit="frame", disable=not progress):
        t0 = time.perf_counter()
        frames.append(seq.read(i))
        t_dec.append(time.perf_counter() - t0)
    # name, folder, precision, landmarks in the background, onnxruntime threads spinning,
    # the pipeline's other arguments (a fresh set per run: a pose refiner keeps a history)
    plain = lambda: {}
    variants = [("edge-int8", model_dir, "int8", True, False, plain), ("edge-fp32", model_dir, "fp32", True, False, plain),
                ("edge-int8-spinning", model_dir, "int8", True, True, plain)]
    if landmarks:
        variants.append(("edge-int8-lm-after", model_dir, "int8", False, False, plain))
    if refine_poses is not None:
        variants.append((f"edge-int8-poses-{refine_poses}", model_dir, "int8", True, False,
                         lambda: {"pose_refiner": SourcePoseRefiner(SourcePoseConfig(method=refine_poses))}))
    if map_scale:
        variants.append(("edge-int8-map-scale", model_dir, "int8", True, False, lambda: {"map_scale": MapScaleConfig()}))
    if paper_dir is not None:
        variants.append(("paper-fp32", paper_dir, "fp32", True, False, plain))
    if realtime:
        ts = np.array([f.timestamp_s for f in frames])
        if len(frames) < 2 or not np.all(np.isfinite(ts)) or np.any(np.diff(ts) < 0):
            raise ValueError(f"{seq.path}: --realtime needs finite, ordered frame timestamps")
    out = {"machine": machine_info(), "dataset": str(seq.path), "frames": len(frames), "repeats": repeats,
           "threads": threads, "realtime": realtime,
           "decode_per_frame": _stats_ms(t_dec), "variants": {}}
    models = {name: DepthModel(d, prec, threads=threads, spinning=spin) for name, d, prec, _, spin, _ in variants}
    runs: dict = {name: [] for name, *_ in variants}
    lags: dict = {name: [] for name, *_ in variants}
    for r in range(repeats):
        for name, _, _, alongside, _, extra in variants:
            if name == "paper-fp32" and r:
                continue                                    # one run: it is 15x slower
            pipe = DepthPipeline(models[name], "incremental", landmarks=LandmarkBuilder() if landmarks else None,
                                 landmarks_alongside=alongside, **extra())
            with tqdm(total=len(frames), desc=f"{name} run {r + 1}", unit="frame", disable=not progress) as bar:
                lags[name] += _feed(pipe, frames, realtime, bar)
            runs[name].append(pipe.stats.summary())
    for name, rs in runs.items():
        stages = sorted({k for s in rs for k in s["stages_ms"]})
        out["variants"][name] = {
            "model_id": models[name].model_id, "keyframes": rs[0]["predicted"], "runs": len(rs),
            "per_keyframe_ms": float(np.median([s["per_keyframe_ms"]["median"] for s in rs])),
            "per_keyframe_p95_ms": float(np.median([s["per_keyframe_ms"]["p95"] for s in rs])),
            "stages_ms": {k: float(np.median([s["stages_ms"][k]["median"] for s in rs if k in s["stages_ms"]]))
                          for k in stages}}
        if realtime:
            out["variants"][name]["max_frame_lag_ms"] = round(1000 * max(lags[name]), 1)
    v = out["variants"]
    out["int8_over_fp32"] = round(v["edge-int8"]["per_keyframe_ms"] / v["edge-fp32"]["per_keyframe_ms"], 3)
    out["int8_over_int8_spinning"] = round(v["edge-int8"]["per_keyframe_ms"] / v["edge-int8-spinning"]["per_keyframe_ms"], 3)
    if "edge-int8-lm-after" in v:
        out["landmarks_background_over_inline"] = round(v["edge-int8"]["per_keyframe_ms"]
                                                        / v["edge-int8-lm-after"]["per_keyframe_ms"], 3)
    if refine_poses is not None:
        out["poses_refined_over_given"] = round(v[f"edge-int8-poses-{refine_poses}"]["per_keyframe_ms"]
                                                / v["edge-int8"]["per_keyframe_ms"], 3)
    if map_scale:
        out["map_scale_over_plain"] = round(v["edge-int8-map-scale"]["per_keyframe_ms"]
                                            / v["edge-int8"]["per_keyframe_ms"], 3)
    if "paper-fp32" in v:
        out["edge_int8_over_paper_fp32"] = round(v["edge-int8"]["per_keyframe_ms"] / v["paper-fp32"]["per_keyframe_ms"], 4)
    return out


def format_bench_pipeline(r: dict) -> str:
    names = list(r["variants"])
    w = max(13, max(len(n) for n in names) + 2)
    stages = ["keyframe", "source_poses", "encoder", "hint_render", "predict", "map_scale", "fusion", "landmarks"]
    head = f"{'stage (median ms)':20s}" + "".join(f"{n:>{w}s}" for n in names)
    lines = [f"pipeline benchmark: incremental mode on {r['dataset']} ({r['frames']} frames "
             f"{'at their own rate' if r.get('realtime') else 'back to back'}, "
             f"{r['threads']} threads, median over {r['repeats']} runs)", head, "-" * len(head)]
    rows = [(s, lambda v, s=s: v["stages_ms"].get(s, float("nan"))) for s in stages]
    rows += [("per keyframe (wall)", lambda v: v["per_keyframe_ms"]), ("per keyframe p95", lambda v: v["per_keyframe_p95_ms"])]
    if r.get("realtime"):
        rows.append(("largest frame lag", lambda v: v["max_frame_lag_ms"]))
    for label, get in rows:
        lines.append(f"{label:20s}" + "".join(f"{get(r['variants'][n]):{w}.2f}" for n in names))
    lines.append(f"decode per frame (not per keyframe): {r['decode_per_frame']['median_ms']:.1f} ms median")
    if "landmarks_background_over_inline" in r:
        lines.append("landmarks in the background / in line after the depth (edge int8): "
                     f"{r['landmarks_background_over_inline']:.2f}")
    if "poses_refined_over_given" in r:
        lines.append(f"source poses refined / as given (edge int8): {r['poses_refined_over_given']:.2f}")
    if "map_scale_over_plain" in r:
        lines.append(f"scaled to the map / not (edge int8): {r['map_scale_over_plain']:.2f}")
    lines.append(f"onnxruntime threads not spinning / spinning (edge int8): {r['int8_over_int8_spinning']:.2f}")
    lines.append(f"int8 / fp32 per keyframe: {r['int8_over_fp32']:.2f}" +
                 (f"; edge int8 / paper-size fp32: {r['edge_int8_over_paper_fp32']:.3f}"
                  if "edge_int8_over_paper_fp32" in r else ""))
    lines.append(format_machine(r["machine"]))
    return "\n".join(lines)
