"""Training data and the trainer: source choice, consistent flips, the hint mix, a real (tiny)
training run that reaches the hint stage, logs validation and resumes from its checkpoint."""
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="torch is the `train` extra; `make test` installs it")

from edge_app.geometry import warp_depth  # noqa: E402
from edge_app.keyframes import pose_distance  # noqa: E402
from models.data import FLIP_44, HINT_FULL, HINT_NONE, HINT_PARTIAL, TrainSet, build_samples, load_sequence  # noqa: E402


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    """Three small rendered rooms at the edge input size: two for training, one for validation."""
    from sim.scene import generate_scene
    root = tmp_path_factory.mktemp("synth")
    for seed in (1000, 1001, 9000):
        generate_scene(root / f"scene_{seed:05d}", seed=seed, frames=14, size_wh=(256, 192), fps=10,
                       progress=False)
    (root / "splits.json").write_text(json.dumps({"train": [1000, 1001], "val": [9000]}))
    return root


def test_samples_use_past_keyframes_only(synth_root):
    seq = load_sequence(synth_root / "scene_01000")
    assert seq.rgb.shape[1:] == (192, 256, 3) and seq.depth.shape[1:] == (96, 128)
    samples = build_samples(seq, 4)
    assert samples
    for i, src in samples:
        assert len(src) == 4 and all(j < i for j in src)
    # the best source of each sample is never closer than a non-chosen earlier keyframe by penalty
    i, src = samples[-1]
    assert pose_distance(seq.poses[i], seq.poses[src[0]])[0] > 0


def test_flip_keeps_geometry_consistent(synth_root):
    """A flipped sample's source depth, warped into the current camera with the flipped K and
    poses, matches the flipped current depth as well as the unflipped pair does."""
    seq = load_sequence(synth_root / "scene_01000")
    ds = TrainSet([seq], 4, augment=True, seed=3)
    errs = {}
    for k in range(len(ds)):
        s = ds[k]
        K = s["K_out"].numpy().astype(np.float64)
        T_cur, T_src = s["world_T_cur"].numpy().astype(np.float64), s["world_T_src"].numpy()[0].astype(np.float64)
        flipped = bool(np.isclose(T_cur[0, 1], -seq.poses[ds.items[k][1]][0, 1]) and
                       not np.allclose(T_cur, seq.poses[ds.items[k][1]], atol=1e-6))
        gt, src_gt = s["gt"][0].numpy(), s["src_gt"][0, 0].numpy()
        warped = warp_depth(src_gt, K, T_src, K, T_cur, (gt.shape[1], gt.shape[0]))
        m = (warped > 0) & (gt > 0)
        errs.setdefault(flipped, []).append(np.median(np.abs(warped[m] - gt[m])))
    assert set(errs) == {True, False}
    assert np.median(errs[True]) < 0.02 and np.median(errs[False]) < 0.02
    # the mirrored pose is still a rigid transform
    T = FLIP_44 @ seq.poses[5] @ FLIP_44
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3)) and np.isclose(np.linalg.det(T[:3, :3]), 1)


def test_scale_augment_scales_the_whole_world_and_keeps_it_consistent(synth_root, tmp_path):
    """--scale-augment: the same sample as without it (same images, jitter and flip), with its
    depths, hint and camera positions all times one factor s in the range; the scaled source
    depth still warps onto the scaled current depth."""
    seq = load_sequence(synth_root / "scene_01000")
    N, h, w = seq.depth.shape
    seq.hints = {HINT_FULL: (np.full((N, h, w), 2, np.float16), np.full((N, h, w), 0.5, np.float16))}
    plain = TrainSet([seq], 4, augment=True, seed=5, hint_mix=(0.5, 0.5, 0.0))
    scaled = TrainSet([seq], 4, augment=True, seed=5, hint_mix=(0.5, 0.5, 0.0), scale_range=(0.5, 2.0))
    factors = []
    for k in range(len(plain)):
        a, b = plain[k], scaled[k]
        assert torch.equal(a["cur_rgb"], b["cur_rgb"]) and torch.equal(a["src_rgb"], b["src_rgb"])
        assert a["hint_kind"] == b["hint_kind"]
        m = a["gt"] > 0
        s = float((b["gt"][m] / a["gt"][m]).median())
        assert 0.5 <= s <= 2.0
        assert torch.allclose(b["gt"], a["gt"] * s, rtol=1e-5)
        assert torch.allclose(b["src_gt"], a["src_gt"] * s, rtol=1e-5)
        assert torch.allclose(b["hint_depth"], a["hint_depth"] * s, rtol=1e-5)
        assert torch.equal(b["hint_conf"], a["hint_conf"])
        assert torch.allclose(b["world_T_src"][..., :3, 3], a["world_T_src"][..., :3, 3] * s, rtol=1e-5, atol=1e-6)
        assert torch.equal(b["world_T_cur"][:3, :3], a["world_T_cur"][:3, :3])
        K = b["K_out"].numpy().astype(np.float64)
        gt, src_gt = b["gt"][0].numpy(), b["src_gt"][0, 0].numpy()
        warped = warp_depth(src_gt, K, b["world_T_src"].numpy()[0].astype(np.float64), K,
                            b["world_T_cur"].numpy().astype(np.float64), (gt.shape[1], gt.shape[0]))
        both = (warped > 0) & (gt > 0)
        assert np.median(np.abs(warped[both] - gt[both]) / gt[both]) < 0.01
        factors.append(s)
    assert max(factors) / min(factors) > 1.5          # the factor varies from sample to sample
    with pytest.raises(ValueError, match="scale_range"):
        TrainSet([seq], 4, scale_range=(1.2, 0.8))
    from models.train import main
    for bad in ("1.2,0.8", "0.8", "0,1", "a,b"):
        with pytest.raises(SystemExit, match="--scale-augment"):
            main(["--data", str(synth_root), "--out", str(tmp_path / "run"), "--scale-augment", bad])


