"""`edge-app` command line. Each subcommand is a thin wrapper over a library call; bad input
ends with a one-line reason on stderr and exit status 2."""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("DEPTHAI_TELEMETRY", "0")

from .progress import frame_bar  # noqa: E402  (tqdm only; after the environment)

REFINE_POSES_METHODS = ("pnp", "epipolar")      # edge_app.source_poses.METHODS (not imported: cv2)
MAP_SCALE_HELP = ("multiply each hinted prediction by its median ratio to the hint, so that a keyframe whose "
                  "source poses put it at the wrong scale comes out at the map's (the session's own map keeps the "
                  "model's own depth, a revisit's stored map takes the scaled one; edge_app.map_scale; not in the "
                  "paper, off by default)")
HINT_MIN_CONF_HELP = ("incremental mode: no hint where the map's weight (confidence) is below this TSDF weight; "
                      "default DESIGN.md's 0.025 (one observation at full confidence); lower gives more pixels a "
                      "hint from fewer observations (README \"A hint that repeats the prediction\")")


def _hint_threshold(text: str) -> float:
    """argparse type of --hint-min-confidence: a TSDF weight in [0, 1]."""
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"a map weight in [0, 1], got {text!r}")
    return v


REFINE_POSES_HELP = ("check each source's pose relative to the keyframe against the images (ORB, epipolar) and, "
                     "where they disagree, refine it: pnp (the default) against the source's own predicted depth, "
                     "or epipolar (rotation and direction from the matches); the keyframes' own poses stay as "
                     "given (edge_app.source_poses)")


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 640x480, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"size must be positive, got {text!r}")
    return w, h


def _view_range(text: str) -> tuple[float, float]:
    """--view-median / --room-view-median: 'LO,HI' metres (`rooms_eval.parse_view_median`)."""
    from .rooms_eval import parse_view_median
    try:
        return parse_view_median(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _room_kind_options(p, prefix: str, rooms: str) -> None:
    """The generator-1.3 options of a room's kind: `--{prefix}view-median LO,HI` and `--{prefix}kitchen`."""
    p.add_argument(f"--{prefix}view-median", type=_view_range, default=None, metavar="LO,HI",
                   help=f"{rooms} whose camera views have a median depth in LO-HI metres (e.g. 0.8,2.0: close range, "
                        "nearer the 7-Scenes kitchen's 1.6-2.2 m); default the generator's 0.6-3.5 m")
    p.add_argument(f"--{prefix}kitchen", action="store_true",
                   help=f"{rooms} with kitchen runs along one or two walls (base cabinets, cluttered worktop, "
                        "splashback, wall cabinets, fridge)")


def _write_json(path: str | None, obj: dict) -> None:
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(obj, indent=1))
        print(f"wrote {path}")


# ---------------------------------------------------------------- data
def cmd_data_info(args) -> int:
    from .datasets import open_sequence
    info = open_sequence(args.path).info()
    if args.json:
        print(json.dumps(info, indent=1))
    else:
        for k, v in info.items():
            print(f"{k:>16}: {v}")
    return 0


def cmd_data_convert(args) -> int:
    from .datasets import SequenceWriter, open_sequence
    from .depth_io import FrameReadError
    seq = open_sequence(args.src)
    bad = []
    with SequenceWriter(args.dst, name=Path(args.src).name, source=f"{seq.format_name}:{args.src}",
                        rgb_ext=".png" if args.png else ".jpg", overwrite=args.overwrite) as w:
        for i in frame_bar(range(len(seq)), desc="convert", disable=args.quiet):
            try:
                w.add(seq.read(i))
            except FrameReadError as e:
                if args.strict:
                    raise
                bad.append(str(e))
        n = w.header["frames"]
    print(f"wrote {n} frames ({seq.format_name} -> own) to {args.dst}")
    for b in bad:
        print(f"skipped unreadable frame: {b}", file=sys.stderr)
    return 0


# ---------------------------------------------------------------- sim
def cmd_sim_scene(args) -> int:
    from sim.scene import generate_scene
    stats = generate_scene(args.out, seed=args.seed, frames=args.frames, size_wh=args.size,
                           textures_dir=args.textures, speed=args.speed, noise=not args.no_noise,
                           progress=not args.quiet, overwrite=args.overwrite, inset_bake=args.inset_bake,
                           view_median_m=args.view_median, kitchen=args.kitchen)
    print(f"rendered {stats['frames']} frames in {stats['seconds']:.1f} s "
          f"({stats['fps_rendered']:.1f} frames/s) to {args.out}")
    _write_json(args.json, stats)
    return 0


def cmd_sim_replay(args) -> int:
    from sim.camera import FaultConfig, SimulatedCamera
    from .datasets import open_sequence
    cam = SimulatedCamera(open_sequence(args.path), rate=args.rate, speed=args.speed,
                          faults=FaultConfig.parse(args.faults or ""), seed=args.seed)
    valid = 0
    for frame in frame_bar(cam, total=len(cam), desc="replay", disable=args.quiet):
        valid += frame.has_valid_pose
    cam.stats["valid_pose"] = valid
    for k, v in cam.stats.items():
        print(f"{k:>20}: {v}")
    _write_json(args.json, cam.stats)
    return 0


