"""Validation history of training runs as one table, so that runs can be compared step by step.

    python -m models.runlog RUN [RUN ...] [--metric abs_rel] [--json OUT]

Each RUN is a run folder (its `val.jsonl`, written by `models.train`) or a shipped model folder
(`manifest.json`, whose `training.validation` is the history of the run it was packaged from).
Rows are steps, runs side by side at the same step; columns are the validations each record
holds: synthetic rooms without a hint (`no_hint`), with the whole-sequence hint (`hint`) or
the partial one (`hint_partial`), and the real dataset of `--real-val` (`real_<mode>`, with the
median prediction / ground truth scale); a run with `--ema` has the same for its weight average
(`ema_no_hint`, `ema_real_<mode>`, ...). Standard library only, so that it reads logs anywhere.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

#: validation keys in the order the table shows them (others follow in the order first seen)
KNOWN = ("no_hint", "hint", "hint_partial")


def read_history(path: Path) -> tuple[str, list[dict]]:
    """(label, validation records sorted by step) of a run folder, a val.jsonl or a model folder."""
    path = Path(path)
    if path.is_dir():
        if (path / "val.jsonl").is_file():
            path = path / "val.jsonl"
        elif (path / "manifest.json").is_file():
            path = path / "manifest.json"
        else:
            raise ValueError(f"{path}: neither val.jsonl (a training run) nor manifest.json (a model folder)")
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    label = path.parent.name if path.name in ("val.jsonl", "manifest.json") else path.stem
    if path.suffix == ".json":
        try:
            recs = json.loads(path.read_text())["training"]["validation"]
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise ValueError(f"{path}: not a model manifest with training.validation ({e})") from None
    else:
        recs = []
        for i, line in enumerate(path.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"{path} line {i}: not JSON ({e.msg})") from None
            recs.append(rec)
    for r in recs:
        if not isinstance(r, dict) or not isinstance(r.get("step"), int):
            raise ValueError(f"{path}: a validation record without an integer 'step': {str(r)[:80]}")
    return label, sorted(recs, key=lambda r: r["step"])


def columns(histories: list[tuple[str, list[dict]]]) -> list[str]:
    """The validation keys present in any record: those of KNOWN first, then real_* and others."""
    seen: list[str] = []
    for _, recs in histories:
        for r in recs:
            for k, v in r.items():
                if isinstance(v, dict) and "abs_rel" in v and k not in seen:
                    seen.append(k)
    return [k for k in KNOWN if k in seen] + [k for k in seen if k not in KNOWN]


def table(histories: list[tuple[str, list[dict]]], metric: str = "abs_rel") -> tuple[list[str], list[list[str]]]:
    """Header and rows (step, run, one cell per column; a real column also gets its scale)."""
    cols = columns(histories)
    header = ["step", "run"]
    for c in cols:
        header.append(f"{c} {metric}")
        if _is_real(c):
            header.append(f"{c} scale")
    rows = []
    keyed = [(r["step"], i, label, r) for i, (label, recs) in enumerate(histories) for r in recs]
    for step, _, label, r in sorted(keyed, key=lambda t: (t[0], t[1])):
        row = [str(step), label]
        for c in cols:
            v = r.get(c, {})
            row.append(_fmt(v.get(metric)))
            if _is_real(c):
                row.append(_fmt(v.get("scale_pred_over_gt"), 3))
        rows.append(row)
    return header, rows


def _is_real(column: str) -> bool:
    """A real-dataset column: `real_<mode>`, or the weight average's `ema_real_<mode>`."""
    return column.startswith(("real_", "ema_real_"))


def _fmt(v, digits: int = 4) -> str:
    if v is None:
        return ""
    if isinstance(v, float) and not math.isfinite(v):
        return "nan"
    return f"{v:.{digits}f}"


def markdown(header: list[str], rows: list[list[str]]) -> str:
    w = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    line = lambda cells: "| " + " | ".join(c.ljust(w[i]) for i, c in enumerate(cells)) + " |"
    return "\n".join([line(header), "|" + "|".join("-" * (x + 2) for x in w) + "|"] + [line(r) for r in rows])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run folders, val.jsonl files or model folders")
    ap.add_argument("--metric", default="abs_rel", help="metric of each validation to show (abs_rel, abs_diff, a25)")
    ap.add_argument("--json", type=Path, help="also write the table as JSON (header and rows)")
    a = ap.parse_args(argv)
    try:
        histories = [read_history(p) for p in a.runs]
    except (OSError, ValueError) as e:
        print(f"runlog: {e}", file=sys.stderr)
        return 2
    labels = [h[0] for h in histories]
    if len(set(labels)) < len(labels):       # two runs named alike: show their paths instead
        histories = [(str(p), recs) for p, (_, recs) in zip(a.runs, histories)]
    header, rows = table(histories, a.metric)
    print(markdown(header, rows))
    if a.json:
        a.json.write_text(json.dumps({"metric": a.metric, "header": header, "rows": rows}, indent=1) + "\n")
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