def test_pose_noise_moves_only_the_source_poses_the_network_sees(synth_root, tmp_path):
    """--pose-noise: the network gets perturbed source poses ("world_T_src_in", rigid, off by
    about the asked rotation and translation); everything else, the true poses the losses use
    included, is the sample without it; no noise without augmentation (validation, hints)."""
    seq = load_sequence(synth_root / "scene_01000")
    plain = TrainSet([seq], 4, augment=True, seed=5)
    noisy = TrainSet([seq], 4, augment=True, seed=5, pose_noise=(2.0, 0.03))
    angles, shifts = [], []
    for k in range(len(plain)):
        a, b = plain[k], noisy[k]
        assert "world_T_src_in" not in a
        for key in ("cur_rgb", "src_rgb", "world_T_cur", "world_T_src", "gt", "src_gt", "hint_depth"):
            assert torch.equal(a[key], b[key]), key
        for T_in, T in zip(b["world_T_src_in"].numpy().astype(np.float64), b["world_T_src"].numpy().astype(np.float64)):
            d = np.linalg.inv(T) @ T_in
            assert np.allclose(d[:3, :3] @ d[:3, :3].T, np.eye(3), atol=1e-5)
            angles.append(np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1))))
            shifts.append(np.linalg.norm(d[:3, 3]))
    # the size of a 3-D normal with per-axis sigma u * s, u uniform in [0, 1) per sample
    rng = np.random.default_rng(0)
    ref = np.median(np.linalg.norm(rng.normal(size=(100000, 3)), axis=1) * rng.uniform(size=100000))
    assert 0.6 * ref * 2.0 < np.median(angles) < 1.4 * ref * 2.0
    assert 0.6 * ref * 0.03 < np.median(shifts) < 1.4 * ref * 0.03
    assert max(angles) / min(angles) > 5          # from near-exact to poor poses
    assert "world_T_src_in" not in TrainSet([seq], 4, augment=False, pose_noise=(2.0, 0.03))[0]
    with pytest.raises(ValueError, match="pose_noise"):
        TrainSet([seq], 4, pose_noise=(-1.0, 0.0))
    from models.train import main
    for bad in ("1", "a,b", "-1,0.01"):
        with pytest.raises(SystemExit, match="--pose-noise"):
            main(["--data", str(synth_root), "--out", str(tmp_path / "run"), f"--pose-noise={bad}"])


def test_baseline_noise_scales_the_hinted_samples_baselines_so_matching_agrees_with_scaled_depth(synth_root, tmp_path):
    """--baseline-noise: on about its share of the hinted samples (none without a hint, none
    without augmentation), the source poses the network sees keep their orientations and have
    their positions relative to the current camera times one factor in [1/max, max]; the
    source depth times that factor then warps onto the current depth times it, i.e. the cost
    volume agrees with a scaled world; the true poses and everything else are unchanged."""
    seq = load_sequence(synth_root / "scene_01000")
    N, h, w = seq.depth.shape
    seq.hints = {HINT_FULL: (np.full((N, h, w), 2, np.float16), np.full((N, h, w), 0.5, np.float16))}
    mix = (0.4, 0.6, 0.0)
    plain = TrainSet([seq], 4, augment=True, seed=7, hint_mix=mix)
    noisy = TrainSet([seq], 4, augment=True, seed=7, hint_mix=mix, baseline_noise=(0.5, 1.4))
    factors, hinted, errs = [], 0, []
    for e, k in [(e, k) for e in range(6) for k in range(len(plain))]:
        plain.epoch = noisy.epoch = e
        a, b = plain[k], noisy[k]
        for key in ("cur_rgb", "src_rgb", "world_T_cur", "world_T_src", "gt", "src_gt", "hint_depth", "hint_kind"):
            assert torch.equal(a[key], b[key]) if torch.is_tensor(a[key]) else a[key] == b[key], key
        hinted += b["hint_kind"] != HINT_NONE
        if torch.equal(b["world_T_src_in"], b["world_T_src"]):
            continue
        assert b["hint_kind"] != HINT_NONE
        T_cur = b["world_T_cur"].numpy().astype(np.float64)
        rel = np.linalg.inv(T_cur) @ b["world_T_src"].numpy().astype(np.float64)
        rel_in = np.linalg.inv(T_cur) @ b["world_T_src_in"].numpy().astype(np.float64)
        assert np.allclose(rel[:, :3, :3], rel_in[:, :3, :3], atol=1e-5)
        moved = np.linalg.norm(rel[:, :3, 3], axis=1) > 0.02
        f = np.linalg.norm(rel_in[moved, :3, 3], axis=1) / np.linalg.norm(rel[moved, :3, 3], axis=1)
        assert np.allclose(f, f[0], rtol=1e-3) and 1 / 1.4 - 1e-3 < f[0] < 1.4 + 1e-3
        assert np.allclose(rel_in[moved, :3, 3], f[0] * rel[moved, :3, 3], atol=1e-4)
        factors.append(f[0])
        K = b["K_out"].numpy().astype(np.float64)
        gt, src_gt = b["gt"][0].numpy(), b["src_gt"][int(np.argmax(moved)), 0].numpy()
        T_in = b["world_T_src_in"].numpy()[int(np.argmax(moved))].astype(np.float64)
        warped = warp_depth(src_gt * f[0], K, T_in, K, T_cur, (gt.shape[1], gt.shape[0]))
        m = (warped > 0) & (gt > 0)
        errs.append(np.median(np.abs(warped[m] - f[0] * gt[m])))
    assert 0.3 * hinted < len(factors) < 0.7 * hinted, (len(factors), hinted)
    assert min(factors) < 0.9 and max(factors) > 1.1
    assert np.median(errs) < 0.02
    assert all("world_T_src_in" not in TrainSet([seq], 4, augment=False, hint_mix=mix, baseline_noise=(1.0, 1.4))[k]
               for k in range(5))
    # scaled and unscaled samples collate into one batch
    batch = torch.utils.data.default_collate([noisy[k] for k in range(len(noisy))])
    assert batch["world_T_src_in"].shape == batch["world_T_src"].shape
    for bad in ((1.5, 1.4), (0.5, 0.9)):
        with pytest.raises(ValueError, match="baseline_noise"):
            TrainSet([seq], 4, baseline_noise=bad)
    from models.train import main
    for bad in ("0.5", "a,b", "2,1.4", "0.5,0.5"):
        with pytest.raises(SystemExit, match="--baseline-noise"):
            main(["--data", str(synth_root), "--out", str(tmp_path / "run"), f"--baseline-noise={bad}"])


def test_hint_mix_and_missing_hints(synth_root):
    seq = load_sequence(synth_root / "scene_01001")
    ds = TrainSet([seq], 4, augment=False, hint_mix=(0.0, 0.5, 0.5))
    assert all(ds[k]["hint_kind"] == HINT_NONE for k in range(5))      # no hints attached yet
    N, h, w = seq.depth.shape
    seq.hints = {HINT_FULL: (np.ones((N, h, w), np.float16), np.full((N, h, w), 0.5, np.float16)),
                 HINT_PARTIAL: (np.full((N, h, w), 2, np.float16), np.full((N, h, w), 0.25, np.float16))}
    kinds = [ds[k]["hint_kind"] for k in range(len(ds))]
    assert set(kinds) == {HINT_FULL, HINT_PARTIAL}
    for k in range(len(ds)):
        s = ds[k]
        want = 1.0 if s["hint_kind"] == HINT_FULL else 2.0
        assert float(s["hint_depth"].mean()) == want


