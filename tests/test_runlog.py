"""models.runlog: validation histories of runs and model folders side by side."""
import json

from models import runlog


def _write_run(folder, recs):
    folder.mkdir()
    (folder / "val.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    return folder


def test_runs_side_by_side_by_step(tmp_path, capsys):
    a = _write_run(tmp_path / "A", [
        {"step": 1000, "no_hint": {"abs_rel": 0.29}},
        {"step": 500, "no_hint": {"abs_rel": 0.34}},
        {"step": 1500, "no_hint": {"abs_rel": 0.2}, "hint": {"abs_rel": 0.19},
         "real_no_hint": {"abs_rel": 0.25, "scale_pred_over_gt": 1.12}}])
    b = _write_run(tmp_path / "B", [
        {"step": 1000, "no_hint": {"abs_rel": 0.27}, "real_no_hint": {"abs_rel": 0.31, "scale_pred_over_gt": 0.97}}])
    model = tmp_path / "M"
    model.mkdir()
    (model / "manifest.json").write_text(json.dumps(
        {"training": {"validation": [{"step": 500, "no_hint": {"abs_rel": 0.4}}]}}))
    out = tmp_path / "t.json"
    assert runlog.main([str(a), str(b), str(model), "--json", str(out)]) == 0
    got = json.loads(out.read_text())
    assert got["header"] == ["step", "run", "no_hint abs_rel", "hint abs_rel",
                             "real_no_hint abs_rel", "real_no_hint scale"]
    # sorted by step; at one step the runs in the order given
    assert [r[:2] for r in got["rows"]] == [["500", "A"], ["500", "M"], ["1000", "A"], ["1000", "B"], ["1500", "A"]]
    assert got["rows"][3] == ["1000", "B", "0.2700", "", "0.3100", "0.970"]
    assert got["rows"][4] == ["1500", "A", "0.2000", "0.1900", "0.2500", "1.120"]
    assert "| 1000 | B   | 0.2700" in capsys.readouterr().out


def test_bad_history_is_refused_with_its_line(tmp_path, capsys):
    run = _write_run(tmp_path / "R", [{"step": 500, "no_hint": {"abs_rel": 0.3}}])
    with open(run / "val.jsonl", "a") as f:
        f.write('{"step": 1000, "no_hint": {"abs_r\n')       # a write cut off by a full disk
    assert runlog.main([str(run)]) == 2
    assert "val.jsonl line 2: not JSON" in capsys.readouterr().err
    assert runlog.main([str(tmp_path / "nothing")]) == 2
    assert "no such file" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert runlog.main([str(tmp_path / "empty")]) == 2
    assert "neither val.jsonl" in capsys.readouterr().err
