"""Scores over unseen synthetic rooms rendered by seed (`edge_app.rooms_eval`, `edge-app eval hints
/ eval model --rooms`, issue 4): each room's row is the single-dataset result on its folder, the
summary is computed from the rows, training rooms are refused, rendered rooms are reused."""
import json
import subprocess
import sys

import numpy as np
import pytest

from edge_app.datasets import open_sequence
from edge_app.depth_model import DepthModel
from edge_app.hint_probe import hint_effect, probe_hints
from edge_app.rooms_eval import parse_seeds, parse_view_median


def _cli(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "edge_app.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_seeds_are_checked():
    assert parse_seeds("27182, 31415") == [27182, 31415]
    for bad, what in (("27182,x", "integers"), ("", "no room seeds"), ("5,5", "repeat"), ("-3", ">= 0")):
        with pytest.raises(ValueError, match=what):
            parse_seeds(bad)


def test_view_range_is_checked():
    assert parse_view_median("0.8,2.0") == (0.8, 2.0) and parse_view_median(None) is None
    for bad, what in (("2,0.8", "0 < LO < HI"), ("0,2", "0 < LO < HI"), ("0.8", "LO,HI"), ("a,b", "LO,HI"),
                      ("nan,2", "0 < LO < HI")):
        with pytest.raises(ValueError, match=what):
            parse_view_median(bad)


def test_training_rooms_are_refused(tmp_path):
    """Seed 1000 is in the shipped manifest's training seeds: the command says so and renders nothing."""
    r = _cli("eval", "hints", "--rooms", "27182,1000", "--rooms-dir", str(tmp_path / "rooms"), "--quiet")
    assert r.returncode != 0 and "[1000] are training rooms" in r.stderr
    assert not (tmp_path / "rooms").exists()
    r = _cli("eval", "model", "--rooms", "27182", "--record", "x", "--quiet")
    assert r.returncode != 0 and "take one --dataset, not --rooms" in r.stderr
    r = _cli("eval", "hints", "--rooms", "27182", "--frames", "10", "--quiet")
    assert r.returncode != 0 and "--room-frames sets the rooms' length" in r.stderr
    r = _cli("eval", "hints", "--rooms", "27182", "--flat", "--quiet")
    assert r.returncode != 0 and "--flat takes one --dataset" in r.stderr
    r = _cli("eval", "model", "--dataset", str(tmp_path), "--room-view-median", "0.8,2", "--quiet")
    assert r.returncode != 0 and "--room-view-median set how --rooms are rendered" in r.stderr
    r = _cli("eval", "hints", "--dataset", str(tmp_path), "--room-kitchen", "--quiet")
    assert r.returncode != 0 and "--room-kitchen set how --rooms are rendered" in r.stderr
    r = _cli("eval", "hints", "--rooms", "27182", "--room-view-median", "2,1", "--rooms-dir", str(tmp_path / "r"),
             "--quiet")
    assert r.returncode != 0 and "0 < LO < HI" in r.stderr and not (tmp_path / "r").exists()


def _result(no_hint, correct, wrong):
    """A `probe_hints`-shaped result with the given Abs Rel per case (confidences 0.05, 0.5)."""
    cases = {"no hint": {"abs_rel": no_hint}}
    cases.update({f"correct @ {c:g}": {"abs_rel": v} for c, v in zip((0.05, 0.5), correct)})
    return {"cases": cases, "wrong": dict(zip((0.05, 0.5), wrong)), "confidences": [0.05, 0.5]}


def test_hint_effect_reads_the_two_criteria():
    good = hint_effect(_result(0.10, (0.09, 0.07), (0.105, 0.12)))
    assert good == {"correct_lowers": {0.05: True, 0.5: True}, "wrong_less_at_low": True}
    # the step-3978 model on most rendered rooms: a correct hint at 0.5 hurts
    bad = hint_effect(_result(0.10, (0.101, 0.11), (0.102, 0.09)))
    assert bad == {"correct_lowers": {0.05: False, 0.5: False}, "wrong_less_at_low": False}


def test_hint_probe_over_rooms(tmp_path):
    rooms = tmp_path / "rooms"
    out = tmp_path / "probe.json"
    r = _cli("eval", "hints", "--rooms", "27182,31415", "--room-frames", "16", "--rooms-dir", str(rooms),
             "--pose-scale", "1.3", "--json", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    assert "2 unseen rooms" in r.stdout and "rooms that show it" in r.stdout
    assert "off+hint 0.5" in r.stdout and "baselines x and ÷ 1.3" in r.stdout
    assert "own 0.05" in r.stdout and "says nothing new" in r.stdout
    res = json.loads(out.read_text())
    assert [x["seed"] for x in res["rooms"]] == [27182, 31415]
    # a room's row is `probe_hints` on its folder
    one = probe_hints(open_sequence(rooms / "scene_27182"), DepthModel(precision="int8"), 1.25, (0.05, 0.5),
                      pose_scale=1.3)
    row = res["rooms"][0]
    assert row["keyframes"] == one["keyframes"] >= 3
    for case, m in one["cases"].items():
        assert row["cases"][case]["abs_rel"] == pytest.approx(m["abs_rel"], abs=1e-6)
    # the summary counts the rooms' own criteria
    eff = [hint_effect({**x, "wrong": {float(k): v for k, v in x["wrong"].items()},
                        "off_scale": {**x["off_scale"], "correct": {float(k): v for k, v in x["off_scale"]["correct"].items()}}})
           for x in res["rooms"]]
    assert res["passed"]["wrong_less_at_low"] == sum(e["wrong_less_at_low"] for e in eff)
    assert res["passed"]["correct_lowers"]["0.5"] == sum(e["correct_lowers"][0.5] for e in eff)
    assert res["passed"]["hint_mends_poses"]["0.05"] == sum(e["hint_mends_poses"][0.05] for e in eff)
    assert "poses x1.3 + correct @ 0.5" in row["cases"]
    # the rendered rooms are reused by the next call
    stamp = (rooms / "scene_27182" / "scene.json").stat().st_mtime_ns
    r = _cli("eval", "model", "--rooms", "27182,31415", "--room-frames", "16", "--rooms-dir", str(rooms),
             "--modes", "no-hint,incremental", "--json", str(tmp_path / "modes.json"), "--quiet")
    assert r.returncode == 0, r.stderr
    assert (rooms / "scene_27182" / "scene.json").stat().st_mtime_ns == stamp
    modes = json.loads((tmp_path / "modes.json").read_text())
    rel = np.array([[m["mean"]["abs_rel"] for m in x["results"]] for x in modes["rooms"]])
    assert rel.shape == (2, 2)
    # the same keyframes and no-hint figure as the probe, through the pipeline
    assert rel[0, 0] == pytest.approx(one["cases"]["no hint"]["abs_rel"], abs=1e-4)
    s = modes["summary"]
    assert s["no-hint"]["abs_rel"] == pytest.approx(rel[:, 0].mean())
    assert s["incremental"]["change_pct"] == pytest.approx(np.mean(100 * (rel[:, 1] / rel[:, 0] - 1)))
    assert s["incremental"]["better"] == int(np.sum(rel[:, 1] < rel[:, 0]))
    assert "helped" in r.stdout and "incremental" in r.stdout
    # a kept room made with another frame count is refused, not scored as if it were the asked one
    r = _cli("eval", "hints", "--rooms", "27182", "--room-frames", "20", "--rooms-dir", str(rooms), "--quiet")
    assert r.returncode != 0 and "scene_27182 was rendered with frames=16, asked for frames=20" in r.stderr