def test_truth_hints_are_as_wrong_as_their_confidence_says():
    """`truth_hint`: ground truth where the rendered hint has pixels, with their confidences,
    and an error (log std) near 0.3 at confidence 0 and 0.02 at 0.5 and above."""
    from models.data import truth_hint
    gt = np.full((8, 10), 2.0, np.float32)
    gt[0, 0] = 0.0                                        # no ground truth: no hint either
    hd = np.ones_like(gt)
    hd[7, 9] = 0.0                                        # no rendered hint: none
    hc = np.zeros_like(gt)
    hc[:, 5:] = 0.8
    rng = np.random.default_rng(0)
    logs = []
    for _ in range(400):
        d, c = truth_hint(rng, gt, hd, hc)
        assert d[0, 0] == 0 and d[7, 9] == 0 and c[7, 9] == 0 and (d[1:7] > 0).all()
        assert np.array_equal(c[1:7], hc[1:7])
        logs.append(np.log(d[3] / gt[3]))
    logs = np.array(logs)
    low, high = logs[:, :5].std(), logs[:, 5:].std()
    assert 0.25 < low < 0.37 and 0.015 < high < 0.03, (low, high)


def test_training_run_hint_stage_validation_and_resume(synth_root, tmp_path):
    from models.train import main
    out = tmp_path / "run"
    args = ["--data", str(synth_root), "--out", str(out), "--batch", "2", "--hint-from", "1",
            "--val-every", "2", "--val-samples", "4", "--log-every", "1", "--threads", "2"]
    assert main(args + ["--steps", "2"]) == 0
    ck = torch.load(out / "last.pt", weights_only=False)
    assert ck["state"]["step"] == 2 and ck["state"]["hints"] == 1
    hints = sorted((out / "hints_step1").glob("*.npz"))
    assert [p.stem for p in hints] == ["scene_01000", "scene_01001", "scene_09000"]
    z = np.load(hints[0])
    assert z["full_d"].shape == (14, 96, 128) and (z["full_d"] > 0).mean() > 0.3
    # the partial hint of a frame only sees the frames before it: the first frame has none
    assert not z["part_d"][0].any() and (z["part_c"][z["part_d"] > 0] >= 0.025).all()
    val = [json.loads(x) for x in (out / "val.jsonl").read_text().splitlines()]
    assert val[-1]["step"] == 2 and {"no_hint", "hint"} <= set(val[-1])
    assert 0 < val[-1]["no_hint"]["abs_rel"] < 10
    from models.hint_response import layers_from_state_dict, summary
    assert val[-1]["hint_mlp"] == summary(layers_from_state_dict(ck["net"]))      # this network's Hint MLP
    w_before = ck["net"]["heads.3.weight"].clone()
    assert main(args + ["--steps", "3"]) == 0                 # resumes, does not start over
    ck2 = torch.load(out / "last.pt", weights_only=False)
    assert ck2["state"]["step"] == 3 and ck2["state"]["samples_seen"] == 6
    assert not torch.equal(ck2["net"]["heads.3.weight"], w_before)
    log = (out / "train.log").read_text()
    assert "resumed" in log and "samples/s" in log and "ETA" in log


def test_sigterm_ends_the_chunk_with_a_checkpoint(synth_root, tmp_path):
    """Stopping a run (Ctrl-C, SIGTERM) keeps the steps trained since the last periodic
    checkpoint: the step in hand finishes, last.pt is written, the exit code says which signal."""
    import signal
    import subprocess
    import sys
    import time
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "models.train", "--data", str(synth_root), "--out", str(out), "--batch", "2",
           "--steps", "100000", "--val-every", "100000", "--log-every", "1", "--ckpt-minutes", "1000",
           "--threads", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        t0 = time.time()
        while not (out / "train.log").is_file() or "step 2/" not in (out / "train.log").read_text():
            assert proc.poll() is None, proc.stdout.read()
            assert time.time() - t0 < 240, "no training step within 240 s"
            time.sleep(0.2)
        assert not (out / "last.pt").exists()          # nothing saved yet: the periodic one is far off
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=120)
    finally:
        proc.kill()
    log = (out / "train.log").read_text()
    assert rc == 128 + signal.SIGTERM, log
    assert "SIGTERM: stopping after this step" in log and "(stopped)" in log
    ck = torch.load(out / "last.pt", weights_only=False)
    assert ck["state"]["step"] >= 2 and ck["state"]["samples_seen"] == 2 * ck["state"]["step"]


def test_freeze_norms_keeps_the_batchnorm_statistics_through_training_and_validation(synth_root, tmp_path):
    """`--freeze-norms`: the weights train but every BatchNorm's running statistics stay as they
    were, also after a validation in between (which must not put the norms back in train mode);
    without it the same steps move them."""
    from models.train import main
    out = tmp_path / "run"
    base = ["--data", str(synth_root), "--out", str(out), "--batch", "2", "--val-samples", "2",
            "--log-every", "1", "--threads", "2"]
    stats = lambda net: {k: v.clone() for k, v in net.items() if "running_" in k}   # noqa: E731
    assert main(base + ["--steps", "2", "--val-every", "100"]) == 0
    first = torch.load(out / "last.pt", weights_only=False)["net"]
    assert main(base + ["--steps", "3", "--val-every", "100"]) == 0
    plain = torch.load(out / "last.pt", weights_only=False)["net"]
    assert any(not torch.equal(v, plain[k]) for k, v in stats(first).items())       # the control moves
    assert main(base + ["--steps", "6", "--val-every", "4", "--freeze-norms"]) == 0
    frozen = torch.load(out / "last.pt", weights_only=False)
    assert frozen["state"]["step"] == 6
    assert all(torch.equal(v, frozen["net"][k]) for k, v in stats(plain).items())
    assert not torch.equal(plain["heads.3.weight"], frozen["net"]["heads.3.weight"])
    assert not torch.equal(plain["image.stages.0.n1.weight"], frozen["net"]["image.stages.0.n1.weight"])