# ---------------------------------------------------------------- eval
def cmd_eval_depth(args) -> int:
    from .datasets import open_sequence
    from .evaluate import depth_result_to_json, evaluate_depth, format_depth_table
    if args.picture_frames and not args.picture:
        raise ValueError("--picture-frames names the frames of --picture PNG; give --picture too")
    seq = open_sequence(args.dataset)
    result = evaluate_depth(seq, args.pred, progress=not args.quiet, parts=args.parts)
    print(format_depth_table(result["mean"], title=f"depth: {args.pred} vs {args.dataset}"))
    if args.parts:
        from .error_parts import format_parts
        print()
        print(format_parts(result["parts"], "where the error lies:"))
    if args.picture:
        _depth_picture(seq, args.pred, result["per_frame"], args.picture, args.picture_frames)
    _write_json(args.json, depth_result_to_json(result))
    return 0


def _depth_picture(seq, pred_dir, per_frame: list, out, ids_text) -> None:
    """`eval depth --picture`: the frames named (default: the 4 with the largest Abs Rel)."""
    from .error_parts import error_picture
    from .evaluate import find_predictions, load_prediction
    scored = {f["frame_id"]: f["abs_rel"] for f in per_frame}
    if ids_text:
        try:
            ids = [int(x) for x in ids_text.split(",") if x.strip()]
        except ValueError:
            raise ValueError(f"--picture-frames: comma-separated frame ids, got {ids_text!r}") from None
        missing = [i for i in ids if i not in scored]
        if missing or not ids:
            raise ValueError(f"--picture-frames: {missing or ids_text!r} not among the scored frames "
                             f"({', '.join(map(str, sorted(scored)[:12]))}{' ...' if len(scored) > 12 else ''})")
    else:
        ids = sorted(sorted(scored, key=lambda i: -scored[i])[:4])
    preds = find_predictions(pred_dir)
    index = {fid: i for i, fid in enumerate(seq.frame_ids())}
    rows = []
    for fid in ids:
        f = seq.read(index[fid])
        rows.append((fid, f.rgb_hw3, f.depth_hw, load_prediction(preds[fid])))
    import cv2
    out = Path(out)
    if not cv2.imwrite(str(out), error_picture(rows)):
        raise OSError(f"{out}: could not write the picture (folder missing or not writable, or not a .png/.jpg name)")
    print(f"wrote {out} (frames {', '.join(map(str, ids))}: image | ground truth | prediction | log(pred/gt), "
          "red too far, blue too near)")


def cmd_eval_mesh(args) -> int:
    from .evaluate import format_mesh_table
    from .metrics import mesh_metrics
    for p in (args.pred, args.ref):
        if not Path(p).is_file():
            raise FileNotFoundError(f"{p}: no such mesh file")
    m = mesh_metrics(args.pred, args.ref, n_points=args.points, threshold_m=args.threshold)
    print(format_mesh_table(m))
    _write_json(args.json, m)
    return 0


def cmd_run(args) -> int:
    from .depth_model import DepthModel
    from .map_store import MapStore, validate_name
    from .run import open_source, run_session, timing_table
    validate_name(args.location)
    marker = _marker_config(args)
    model = DepthModel(args.model, args.precision, threads=args.threads)
    source, gt = open_source(args.source, faults=args.faults, seed=args.seed, frames=args.frames)
    sender = None
    if args.serial:
        from .serial_link import ObstacleSender
        sender = ObstacleSender(args.serial, baudrate=args.baud)
    try:
        summary = run_session(source, model, args.mode, args.location, args.out, MapStore(args.maps),
                              ground_truth=None if args.no_metrics else gt,
                              progress=None if args.quiet else frame_bar, hint_band_px=args.hint_band,
                              relocalise=not args.same_world, marker=marker, landmarks=not args.no_landmarks,
                              align_in_line=args.align_in_line, revise_in_line=args.revise_in_line,
                              refine_poses=args.refine_poses, map_scale=args.map_scale,
                              hint_min_confidence=args.hint_min_confidence,
                              on_keyframe=None if sender is None else
                              (lambda kf: sender.update(kf.depth_hw, kf.K_33)))
    finally:
        if sender is not None:
            print(f"serial link {args.serial}: {sender.sent_obstacle} OBSTACLE_DISTANCE, {sender.sent_heartbeat} "
                  f"HEARTBEAT sent, {sender.write_errors} write errors")
            sender.close()
    print(f"{args.mode}: {summary['predicted']} keyframes predicted from {summary['frames']} frames "
          f"({summary['no_pose']} without a valid pose) in {summary['wall_s']:.1f} s; model {summary['model']}")
    print(timing_table(summary))
    if "metrics" in summary:
        from .evaluate import format_depth_table
        print(format_depth_table(summary["metrics"], title="depth against the source's ground truth"))
    if "relocalisation" in summary:
        r = summary["relocalisation"]
        outcome = (f"accepted ({r['method']}) at keyframe {r['keyframes_to_accept']} after {r['wall_s_to_accept']:.1f} s"
                   if r["accepted"] else f"not accepted ({r['last_reason']})")
        print(f"relocalisation: {outcome}; {r['attempts']} attempts, {r['compute_s']:.1f} s of registration")
    if summary["map"]:
        print(f"map saved as location {args.location!r} (generation {summary['map']['generation']}, "
              f"{summary['map']['size_bytes'] / 1e6:.2f} MB); mesh {summary['mesh']}; outputs in {args.out}")
    else:
        print(f"the stored map of {args.location!r} was not changed; mesh (this session's own map, its frame) "
              f"{summary['mesh']}; outputs in {args.out}")
    return 0


def _marker_config(args):
    if args.marker_size is None:
        return None
    from .marker import MarkerConfig, MarkerDetector
    cfg = MarkerConfig(size_m=args.marker_size, dictionary=args.marker_dict, marker_id=args.marker_id)
    MarkerDetector(cfg)             # a bad dictionary or size is refused before the session starts
    return cfg


