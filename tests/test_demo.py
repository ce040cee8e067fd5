"""The README's main command on a small room: it renders, replays, scores and builds a map."""
import json

from edge_app.cli import main


def test_demo_small_room(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--frames", "40", "--seed", "3", "-q"]) == 0
    text = capsys.readouterr().out
    assert "clean replay" in text and "faulty replay" in text and "Map (ground truth" in text
    summary = json.loads((out / "demo.json").read_text())
    clean, faulty = summary["clean replay"], summary["faulty replay"]
    assert clean["delivered"] == 40 and clean["valid_pose"] == 40
    assert clean["metrics"]["abs_rel"] < 1e-3  # replayed ground truth, mm rounding only
    assert faulty["delivered"] < 40 or faulty["valid_pose"] < 40
    assert summary["map"]["mesh"]["acc"] < 0.01 and summary["map"]["hint_abs_rel"] < 0.02
    assert (out / "maps" / "demo-room" / "map.edt").is_file() and (out / "map_mesh.ply").is_file()
    # a second run reuses the rendered room
    assert main(["demo", "--out", str(out), "--frames", "40", "--seed", "3", "-q"]) == 0
    assert "reused" in capsys.readouterr().out