def test_ema_keeps_a_moving_average_that_is_scored_resumed_and_packaged(synth_root, tmp_path):
    """`--ema D`: the first step copies the network, each later one moves the average 1 - D of
    the way to the trained weights (buffers too), across a resume; validation scores both, and
    `models.package --weights ema` ships the average."""
    from models.package import main as package, run_network
    from models.train import main
    out = tmp_path / "run"
    base = ["--data", str(synth_root), "--out", str(out), "--batch", "2", "--val-samples", "2",
            "--log-every", "1", "--threads", "2"]
    assert main(base + ["--steps", "1", "--val-every", "100", "--ema", "0.75"]) == 0
    ck1 = torch.load(out / "last.pt", weights_only=False)
    assert all(torch.equal(ck1["ema"]["module." + k], v) for k, v in ck1["net"].items())
    assert main(base + ["--steps", "2", "--val-every", "2", "--ema", "0.75"]) == 0
    ck2 = torch.load(out / "last.pt", weights_only=False)
    assert ck2["state"]["ema_from"] == 1 and ck2["ema_decay"] == 0.75
    floats = [k for k, v in ck2["net"].items() if v.is_floating_point()]
    assert any(k.endswith("running_mean") for k in floats)
    for k in floats:
        want = 0.75 * ck1["net"][k] + 0.25 * ck2["net"][k]
        assert torch.allclose(ck2["ema"]["module." + k], want, atol=1e-6), k
    assert not torch.equal(ck2["ema"]["module.heads.3.weight"], ck2["net"]["heads.3.weight"])
    rec = [json.loads(x) for x in (out / "val.jsonl").read_text().splitlines()][-1]
    assert rec["step"] == 2 and rec["ema_from"] == 1 and {"no_hint", "ema_no_hint"} <= set(rec)
    assert rec["ema_no_hint"]["abs_rel"] != rec["no_hint"]["abs_rel"]      # another network was scored
    net, _ = run_network(out, "ema")
    assert all(torch.equal(v, ck2["ema"]["module." + k]) for k, v in net.state_dict().items())
    assert package(["--run", str(out), "--data", str(synth_root), "--out", str(tmp_path / "m"), "--weights", "ema",
                    "--calib-scenes", "1", "--calib-samples", "2"]) == 0
    manifest = json.loads((tmp_path / "m" / "manifest.json").read_text())
    assert manifest["training"]["weights"] == {"ema_decay": 0.75, "ema_from_step": 1}
    with pytest.raises(SystemExit, match="--ema"):
        main(base + ["--steps", "3", "--ema", "1.0"])
    with pytest.raises(SystemExit, match="--weights ema needs --run"):
        package(["--untrained", "edge", "--data", str(synth_root), "--out", str(tmp_path / "u"), "--weights", "ema"])
    assert main(base + ["--steps", "3", "--val-every", "100"]) == 0      # without --ema: dropped, said so
    assert "no longer kept" in (out / "train.log").read_text()
    with pytest.raises(SystemExit, match="no weight average"):
        run_network(out, "ema")


def test_hint_mlp_fine_tune_moves_only_the_hint_mlp(synth_root, tmp_path):
    """`--train-only hint-mlp` continues a run with every weight but the Hint MLP's frozen, scores
    its starting point first, samples only hinted sequences, and logs the keep term."""
    from models.train import main
    out = tmp_path / "run"
    base = ["--data", str(synth_root), "--out", str(out), "--batch", "2", "--hint-from", "1",
            "--val-every", "100", "--val-samples", "2", "--log-every", "1", "--threads", "2"]
    assert main(base + ["--steps", "2"]) == 0
    before = torch.load(out / "last.pt", weights_only=False)["net"]
    assert main(base + ["--steps", "5", "--train-only", "hint-mlp", "--lr", "1e-2", "--hint-mix", "0,1,1"]) == 0
    after = torch.load(out / "last.pt", weights_only=False)
    moved = sorted(k for k in before if not torch.equal(before[k], after["net"][k]))
    assert moved and all(k.startswith("hint_mlp.") for k in moved), moved
    assert after["state"]["step"] == 5 and after["state"]["train_only"] == "hint-mlp"
    val = [json.loads(x) for x in (out / "val.jsonl").read_text().splitlines()]
    start = [r for r in val if r.get("train_only") == "hint-mlp"]
    assert start and start[0]["step"] == 2 and {"no_hint", "hint", "hint_partial"} <= set(start[0])
    log = (out / "train.log").read_text()
    assert "fresh optimiser" in log and " keep " in log
    with pytest.raises(SystemExit, match="--hint-mix"):
        main(base + ["--steps", "6", "--hint-mix", "0.5,0.5"])
    with pytest.raises(SystemExit, match="--truth-hints"):
        main(base + ["--steps", "6", "--truth-hints", "1.5"])
    with pytest.raises(SystemExit, match="--teacher-exact-poses needs --keep-no-hint and --pose-noise"):
        main(base + ["--steps", "6", "--teacher-exact-poses", "--pose-noise", "0.25,0.005"])
    with pytest.raises(SystemExit, match="--hint-from"):
        main(["--data", str(synth_root), "--out", str(tmp_path / "fresh"), "--steps", "1", "--train-only", "hint-mlp"])


def test_held_no_hint_loss_takes_the_teacher_where_there_is_no_hint_and_the_truth_elsewhere(synth_root):
    """`--keep-no-hint`: in a batch with one sample of each kind, the loss is the ground-truth loss
    of the hinted sample alone plus the weight times the squared log-depth difference to the
    teacher on the other."""
    from models.losses import total_loss
    from models.network import CONFIGS, DoubleTake
    from models.train import forward, held_no_hint_loss
    seq = load_sequence(synth_root / "scene_01000")
    ts = TrainSet([seq], 4, augment=False)
    b = torch.utils.data.default_collate([ts[0], ts[5]])
    b["hint_kind"] = torch.tensor([HINT_NONE, HINT_FULL])
    b["hint_depth"][1], b["hint_conf"][1] = b["gt"][1], 0.3        # any hint: only its kind matters here
    torch.manual_seed(0)
    net, teacher = DoubleTake(CONFIGS["edge"]).eval(), DoubleTake(CONFIGS["edge"]).eval()
    outs = forward(net, b)
    loss, parts = held_no_hint_loss(outs, b, teacher, 3.0)
    one = {k: (v[1:] if torch.is_tensor(v) else v) for k, v in b.items()}
    want_gt, want_parts = total_loss(forward(net, one)[::-1], one["gt"], one["K_out"], one["world_T_cur"],
                                     one["src_gt"], one["world_T_src"])
    with torch.no_grad():
        want_keep = ((outs[-1][:1] - forward(teacher, {k: (v[:1] if torch.is_tensor(v) else v)
                                                       for k, v in b.items()})[-1]) ** 2).mean()
    assert want_keep > 1e-4                                     # two different networks
    assert parts["keep"] == pytest.approx(float(want_keep), rel=1e-4)
    assert float(loss.detach()) == pytest.approx(float(want_gt.detach()) + 3.0 * float(want_keep), rel=1e-4)
    assert parts["log_l1"] == pytest.approx(want_parts["log_l1"], rel=1e-4)