def cmd_devices(args) -> int:
    from .oak_source import devices_report, format_devices_report
    report = devices_report(timeout_s=args.timeout, probe=not args.no_probe)
    print(json.dumps(report, indent=1) if args.json else format_devices_report(report, args.timeout))
    return 0


def cmd_record(args) -> int:
    from .oak_record import open_record_source, record
    source = open_record_source(args.source, config_path=args.config, device_id=args.device,
                                require_vio=not args.no_vio, calibration=args.calibration)
    summary = record(source, args.out, max_frames=args.frames, duration_s=args.duration,
                     overwrite=args.overwrite, rgb_ext=".png" if args.png else ".jpg")
    print(f"recorded {summary['frames']} frames ({summary['with_pose']} with pose, "
          f"{summary['imu_samples']} IMU samples) in {summary['duration_s']:.1f} s to {summary['out']} "
          f"(stopped by {summary['stopped_by']})")
    _write_json(args.json, summary)
    return 0


def _default_model_dir() -> Path:
    from .depth_model import DEFAULT_MODEL_DIR
    return DEFAULT_MODEL_DIR


def _model_options(p, precision: bool = True) -> None:
    """--model, --precision and --threads: the options of every command that runs the depth model."""
    p.add_argument("--model", default=str(_default_model_dir()), help="model folder (default: the shipped edge model)")
    if precision:
        p.add_argument("--precision", choices=["int8", "fp32"], default="int8")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime CPU threads")


def _data_options(p) -> None:
    """--dataset, or --rooms [SEEDS] with --rooms-dir and --room-frames: one dataset, or unseen
    synthetic rooms rendered by seed (`edge_app.rooms_eval`)."""
    from .rooms_eval import DEFAULT_ROOMS, ROOM_FRAMES
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--dataset", help="a dataset folder with ground-truth depth")
    default = ",".join(map(str, DEFAULT_ROOMS))
    g.add_argument("--rooms", nargs="?", const=default, default=None, metavar="SEEDS",
                   help=f"instead: unseen synthetic rooms, comma-separated seeds (default {default}), rendered "
                        "like validation rooms at the model's input size; one row per room and the mean")
    p.add_argument("--rooms-dir", default=None,
                   help="keep the rendered rooms here and reuse them (default: a temporary folder)")
    p.add_argument("--room-frames", type=int, default=ROOM_FRAMES, help="frames per room")
    _room_kind_options(p, "room-", "rooms")


def _with_rooms(args, run):
    """Call run(seeds, root) with the parsed --rooms seeds and the rooms folder (a temporary one
    unless --rooms-dir)."""
    import tempfile
    from .rooms_eval import parse_seeds
    seeds = parse_seeds(args.rooms)
    if args.rooms_dir:
        return run(seeds, Path(args.rooms_dir))
    with tempfile.TemporaryDirectory(prefix="rooms-") as tmp:
        return run(seeds, Path(tmp))


def _rooms_only(args) -> None:
    """Refuse the rooms' own options with --dataset (they would be ignored silently)."""
    given = [f for f, v in (("--room-view-median", args.room_view_median is not None),
                            ("--room-kitchen", args.room_kitchen)) if v]
    if args.rooms is None and given:
        raise ValueError(f"{' and '.join(given)} set how --rooms are rendered; they take --rooms, not --dataset")


def _log(args):
    return (lambda *a: None) if args.quiet else print