def test_teacher_exact_poses_hold_the_depth_of_the_true_poses(synth_root):
    """`--teacher-exact-poses`: where the trainee is given perturbed source poses, the held
    network's target is its depth from the true ones (and not from the perturbed ones)."""
    from models.data import perturb_pose
    from models.network import CONFIGS, DoubleTake
    from models.train import forward, teacher_no_hint
    seq = load_sequence(synth_root / "scene_01000")
    b = torch.utils.data.default_collate([TrainSet([seq], 4, augment=False)[i] for i in (0, 5)])
    rng = np.random.default_rng(0)
    b["world_T_src_in"] = torch.from_numpy(np.stack([np.stack([perturb_pose(rng, T, 2.0, 0.02) for T in Ts])
                                                     for Ts in b["world_T_src"].numpy().astype(np.float64)]
                                                    ).astype(np.float32))
    torch.manual_seed(0)
    teacher = DoubleTake(CONFIGS["edge"]).eval()
    none = torch.tensor([True, False])
    exact = teacher_no_hint(teacher, b, none, exact_poses=True)
    given = teacher_no_hint(teacher, b, none)
    first = {k: (v[:1] if torch.is_tensor(v) else v) for k, v in b.items()}
    with torch.no_grad():
        want_true = forward(teacher, {k: v for k, v in first.items() if k != "world_T_src_in"})[-1]
        want_given = forward(teacher, first)[-1]
    torch.testing.assert_close(exact, want_true)
    torch.testing.assert_close(given, want_given)
    # an untrained network reacts little to its poses, but well above float rounding
    assert float((exact - given).abs().max()) > 1e-5


def test_self_hints_give_no_hint_samples_the_teachers_depth_as_hint_and_keep_their_target(synth_root, tmp_path):
    """`--self-hints`: the chosen no-hint samples get the teacher's own no-hint depth as their hint
    (one confidence each, in range) and still learn that depth; hinted samples keep theirs; the
    keep term then equals the one computed without self-hints for the same outputs."""
    from models.network import CONFIGS, DoubleTake
    from models.train import SELF_HINT_CONF, forward, held_no_hint_loss, main, self_hinted
    seq = load_sequence(synth_root / "scene_01000")
    ts = TrainSet([seq], 4, augment=False)
    b = torch.utils.data.default_collate([ts[0], ts[3], ts[5], ts[7]])
    b["hint_kind"] = torch.tensor([HINT_NONE, HINT_FULL, HINT_NONE, HINT_NONE])
    b["hint_depth"][1], b["hint_conf"][1] = b["gt"][1], 0.3
    torch.manual_seed(0)
    teacher = DoubleTake(CONFIGS["edge"]).eval()
    b2, target = self_hinted(b, teacher, 1.0, np.random.default_rng(0))
    with torch.no_grad():
        want = forward(teacher, {k: (v[[0, 2, 3]] if torch.is_tensor(v) else v) for k, v in b.items()})[-1]
    assert torch.allclose(target, want, atol=1e-6)               # the no-hint samples' teacher depth
    for j, i in enumerate([0, 2, 3]):
        assert torch.allclose(b2["hint_depth"][i], torch.exp(want[j]), rtol=1e-6)
        c = b2["hint_conf"][i].unique()
        assert len(c) == 1 and SELF_HINT_CONF[0] <= float(c) <= SELF_HINT_CONF[1]
    assert b2["hint_depth"][1].equal(b["hint_depth"][1]) and b2["hint_conf"][1].equal(b["hint_conf"][1])
    assert float(b["hint_conf"][0].abs().sum()) == 0.0            # the caller's batch is not changed
    outs = forward(teacher, b2)
    _, with_target = held_no_hint_loss(outs, b2, teacher, 1.0, target)
    _, recomputed = held_no_hint_loss(outs, b2, teacher, 1.0)      # the teacher without a hint again
    assert with_target["keep"] == pytest.approx(recomputed["keep"], rel=1e-5)
    assert with_target["keep"] > 0          # the teacher itself moves when hinted with its own depth
    b3, _ = self_hinted(b, teacher, 0.0, np.random.default_rng(0))
    assert b3["hint_conf"][[0, 2, 3]].abs().sum() == 0
    base = ["--data", str(synth_root), "--out", str(tmp_path / "run"), "--steps", "1"]
    with pytest.raises(SystemExit, match="--self-hints needs --keep-no-hint"):
        main(base + ["--self-hints", "0.5"])
    with pytest.raises(SystemExit, match="--self-hints: a share"):
        main(base + ["--self-hints", "1.5", "--keep-no-hint", "1"])


def test_keep_no_hint_starts_at_its_teacher_and_trains_every_layer_on_hinted_samples(synth_root, tmp_path):
    """`--keep-no-hint` keeps the network it starts from as the no-hint target (a file beside the
    run) with a fresh optimiser. Before the hint stage every sample is without a hint, and with
    frozen norms the student starts exactly at its teacher (keep term 0); once hints come, the
    hinted samples' ground-truth losses train the whole network."""
    from models.train import main
    out = tmp_path / "run"
    base = ["--data", str(synth_root), "--out", str(out), "--batch", "2", "--val-every", "100",
            "--val-samples", "2", "--log-every", "1", "--threads", "2", "--freeze-norms", "--lr", "1e-3",
            "--warmup", "1"]
    assert main(base + ["--steps", "2"]) == 0
    assert main(base + ["--steps", "3", "--keep-no-hint", "10"]) == 0
    held = torch.load(out / "last.pt", weights_only=False)
    assert held["state"]["keep_from"] == 2 and held["state"]["warm_from"] == 2
    teacher = torch.load(out / "keep_teacher_step2.pt", weights_only=False)["net"]
    log = (out / "train.log").read_text()
    assert "--keep-no-hint from step 2: fresh optimiser" in log and "step 3/3 epoch 0 | keep 0.0000 total 0.0000" in log
    assert main(base + ["--steps", "5", "--keep-no-hint", "10", "--hint-from", "3", "--hint-mix", "0,1,1"]) == 0
    hinted = torch.load(out / "last.pt", weights_only=False)["net"]
    moved = {k.split(".")[0] for k in hinted if hinted[k].is_floating_point() and "running_" not in k
             and not torch.allclose(hinted[k], held["net"][k], rtol=0, atol=1e-6)}
    assert {"matching", "image", "hint_mlp", "heads"} <= moved, moved
    assert torch.load(out / "keep_teacher_step2.pt", weights_only=False)["net"]["heads.3.bias"].equal(
        teacher["heads.3.bias"])                                   # the target stays the step-2 network
    log = (out / "train.log").read_text()
    assert "no-hint samples learn the step-2 network" in log and " log_l1 " in log.splitlines()[-2]
    assert main(base + ["--steps", "6", "--keep-no-hint", "10", "--hint-mix", "1,0,0", "--self-hints", "1"]) == 0
    assert "step 6/6 epoch 0 | keep" in (out / "train.log").read_text() and " self_hinted 1.0000 " in \
        (out / "train.log").read_text().splitlines()[-2]         # every (no-hint) sample was self-hinted
    with pytest.raises(SystemExit, match="--keep-no-hint"):
        main(base + ["--steps", "6", "--keep-no-hint", "-1"])
    with pytest.raises(SystemExit, match="--keep-no-hint is for --train-only all"):
        main(base + ["--steps", "6", "--keep-no-hint", "1", "--train-only", "hint-mlp"])


def test_real_validation_scores_the_packaged_int8_model_and_the_manifest_says_so(synth_root, tmp_path):
    """`--real-val DATASET`: every validation also exports and quantises the network and scores
    it without hints through the runtime pipeline on that dataset (here a rendered room stands
    in for the 7-Scenes frames); `models.package` then names the dataset in the manifest. With
    `--ema` the weight average is scored there too, and `models.runlog` shows its scale. The
    in-training score is the packaged int8 model's: both calibrate on the same rooms and feeds."""
    from models import runlog
    from models.package import main as package
    from models.train import main
    out = tmp_path / "run"
    assert main(["--data", str(synth_root), "--out", str(out), "--batch", "2", "--steps", "2",
                 "--val-every", "2", "--val-samples", "2", "--log-every", "1", "--threads", "2",
                 "--real-val", str(synth_root / "scene_09000"), "--ema", "0.5"]) == 0
    rec = [json.loads(x) for x in (out / "val.jsonl").read_text().splitlines()][-1]
    real = rec["real_no_hint"]
    assert real["frames"] >= 1 and 0 < real["abs_rel"] < 10 and real["scale_pred_over_gt"] > 0
    ema_real = rec["ema_real_no_hint"]
    assert ema_real["frames"] == real["frames"] and ema_real["abs_rel"] != real["abs_rel"]
    header, rows = runlog.table([runlog.read_history(out)])
    col = header.index("ema_real_no_hint scale")
    assert rows[-1][col] == f"{ema_real['scale_pred_over_gt']:.3f}"
    assert "real_no_hint: abs_rel" in (out / "train.log").read_text()
    assert package(["--run", str(out), "--data", str(synth_root), "--out", str(tmp_path / "m")]) == 0
    manifest = json.loads((tmp_path / "m" / "manifest.json").read_text())
    assert manifest["training"]["real_validation_dataset"] == str(synth_root / "scene_09000")
    assert manifest["training"]["validation"][-1]["real_no_hint"] == real
    # the packaged int8 files (same step, the package's default calibration) score what training said
    from edge_app.datasets import open_sequence
    from edge_app.depth_model import DepthModel
    from edge_app.model_eval import evaluate_modes
    packaged = evaluate_modes(open_sequence(synth_root / "scene_09000"), DepthModel(tmp_path / "m", "int8"),
                              ["no-hint"])[0]["mean"]
    assert packaged["abs_rel"] == pytest.approx(real["abs_rel"], rel=1e-6)
    with pytest.raises(SystemExit, match="--real-val"):
        main(["--data", str(synth_root), "--out", str(tmp_path / "run2"), "--steps", "1",
              "--real-val", str(tmp_path / "no-such-dataset")])


def test_scene_with_a_picture_too_tall_for_its_wall_renders():
    """Seed 1020 once crashed the layout (a tall picture in a low room; with the shared
    permissive textures, which decide what pictures a room gets)."""
    from sim import textures as tex
    from sim.scene import _build_layout, default_textures_dir
    if default_textures_dir() is None:
        pytest.skip("the crash needs the shared texture set (../shared/data/textures/permissive), absent here")
    layout = _build_layout(np.random.default_rng([1020, 0]), tex.scan_textures(default_textures_dir()))
    assert layout.objects


def test_hint_generation_stops_at_the_deadline_and_resumes(synth_root, tmp_path):
    import time
    from models.hints import hints_for_sequences
    from models.network import CONFIGS, DoubleTake
    seqs = [load_sequence(synth_root / "scene_01000"), load_sequence(synth_root / "scene_09000")]
    net = DoubleTake(CONFIGS["edge"])
    assert hints_for_sequences(net, seqs, tmp_path, "cpu", log=lambda *a: None,
                               deadline=time.perf_counter() - 1) is False
    assert not list(tmp_path.glob("*.npz")) and not seqs[0].hints
    assert hints_for_sequences(net, seqs[:1], tmp_path, "cpu", log=lambda *a: None) is True
    assert [p.name for p in tmp_path.glob("*.npz")] == ["scene_01000.npz"] and seqs[0].hints


def test_hint_scenes_limits_hint_generation_to_a_spread_subset(synth_root, tmp_path):
    """`--hint-scenes 1` makes hints for one synthetic training room (plus validation rooms);
    the other room's samples then train without hints."""
    from models.train import main
    out = tmp_path / "run"
    assert main(["--data", str(synth_root), "--out", str(out), "--batch", "2", "--hint-from", "1",
                 "--val-every", "100", "--log-every", "1", "--threads", "2", "--steps", "2",
                 "--hint-scenes", "1"]) == 0
    assert sorted(p.stem for p in (out / "hints_step1").glob("*.npz")) == ["scene_01000", "scene_09000"]


def test_hint_refresh_makes_new_hints_from_the_current_network(synth_root, tmp_path):
    """`--hint-refresh-every 2`: hints made at step 1 are replaced by hints made at step 3, from
    the network of step 3 (a frozen copy per hint set), and a resume does not refresh again."""
    from models.train import main
    out = tmp_path / "run"
    args = ["--data", str(synth_root), "--out", str(out), "--batch", "2", "--hint-from", "1",
            "--val-every", "100", "--log-every", "1", "--threads", "2", "--hint-refresh-every", "2"]
    assert main(args + ["--steps", "4"]) == 0
    ck = torch.load(out / "last.pt", weights_only=False)
    assert ck["state"]["hints"] == 3
    a, b = np.load(out / "hints_step1" / "scene_01000.npz"), np.load(out / "hints_step3" / "scene_01000.npz")
    assert a["full_d"].shape == b["full_d"].shape and not np.array_equal(a["full_d"], b["full_d"])
    n1 = torch.load(out / "hints_step1_net.pt", weights_only=False)["net"]
    n3 = torch.load(out / "hints_step3_net.pt", weights_only=False)["net"]
    assert not torch.equal(n1["heads.3.weight"], n3["heads.3.weight"])
    assert main(args + ["--steps", "5"]) == 0
    assert torch.load(out / "last.pt", weights_only=False)["state"]["hints"] == 3
    assert "hints refreshed" in (out / "train.log").read_text()