def cmd_eval_model(args) -> int:
    from .datasets import open_sequence
    from .depth_model import DepthModel
    from .model_eval import evaluate_modes, format_modes_table
    model = DepthModel(args.model, args.precision, threads=args.threads)
    not_default = [name for name, given in (("--hint-band", args.hint_band), ("--refine-poses", args.refine_poses),
                                            ("--map-scale", args.map_scale),
                                            ("--hint-min-confidence", args.hint_min_confidence is not None)) if given]
    if args.record and not_default:
        raise ValueError(f"--record stores the default pipeline's figures: leave {' and '.join(not_default)} out")
    if args.rooms is not None:
        if args.record or args.consistency or args.keep or args.frames:
            raise ValueError("--record, --consistency, --keep and --frames take one --dataset, not --rooms "
                             "(--room-frames sets the rooms' length)")
        from .rooms_eval import evaluate_rooms, format_rooms_modes_table
        res = _with_rooms(args, lambda seeds, root: evaluate_rooms(
            model, seeds, root, args.modes.split(","), args.room_frames,
            progress=None if args.quiet else frame_bar, log=_log(args), hint_band_px=args.hint_band,
            refine_poses=args.refine_poses, map_scale=args.map_scale, hint_min_confidence=args.hint_min_confidence,
            view_median_m=args.room_view_median, kitchen=args.room_kitchen))
        print(format_rooms_modes_table(res))
        _write_json(args.json, res)
        return 0
    _rooms_only(args)
    seq = open_sequence(args.dataset)
    results = evaluate_modes(seq, model, args.modes.split(","), progress=None if args.quiet else frame_bar,
                             frames=args.frames, out_dir=args.keep, hint_band_px=args.hint_band,
                             refine_poses=args.refine_poses, map_scale=args.map_scale,
                             hint_min_confidence=args.hint_min_confidence)
    print(format_modes_table(results, title=f"{model.model_id} on {args.dataset}"
                             + (f", hints withheld within {args.hint_band} px of depth edges" if args.hint_band else "")
                             + (f", source poses refined ({args.refine_poses})" if args.refine_poses else "")
                             + (", hinted predictions scaled to the map" if args.map_scale else "")
                             + (f", incremental hints from map weights >= {args.hint_min_confidence:g}"
                                if args.hint_min_confidence is not None else "")))
    if args.refine_poses:
        outcome = lambda r: ", ".join(f"{k} {v}" for k, v in r.get("source_poses", {}).items())
        print("source poses: " + "; ".join(f"{r['mode']}: {outcome(r)}" for r in results))
    if args.map_scale:
        scaled = lambda r: (f"{r['map_scale']['scaled']} scaled, median x{r['map_scale']['median']:.3f} "
                            f"({r['map_scale']['min']:.3f}-{r['map_scale']['max']:.3f})" if "map_scale" in r else "none scaled")
        print("map scale: " + "; ".join(f"{r['mode']}: {scaled(r)}" for r in results if r["mode"] != "no-hint"))
    extra = {}
    if args.consistency:
        from .consistency import check_consistency
        from .model_eval import format_split_table, split_by_keyframes
        cons = check_consistency(seq, n_sources=model.sources, frames=args.frames,
                                 progress=None if args.quiet else frame_bar)
        checked = [r["frame_id"] for r in cons["keyframes"]]
        split = split_by_keyframes(results, {"agreeing": [i for i in checked if i not in cons["flagged"]],
                                             "flagged": cons["flagged"]})
        print(f"\nper part: the keyframes whose images agree with the ground truth and poses, and those "
              f"`eval consistency` flags ({', '.join(map(str, cons['flagged'])) or 'none'}); keyframes it "
              "could not check are left out; scale = mean of the per-keyframe median prediction / ground truth")
        print(format_split_table(split))
        extra = {"consistency": {"flagged": cons["flagged"], "geometry_abs_rel": cons["geometry_abs_rel"],
                                 "split": split}}
    _write_json(args.json, {"model": model.model_id, "dataset": str(args.dataset), "hint_band_px": args.hint_band,
                            "refine_poses": args.refine_poses, "map_scale": args.map_scale,
                            "hint_min_confidence": args.hint_min_confidence, "results": results, **extra})
    if args.record:
        from .model_eval import record_in_manifest
        key = record_in_manifest(args.model, args.record, args.precision, results, str(args.dataset))
        print(f"recorded as metrics.{key} in {Path(args.model) / 'manifest.json'}")
    return 0


def cmd_eval_hints(args) -> int:
    from .datasets import open_sequence
    from .depth_model import DepthModel
    from .hint_probe import format_probe_table, probe_hints
    model = DepthModel(args.model, args.precision, threads=args.threads)
    confs = [float(c) for c in args.confidences.split(",")]
    if args.rooms is not None:
        if args.frames:
            raise ValueError("--frames takes one --dataset, not --rooms (--room-frames sets the rooms' length)")
        if args.flat:
            raise ValueError("--flat takes one --dataset, not --rooms")
        from .rooms_eval import format_rooms_probe_table, probe_rooms
        res = _with_rooms(args, lambda seeds, root: probe_rooms(
            model, seeds, root, args.wrong_scale, confs, args.room_frames,
            progress=None if args.quiet else frame_bar, log=_log(args), pose_scale=args.pose_scale,
            view_median_m=args.room_view_median, kitchen=args.room_kitchen))
        print(format_rooms_probe_table(res))
        _write_json(args.json, res)
        return 0
    _rooms_only(args)
    res = probe_hints(open_sequence(args.dataset), model, args.wrong_scale, confs, frames=args.frames,
                      progress=None if args.quiet else frame_bar, flat=args.flat, pose_scale=args.pose_scale)
    print(format_probe_table(res))
    _write_json(args.json, {"dataset": str(args.dataset), **res})
    return 0


def cmd_eval_int8(args) -> int:
    from .datasets import open_sequence
    from .model_eval import compare_precisions, format_precisions
    res = compare_precisions(open_sequence(args.dataset), args.model, frames=args.frames, threads=args.threads,
                             progress=None if args.quiet else frame_bar)
    print(format_precisions(res))
    _write_json(args.json, {"dataset": str(args.dataset), **res})
    return 0


def cmd_eval_consistency(args) -> int:
    from .consistency import check_consistency, format_consistency_table
    from .datasets import open_sequence
    seq = open_sequence(args.dataset)
    res = check_consistency(seq, n_sources=args.sources, frames=args.frames,
                            progress=None if args.quiet else frame_bar)
    print(format_consistency_table(res))
    out = {"dataset": str(args.dataset), **res}
    if args.pairs:
        import cv2
        from .consistency import format_pairs_table, pairs_image, pairwise_scales
        pairs = pairwise_scales(seq, frames=args.frames, progress=None if args.quiet else frame_bar)
        print("\n" + format_pairs_table(pairs))
        if not cv2.imwrite(str(args.pairs), pairs_image(pairs)):
            raise OSError(f"could not write {args.pairs} (a .png path in a writable folder?)")
        print(f"wrote {args.pairs}")
        out["pairs"] = pairs
    _write_json(args.json, out)
    return 0


def cmd_eval_revisit(args) -> int:
    from .datasets import open_sequence
    from .depth_model import DepthModel
    from .eval_revisit import evaluate_revisits, format_revisits
    seq = open_sequence(args.dataset)
    model = DepthModel(args.model, args.precision, threads=args.threads)
    res = evaluate_revisits(seq, model, split=args.split, trials=args.trials, seed=args.seed,
                            log=_log(args), out_dir=args.keep)
    print(format_revisits(res))
    _write_json(args.json, res)
    return 0