def test_camera_augmentation_blurs_adds_noise_and_is_reproducible():
    """`_jitter(camera=True)`: the same generator seed gives the same images (a resumed run sees
    the same samples); it softens edges on the images it blurs and adds noise on flat ones."""
    from models.data import _jitter
    edge = np.zeros((192, 256, 3), np.uint8)
    edge[:, 128:] = 200
    flat = np.full((192, 256, 3), 120, np.uint8)
    a = [_jitter(np.random.default_rng([5, k]), camera=True)(edge) for k in range(20)]
    b = [_jitter(np.random.default_rng([5, k]), camera=True)(edge) for k in range(20)]
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    # a blurred step brightens the dark column next to the edge (row means: the noise averages
    # out); the colour jitter alone leaves it as dark as a column far from the edge
    def softened(x):
        cols = x[..., 0].astype(float).mean(0)
        return cols[127] - cols[110] > 3
    plain = [_jitter(np.random.default_rng([5, k]))(edge) for k in range(20)]
    assert 3 <= sum(map(softened, a)) <= 17 and not any(map(softened, plain))
    noisy = [_jitter(np.random.default_rng([6, k]), camera=True)(flat)[..., 0].std() for k in range(20)]
    plain = [_jitter(np.random.default_rng([6, k]))(flat)[..., 0].std() for k in range(20)]
    assert max(noisy) > 0.5 and max(plain) == 0


def test_requantise_rewrites_the_int8_graphs_from_the_fp32_ones(synth_root, tmp_path):
    """`models.requantise`: new int8 graphs (7-bit weights, the output convolutions in fp32)
    from a model folder's fp32 graphs, their sha256 in the manifest, the fp32 files untouched,
    and the int8 metrics of the old files set aside."""
    import onnx
    from edge_app.depth_model import DepthModel, sha256_file
    from models.network import CONFIGS, DoubleTake
    from models.package import build_model_folder, output_head_convs
    from models.requantise import requantise
    torch.manual_seed(3)
    out = tmp_path / "m"
    build_model_folder(DoubleTake(CONFIGS["edge"]).eval(), out, [load_sequence(synth_root / "scene_01000")],
                       calib_samples=4, training={"test": True})
    m = json.loads((out / "manifest.json").read_text())
    m["metrics"] = {"room_int8": {"no-hint": {"abs_rel": 0.1}}, "room_fp32": {"no-hint": {"abs_rel": 0.1}}}
    (out / "manifest.json").write_text(json.dumps(m))
    fp32 = {g: sha256_file(out / f"{g}.fp32.onnx") for g in ("encoder", "predict")}
    (out / "predict.int8.onnx").write_bytes(b"an old int8 file")       # replaced, not checked
    requantise(out, synth_root, calib_scenes=2, calib_samples=4, log=lambda *a: None)
    m = json.loads((out / "manifest.json").read_text())
    assert m["quantisation"]["reduce_range"] is True and m["quantisation"]["requantised_from_fp32"]
    assert "room_int8" not in m["metrics"] and "room_fp32" in m["metrics"] and "room_int8" in m["metrics_previous_int8"]
    assert {g: sha256_file(out / f"{g}.fp32.onnx") for g in fp32} == fp32
    assert m["latency_ms_2_threads"]["int8"]["predict_ms"] > 0 and m["latency_ms_2_threads"]["machine"]["cores"] >= 1
    DepthModel(out, "int8")                                              # the new sha256 entries match
    g = onnx.load(str(out / "predict.int8.onnx"))
    producer = {o: n.op_type for n in g.graph.node for o in n.output}
    weight_from = {n.name: producer.get(n.input[1]) for n in g.graph.node if n.op_type == "Conv"}
    head = output_head_convs(onnx.load(str(out / "predict.fp32.onnx")))
    assert head and all(weight_from[h] != "DequantizeLinear" for h in head)          # fp32 weights
    assert sum(v == "DequantizeLinear" for v in weight_from.values()) > 10            # the rest is int8
    with pytest.raises(ValueError, match="splits.json"):
        requantise(out, tmp_path, log=lambda *a: None)


def test_loader_workers_assemble_the_same_batches_and_train_the_same_weights(synth_root, tmp_path):
    """`--loader-workers N` (for a GPU, whose optimiser step outruns one process assembling
    batches): the same batches in the same order from any position in the epoch, so a run with
    workers ends at the same weights as one without."""
    from models.train import _epoch_batches, main
    seqs = [load_sequence(synth_root / f"scene_{s:05d}") for s in (1000, 1001)]
    ds = TrainSet(seqs, 4, augment=True, seed=4)
    ds.epoch = 3
    inline = list(_epoch_batches(ds, 0, 3, 2, 2, 0, False))
    workers = list(_epoch_batches(ds, 0, 3, 2, 2, 2, False))
    assert len(inline) == len(workers) == (len(ds) - 2) // 2 > 2
    for a, b in zip(inline, workers):
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    nets = []
    for w in (0, 2):
        out = tmp_path / f"run{w}"
        assert main(["--data", str(synth_root), "--out", str(out), "--batch", "2", "--steps", "2",
                     "--hint-from", "100", "--val-every", "100", "--threads", "2", "--loader-workers", str(w)]) == 0
        nets.append(torch.load(out / "last.pt", weights_only=False)["net"])
    assert all(torch.equal(nets[0][k], nets[1][k]) for k in nets[0])


def test_a_compact_file_keeps_a_run_that_resumes_from_it(synth_root, tmp_path):
    """`--compact RUN --to F` keeps the weights in float16 with the run's step and validation
    history; `--from-compact F --out RUN2` makes a checkpoint that `models.train` resumes at that
    step with a fresh optimiser (a hint-stage run's hints made again); overwrites and other files
    are refused."""
    from models.recover import main as recover
    from models.train import main as train
    run = tmp_path / "run"
    base = ["--data", str(synth_root), "--batch", "2", "--val-samples", "2", "--log-every", "1", "--threads", "2"]
    assert train(base + ["--out", str(run), "--steps", "2", "--val-every", "2"]) == 0
    f = tmp_path / "keep" / "run.pt"
    assert recover(["--compact", str(run), "--to", str(f)]) == 0
    c = torch.load(f, weights_only=False)
    ck = torch.load(run / "last.pt", weights_only=False)
    assert c["state"]["step"] == 2 and len(c["validation"]) == 1
    assert all(torch.equal(c["net"][k], v.half() if v.is_floating_point() else v) for k, v in ck["net"].items())
    assert f.stat().st_size < 0.6 * (run / "last.pt").stat().st_size
    run2 = tmp_path / "run2"
    assert recover(["--from-compact", str(f), "--out", str(run2), "--warmup", "5"]) == 0
    assert train(base + ["--out", str(run2), "--steps", "3", "--val-every", "100"]) == 0
    ck2 = torch.load(run2 / "last.pt", weights_only=False)
    assert ck2["state"]["step"] == 3 and ck2["state"]["warm_from"] == 2
    assert "resumed" in (run2 / "train.log").read_text()
    assert [json.loads(x)["step"] for x in (run2 / "val.jsonl").read_text().splitlines()] == [2]
    with pytest.raises(SystemExit, match="exists"):
        recover(["--compact", str(run), "--to", str(f)])
    with pytest.raises(SystemExit, match="exists"):
        recover(["--from-compact", str(f), "--out", str(run2)])
    with pytest.raises(SystemExit, match="not a compact"):
        recover(["--from-compact", str(run / "last.pt"), "--out", str(tmp_path / "run3")])
    # a hint-stage run: kept without its hints, which the resumed run makes again from the weights
    hinted = tmp_path / "hinted"
    assert train(base + ["--out", str(hinted), "--steps", "2", "--hint-from", "1", "--val-every", "100"]) == 0
    assert recover(["--compact", str(hinted), "--to", str(tmp_path / "h.pt")]) == 0
    assert torch.load(tmp_path / "h.pt", weights_only=False)["state"]["hints"] == 1
    run4 = tmp_path / "run4"
    assert recover(["--from-compact", str(tmp_path / "h.pt"), "--out", str(run4), "--warmup", "5"]) == 0
    assert train(base + ["--out", str(run4), "--steps", "3", "--hint-from", "1", "--val-every", "100"]) == 0
    ck4 = torch.load(run4 / "last.pt", weights_only=False)
    assert ck4["state"]["step"] == 3 and ck4["state"]["hints"] == 2 and ck4["state"]["hints_before"] == 1
    assert (run4 / "hints_step2").is_dir() and "hint stage starts" in (run4 / "train.log").read_text()