# ---------------------------------------------------------------- maps, fuse, bench
def _store(args):
    from .map_store import MapStore
    return MapStore(args.maps)


def cmd_maps_list(args) -> int:
    rows = _store(args).list()
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    if not rows:
        print(f"no locations in {_store(args).root}")
        return 0
    print(f"{'location':<24}{'blocks':>8}{'MB':>8}{'sessions':>9}  {'updated (UTC)':<26}{'model':<16}status")
    for r in rows:
        mb = f"{r['size_bytes'] / 1e6:.2f}" if r["size_bytes"] else "-"
        print(f"{r['name']:<24}{r['blocks'] if r['blocks'] is not None else '-':>8}{mb:>8}"
              f"{r['sessions'] if r['sessions'] is not None else '-':>9}  {str(r['updated_utc'] or '-'):<26}"
              f"{str(r['model_id'] or '-'):<16}{r['error'] or 'ok'}")
    return 0


def cmd_maps_info(args) -> int:
    info = _store(args).info(args.name)
    if args.json:
        print(json.dumps(info, indent=1, default=str))
    else:
        for k, v in info.items():
            print(f"{k:>20}: {v}")
    return 0


def cmd_maps_export(args) -> int:
    r = _store(args).export(args.name, args.out, colour_by_confidence=not args.no_confidence)
    print(f"wrote {r['path']} ({r['vertices']} vertices, {r['triangles']} triangles)")
    return 0


def cmd_maps_delete(args) -> int:
    r = _store(args).delete(args.name)
    print(f"deleted location {r['name']} ({', '.join(r['files'])})")
    return 0


def cmd_maps_restore(args) -> int:
    r = _store(args).restore_previous(args.name)
    print(f"location {r['name']}: previous generation {r['generation']} is current again"
          + (f"; the replaced file is kept as {r['replaced']}" if r.get("replaced") else ""))
    return 0


def cmd_fuse(args) -> int:
    from .datasets import open_sequence
    from .fuse import fuse_sequence
    from .map_store import MapStore
    from .tsdf_map import TsdfMap
    seq = open_sequence(args.dataset)
    pred_dir = None if args.depth == "gt" else Path(args.depth)
    if pred_dir is not None and not pred_dir.is_dir():
        raise FileNotFoundError(f"{pred_dir}: no such prediction folder (or pass --depth gt)")
    store = MapStore(args.maps)
    extending = store.exists(args.location)
    tsdf_map = store.load(args.location)[0] if extending else TsdfMap()
    before = tsdf_map.num_blocks
    counts = fuse_sequence(seq, tsdf_map, pred_dir, size_wh=args.size, progress=not args.quiet)
    if counts["fused"] == 0:
        raise ValueError(f"{args.dataset}: no frame could be fused ({counts})")
    model_id = "ground-truth" if pred_dir is None else _model_id(pred_dir)
    r = store.save(args.location, tsdf_map, {"frames": counts["fused"], "model_id": model_id,
                                             "world_frame_id": f"{seq.format_name}:{Path(args.dataset).resolve().name}",
                                             "source": str(args.dataset)})
    print(f"{'extended' if extending else 'created'} location {args.location}: fused {counts['fused']} frames "
          f"(skipped {counts['no_pose']} without pose, {counts['no_depth']} without depth); "
          f"blocks {before} -> {tsdf_map.num_blocks}; file {r['size_bytes'] / 1e6:.2f} MB, "
          f"generation {r['generation']}, {r['sessions']} sessions")
    return 0


def _model_id(pred_dir: Path) -> str:
    p = pred_dir / "model.json"
    if p.is_file():
        try:
            return str(json.loads(p.read_text()).get("model_id", "unknown"))
        except json.JSONDecodeError:
            pass
    return "unknown"


def cmd_bench_map(args) -> int:
    from .bench import bench_map, format_bench_map
    from .datasets import open_sequence
    r = bench_map(open_sequence(args.dataset), repeats=args.repeats, progress=not args.quiet)
    return _report(format_bench_map(r), r, args.json)


def _report(text: str, result: dict, json_path) -> int:
    """Print a benchmark's table and write its JSON where asked."""
    from .bench import write_json
    print(text)
    if json_path:
        write_json(json_path, result)
        print(f"wrote {json_path}")
    return 0


def cmd_bench_pipeline(args) -> int:
    from .bench import bench_pipeline, format_bench_pipeline
    from .datasets import open_sequence
    r = bench_pipeline(open_sequence(args.dataset), args.model, repeats=args.repeats, paper_dir=args.paper_model,
                       threads=args.threads, progress=not args.quiet, landmarks=not args.no_landmarks,
                       realtime=args.realtime, refine_poses=args.refine_poses, map_scale=args.map_scale)
    return _report(format_bench_pipeline(r), r, args.json)


# ---------------------------------------------------------------- demo
def cmd_demo(args) -> int:
    from .demo import run_demo
    return run_demo(Path(args.out), seed=args.seed, frames=args.frames, quiet=args.quiet, model_dir=args.model,
                    precision=args.precision)


def _device_error():
    """oak_source.DeviceError without importing depthai unless it is already loaded."""
    mod = sys.modules.get("edge_app.oak_source")
    return mod.DeviceError if mod is not None else ValueError


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="edge-app", description="DoubleTake on the edge: metric depth, "
                                 "TSDF hints and replay tools.")
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND")

    def add(parent, name, fn, help_):
        p = parent.add_parser(name, help=help_, description=help_)
        p.set_defaults(fn=fn)
        p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
        return p

    data = sub.add_parser("data", help="inspect and convert recorded datasets").add_subparsers(
        dest="sub", required=True, metavar="SUBCOMMAND")
    p = add(data, "info", cmd_data_info, "detect a dataset's format and summarise it")
    p.add_argument("path")
    p.add_argument("--json", action="store_true", help="print JSON")
    p = add(data, "convert", cmd_data_convert, "convert any readable dataset to the own recorded format")
    p.add_argument("src")
    p.add_argument("dst")
    p.add_argument("--png", action="store_true", help="lossless PNG colour instead of JPEG q95")
    p.add_argument("--overwrite", action="store_true", help="replace an existing own-format folder")
    p.add_argument("--strict", action="store_true", help="stop at the first unreadable frame")

    sim = sub.add_parser("sim", help="synthetic scenes and the simulated camera").add_subparsers(
        dest="sub", required=True, metavar="SUBCOMMAND")
    p = add(sim, "scene", cmd_sim_scene, "render a procedural room with a handheld camera path")
    p.add_argument("out")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--size", type=_size, default=(640, 480), help="WxH (default 640x480)")
    p.add_argument("--speed", type=float, default=1.0, help="camera speed factor")
    p.add_argument("--textures", default=None, help="texture folder (default: shared permissive set)")
    p.add_argument("--no-noise", action="store_true", help="no sensor noise on colour")
    p.add_argument("--inset-bake", action="store_true",
                   help="light baking off the edges where surfaces meet (generator 1.2; no dark creases)")
    _room_kind_options(p, "", "a room (generator 1.3)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--json", default=None, help="write stats JSON here")
    p = add(sim, "replay", cmd_sim_replay, "replay a dataset through the simulated camera and "
            "print what arrived (use --faults to inject faults)")
    p.add_argument("path")
    p.add_argument("--rate", choices=["fast", "recorded"], default="fast")
    p.add_argument("--speed", type=float, default=1.0, help="playback speed factor (recorded rate)")
    p.add_argument("--faults", default="", help="e.g. drop=0.1,nan_pose=0.05,noise_t=0.01,loss=0.01")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None)

    ev = sub.add_parser("eval", help="score depth maps and meshes").add_subparsers(
        dest="sub", required=True, metavar="SUBCOMMAND")
    p = add(ev, "depth", cmd_eval_depth, "depth metrics of predictions against a dataset's ground truth")
    p.add_argument("--dataset", required=True)
    p.add_argument("--pred", required=True, help="folder of <frame_id>.npy (m) or .png (mm)")
    p.add_argument("--parts", action="store_true",
                   help="also split the error: near depth edges or not, flat or textured image, depth bands, "
                        "without each frame's scale, low-frequency share (edge_app.error_parts)")
    p.add_argument("--picture", default=None, metavar="PNG",
                   help="draw image | ground truth | prediction | log(pred/gt) for some frames")
    p.add_argument("--picture-frames", default=None, metavar="IDS",
                   help="comma-separated frame ids for --picture (default: the 4 with the largest Abs Rel)")
    p.add_argument("--json", default=None)
    p = add(ev, "mesh", cmd_eval_mesh, "accuracy / completion / F-score of a mesh against a reference")
    p.add_argument("--pred", required=True)
    p.add_argument("--ref", required=True)
    p.add_argument("--points", type=int, default=200_000, help="points sampled per mesh")
    p.add_argument("--threshold", type=float, default=0.05, help="precision/recall threshold (m)")
    p.add_argument("--json", default=None)

    p = add(ev, "model", cmd_eval_model, "run the depth model through the pipeline on a dataset with "
            "ground truth (or on unseen synthetic rooms) and score every predicted keyframe, per mode")
    _data_options(p)
    _model_options(p)
    p.add_argument("--modes", default="no-hint,incremental,revisit,offline",
                   help="comma-separated, from no-hint, incremental, revisit (after incremental), offline")
    p.add_argument("--keep", default=None, help="keep each mode's outputs under this folder")
    p.add_argument("--frames", type=int, default=None, help="only the first N frames")
    p.add_argument("--hint-band", type=int, default=0,
                   help="withhold hints within N px of depth edges, as `run --hint-band` (0: the paper's renderer)")
    p.add_argument("--refine-poses", nargs="?", const="pnp", choices=REFINE_POSES_METHODS, default=None,
                   help=REFINE_POSES_HELP)
    p.add_argument("--map-scale", action="store_true", help=MAP_SCALE_HELP)
    p.add_argument("--hint-min-confidence", type=_hint_threshold, default=None, help=HINT_MIN_CONF_HELP)
    p.add_argument("--consistency", action="store_true",
                   help="also score each mode separately over the keyframes whose images agree with the "
                        "ground truth and poses and over those `eval consistency` flags")
    p.add_argument("--json", default=None)
    p.add_argument("--record", default=None, metavar="NAME",
                   help="also write the table into the model folder's manifest as metrics.NAME_PRECISION "
                        "(e.g. 7scenes_dev)")

    p = add(ev, "hints", cmd_eval_hints, "how the depth model responds to hints of known quality: ground "
            "truth, and ground truth too far and too near, each at a low and a high confidence, against no hint")
    _data_options(p)
    _model_options(p)
    p.add_argument("--wrong-scale", type=float, default=1.25, help="the wrong hints are the ground truth times and divided by this")
    p.add_argument("--confidences", default="0.05,0.5", help="comma-separated hint confidences in (0, 1]")
    p.add_argument("--frames", type=int, default=None, help="only the first N frames")
    p.add_argument("--flat", action="store_true",
                   help="also predict with the frame itself as every source (flat matching, no hint): the "
                        "depth the model falls back on where matching says nothing")
    p.add_argument("--pose-scale", type=float, default=None, metavar="F",
                   help="also predict with the sources' baselines F times too long and too short (F > 1), "
                        "without a hint and with the correct one: does a hint overrule matching that poses "
                        "with a scale error mislead (as on the 7-Scenes keyframes `eval consistency` flags)?")
    p.add_argument("--json", default=None)

    p = add(ev, "int8", cmd_eval_int8, "how far the int8 graphs' depth is from the fp32 graphs' on this CPU, "
            "per keyframe of a dataset (int8 kernels differ between CPUs: run it on a new one)")
    p.add_argument("--dataset", required=True, help="a dataset with depth (its keyframes are compared)")
    _model_options(p, precision=False)       # it runs both
    p.add_argument("--frames", type=int, default=None, help="only the first N frames")
    p.add_argument("--json", default=None)

    p = add(ev, "consistency", cmd_eval_consistency, "do the poses, images and ground-truth depth agree? per "
            "keyframe and runtime source, the depth scale at which the images match best (1 where they "
            "agree); flags keyframes where a correct multi-view estimate must differ from the ground truth")
    p.add_argument("--dataset", required=True)
    p.add_argument("--sources", type=int, default=4, help="sources per keyframe (the edge model's 4)")
    p.add_argument("--frames", type=int, default=None, help="only the first N frames")
    p.add_argument("--pairs", default=None, metavar="PNG",
                   help="also compare every pair of keyframes (up to 1.5 m apart): a table and a picture of "
                        "the best depth scale per pair, which shows groups of frames whose poses disagree")
    p.add_argument("--json", default=None)

    p = add(ev, "revisit", cmd_eval_revisit, "first visit on frames before --split builds a map; the rest is "
            "revisited with aligned poses and with randomly moved poses (relocalising first); Abs Rel, "
            "acceptance, alignment error and time per trial")
    p.add_argument("--dataset", required=True)
    p.add_argument("--split", type=int, default=100, help="first frame of the revisit")
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--seed", type=int, default=0, help="seed of the random session transforms")
    _model_options(p)
    p.add_argument("--keep", default=None, help="keep every run's outputs under this folder")
    p.add_argument("--json", default=None)

    p = add(sub, "run", cmd_run, "run a capture session through the pipeline: depth per keyframe, map, mesh, "
            "timings (and metrics where the source has ground truth)")
    p.add_argument("--source", required=True, help="replay:PATH | sim:SEED | oak")
    p.add_argument("--mode", choices=["incremental", "revisit", "offline", "no-hint"], default="incremental")
    p.add_argument("--location", required=True, help="the map's location name")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--maps", default=None, help="maps root (default ~/.local/share/edge-app/maps or $EDGE_APP_MAPS)")
    _model_options(p)
    p.add_argument("--frames", type=int, default=None, help="only the first N frames (sim: frames to render)")
    p.add_argument("--faults", default="", help="simulated-camera faults, e.g. drop=0.05,nan_pose=0.02")
    p.add_argument("--seed", type=int, default=0, help="fault seed")
    p.add_argument("--hint-band", type=int, default=0, help="withhold hints within N px of depth edges")
    p.add_argument("--refine-poses", nargs="?", const="pnp", choices=REFINE_POSES_METHODS, default=None,
                   help=REFINE_POSES_HELP)
    p.add_argument("--map-scale", action="store_true", help=MAP_SCALE_HELP)
    p.add_argument("--hint-min-confidence", type=_hint_threshold, default=None, help=HINT_MIN_CONF_HELP)
    p.add_argument("--same-world", action="store_true",
                   help="revisit: the poses are already in the stored map's world frame (e.g. a replay of the "
                        "sequence that built it): skip relocalisation, hints from the first keyframe")
    p.add_argument("--align-in-line", action="store_true",
                   help="revisit: run the geometric relocalisation attempts and the visual ones (landmarks, "
                        "PnP, the check against the stored map) in the pipeline's thread, before the depth, so "
                        "each lands at the keyframe that started it (reproducible replays; each geometric "
                        "attempt stalls the session, 13-15 s in the 7-Scenes revisit, a visual check 0.3-0.45 "
                        "s); default: in background threads, the visual ones after each keyframe's depth, "
                        "taking effect when done")
    p.add_argument("--revise-in-line", action="store_true",
                   help="revisit: once aligned, predict the keyframes kept from before the alignment again all in "
                        "the keyframe that brought it (0.6-1.1 s there in the 7-Scenes revisit); default: one in "
                        "each following frame that is not a keyframe")
    p.add_argument("--no-landmarks", action="store_true",
                   help="do not triangulate image features into the location's landmarks (13-21 ms per keyframe "
                        "in line, bench pipeline on 7-Scenes, made in the background after each keyframe's "
                        "depth; a revisit then relocalises from geometry alone)")
    p.add_argument("--marker-size", type=float, default=None,
                   help="look for an ArUco marker of this side (m) fixed at the site: recorded in the map on a "
                        "first visit, aligns a revisit as soon as it is seen")
    p.add_argument("--marker-dict", default="DICT_4X4_50", help="ArUco dictionary of the marker")
    p.add_argument("--marker-id", type=int, default=None, help="only this marker id (default: any)")
    p.add_argument("--no-metrics", action="store_true", help="do not score against ground truth")
    p.add_argument("--serial", default=None, help="send MAVLink OBSTACLE_DISTANCE to this pyserial port or URL "
                   "(e.g. /dev/ttyUSB0, loop://)")
    p.add_argument("--baud", type=int, default=115200)

    maps = sub.add_parser("maps", help="the per-location map store").add_subparsers(
        dest="sub", required=True, metavar="SUBCOMMAND")
    maps_help = "maps root (default ~/.local/share/edge-app/maps or $EDGE_APP_MAPS)"
    p = add(maps, "list", cmd_maps_list, "list stored locations")
    p.add_argument("--maps", default=None, help=maps_help)
    p.add_argument("--json", action="store_true")
    p = add(maps, "info", cmd_maps_info, "header of a location's map (checksum verified)")
    p.add_argument("name")
    p.add_argument("--maps", default=None, help=maps_help)
    p.add_argument("--json", action="store_true")
    p = add(maps, "export", cmd_maps_export, "write a location's mesh as PLY (colour = confidence)")
    p.add_argument("name")
    p.add_argument("out")
    p.add_argument("--maps", default=None, help=maps_help)
    p.add_argument("--no-confidence", action="store_true", help="no confidence colours")
    p = add(maps, "delete", cmd_maps_delete, "delete a location and its map files")
    p.add_argument("name")
    p.add_argument("--maps", default=None, help=maps_help)
    p = add(maps, "restore", cmd_maps_restore, "make a location's previous map generation current")
    p.add_argument("name")
    p.add_argument("--maps", default=None, help=maps_help)

    p = add(sub, "fuse", cmd_fuse, "build or extend a location's map from ground-truth or predicted depth")
    p.add_argument("--dataset", required=True)
    p.add_argument("--depth", required=True, help="'gt' or a folder of <frame_id>.npy/.png predictions")
    p.add_argument("--location", required=True)
    p.add_argument("--maps", default=None, help=maps_help)
    p.add_argument("--size", type=_size, default=(256, 192), help="fusion resolution WxH")

    bench = sub.add_parser("bench", help="benchmarks (print figures, write JSON)").add_subparsers(
        dest="sub", required=True, metavar="SUBCOMMAND")
    p = add(bench, "map", cmd_bench_map, "TSDF integrate / render / mesh / save / load timings and sizes")
    p.add_argument("--dataset", required=True)
    p.add_argument("--repeats", type=int, default=3, help="repeats of mesh, save and load")
    p.add_argument("--json", default=None)

    p = add(bench, "pipeline", cmd_bench_pipeline, "incremental-mode timings per stage and per keyframe "
            "(edge int8, edge fp32, optionally a paper-size model), medians over repeated runs")
    p.add_argument("--dataset", required=True)
    p.add_argument("--model", default=str(_default_model_dir()), help="model folder (default: the shipped edge model)")
    p.add_argument("--paper-model", default=None, help="a paper-size model folder for the edge/paper ratio "
                   "(python -m models.package --untrained paper --out DIR)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--no-landmarks", action="store_true", help="without the landmark stage (run's default has it)")
    p.add_argument("--realtime", action="store_true",
                   help="hand frames over at the sequence's own rate, as a live camera does (default: back to back)")
    p.add_argument("--refine-poses", nargs="?", const="pnp", choices=REFINE_POSES_METHODS, default=None,
                   help="also edge int8 with the source poses checked and refined (see run --refine-poses)")
    p.add_argument("--map-scale", action="store_true",
                   help="also edge int8 with the hinted predictions scaled to the map (see run --map-scale)")
    p.add_argument("--json", default=None)

    p = add(sub, "devices", cmd_devices, "list attached OAK devices and the firmware_cfg configuration each would use")
    p.add_argument("--timeout", type=float, default=2.0, help="discovery time limit (s)")
    p.add_argument("--no-probe", action="store_true", help="do not boot free devices to read product name and IMU")
    p.add_argument("--json", action="store_true", help="print JSON")
    p = add(sub, "record", cmd_record, "record colour, VIO poses, K and IMU to the own format (Ctrl-C stops and keeps all)")
    p.add_argument("--source", default="oak", help="oak | replay:PATH (default oak)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--frames", type=int, default=None, help="stop after N frames")
    p.add_argument("--duration", type=float, default=None, help="stop after S seconds")
    p.add_argument("--config", default=None, help="a firmware_cfg TOML instead of the product's own")
    p.add_argument("--device", default=None, help="device id (MxId) when several are attached")
    p.add_argument("--calibration", default=None, help="calibration JSON overriding the device EEPROM")
    p.add_argument("--no-vio", action="store_true", help="record without poses (a unit without IMU)")
    p.add_argument("--png", action="store_true", help="lossless PNG colour instead of JPEG q95")
    p.add_argument("--overwrite", action="store_true", help="replace an existing own-format folder")
    p.add_argument("--json", default=None, help="write the summary JSON here")

    p = add(sub, "demo", cmd_demo, "the demo: a synthetic room replayed without hints, in incremental mode "
            "and, along a second path, in revisit mode; metrics, timings and meshes")
    p.add_argument("--out", default="out/demo")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--frames", type=int, default=240, help="frames per camera path")
    p.add_argument("--model", default=None, help="model folder (default: the shipped edge model)")
    p.add_argument("--precision", choices=["int8", "fp32"], default="int8")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from .alloc import tune_allocator
    tune_allocator()
    from .datasets.base import DatasetError
    from .depth_io import FrameReadError
    from .map_store import MapStoreError
    try:
        return int(args.fn(args) or 0)
    except (DatasetError, FrameReadError, FileNotFoundError, ValueError, KeyError, OSError,
            MapStoreError, _device_error()) as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
        print(f"edge-app: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("edge-app: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