def test_hints_from_another_run_made_by_the_same_weights_are_reused_and_others_refused(synth_root, tmp_path):
    """`--hints-from RUN`: a run whose network at its hint start is, weight for weight, the one that
    made RUN's hints takes them instead of making them; a different network is refused, and so
    is a hint file made for another length of its sequence; a later refresh makes its own."""
    from models.hints import hints_for_sequences
    from models.network import CONFIGS, DoubleTake
    from models.recover import restart_checkpoint
    from models.train import main
    first = tmp_path / "first"
    common = ["--data", str(synth_root), "--batch", "2", "--hint-from", "1", "--val-every", "100",
              "--log-every", "1", "--threads", "2", "--steps", "2"]
    assert main(common + ["--out", str(first)]) == 0
    made = torch.load(first / "hints_step1_net.pt", weights_only=False)["net"]

    def start_from(weights, run):
        """A run folder at step 1 (before its hint stage) with these weights and a fresh optimiser."""
        net = DoubleTake(CONFIGS["edge"])
        net.load_state_dict(weights)
        restart_checkpoint(run, net, "edge", {"step": 1}, 2e-4, 1, "test", {}, [])

    second = tmp_path / "second"
    start_from(made, second)
    assert main(common + ["--out", str(second), "--hints-from", str(first)]) == 0
    log = (second / "train.log").read_text()
    assert "3 sequences reused from" in log and "hints scene_" not in log        # none made again
    for f in sorted((first / "hints_step1").glob("*.npz")):
        assert (second / "hints_step1" / f.name).read_bytes() == f.read_bytes()
    assert torch.load(second / "last.pt", weights_only=False)["state"]["step"] == 2
    # a refresh later in the run makes its hints from the network of then (the other run has none)
    assert main(common[:-1] + ["3", "--hint-refresh-every", "1", "--out", str(second), "--hints-from", str(first)]) == 0
    assert sorted(f.name for f in (second / "hints_step2").glob("*.npz")) == sorted(
        f.name for f in (first / "hints_step1").glob("*.npz"))

    other = tmp_path / "other"
    start_from({k: (v + 1e-3 if k == "heads.3.weight" else v) for k, v in made.items()}, other)
    with pytest.raises(SystemExit, match="another network than this run's at step 1"):
        main(common + ["--out", str(other), "--hints-from", str(first)])
    with pytest.raises(SystemExit, match="is not a run folder"):
        main(common + ["--out", str(tmp_path / "x"), "--hints-from", str(tmp_path / "no-such-run")])

    seq = load_sequence(synth_root / "scene_01000")
    short = tmp_path / "short"
    short.mkdir()
    z = dict(np.load(first / "hints_step1" / "scene_01000.npz"))
    np.savez(short / "scene_01000.npz", **{k: v[:-1] for k, v in z.items()})
    with pytest.raises(ValueError, match=r"scene_01000.npz: hints for 13 frames, but scene_01000 has 14"):
        hints_for_sequences(DoubleTake(CONFIGS["edge"]), [seq], short, "cpu", log=lambda *a: None)


def test_training_step_benchmark_times_both_layouts_and_writes_json(synth_root, tmp_path, capsys):
    from models.bench_train import main
    out = tmp_path / "bench.json"
    assert main(["--data", str(synth_root), "--batch", "2", "--steps", "1", "--bf16", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    med = r["median_s_per_step"]
    assert set(med) == {"gemm", "export", "bf16"} and all(v > 0 for v in med.values())
    assert r["gemm_over_export"] == pytest.approx(med["gemm"] / med["export"])
    assert r["bf16_over_gemm"] == pytest.approx(med["bf16"] / med["gemm"])
    assert r["scene"] == "scene_01000" and r["batch"] == 2 and "machine" in r
    assert "gemm / export" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no splits.json"):
        main(["--data", str(tmp_path)])


def test_bf16_autocast_training_takes_the_same_steps_as_fp32(synth_root, tmp_path):
    """`--autocast bf16` trains the same network on the same batches: after two AdamW steps from
    the same start its weight changes point where the fp32 run's do, and the checkpoint says
    which arithmetic made it. `forward` refuses an unknown kind."""
    from models.train import forward, main
    base = ["--data", str(synth_root), "--batch", "2", "--steps", "2", "--hint-from", "100",
            "--val-every", "100", "--threads", "2"]
    runs = {}
    for kind in ("none", "bf16"):
        out = tmp_path / kind
        assert main(base + ["--out", str(out), "--autocast", kind]) == 0
        ck = torch.load(out / "last.pt", weights_only=False)
        assert ck["state"]["step"] == 2 and ck["args"]["autocast"] == kind
        runs[kind] = ck["net"]
    torch.manual_seed(0)                      # the trainer's seed: the weights both runs started from
    from models.network import CONFIGS, DoubleTake
    start = DoubleTake(CONFIGS["edge"]).state_dict()
    keys = [k for k, v in start.items() if v.is_floating_point() and "running" not in k]
    moved = {kind: torch.cat([(runs[kind][k] - start[k]).flatten() for k in keys]) for kind in runs}
    assert moved["none"].abs().max() > 0 and moved["bf16"].abs().max() > 0
    cos = torch.nn.functional.cosine_similarity(moved["none"], moved["bf16"], 0)
    assert cos > 0.9, float(cos)
    assert not all(torch.equal(runs["none"][k], runs["bf16"][k]) for k in keys)   # not the same arithmetic
    with pytest.raises(ValueError, match="autocast"):
        forward(None, {"cur_rgb": torch.zeros(1)}, "fp16")
