#!/usr/bin/env bash
# Train the edge model during one borrowed-GPU call (the `device` tool: a bare CUDA machine with
# torch but no Open3D, 10 minutes per call, files back through $OUT), prepared and tested here.
#
#   here:    bash models/device_train.sh prepare [RUN]   # .devkit/: the textures (8 MB), and RUN's
#                                                        # last.pt to resume from, if given
#   device:  run(command="bash models/device_train.sh train", carry=[".devkit"], timeout_s=600)
#   here:    bash models/device_train.sh fetch FILES_AT RUN   # RUN/last.pt (+ logs), sha256 checked
#   then:    python -m models.package --run RUN --data ROOMS --out DIR   (int8, metrics: here)
#
# On the device: training rooms are rendered with the torch ray caster on the GPU
# (`models.scenes --raycaster torch-cuda`, the same images as Open3D's, tests/test_torch_raycast.py),
# then `models.train` runs on CUDA with batches assembled by `--loader-workers` processes until the
# time budget, and the checkpoint comes back split in 15 MiB parts ($OUT takes 16 MiB files).
# Only the no-hint stage can run there: the hint stage fuses TSDFs with Open3D (here).
# Knobs (environment): BUDGET_S (whole script, default 560), ROOMS (160), VAL (4), FRAMES (120),
# RENDER_S (most seconds for rendering, default 200), BATCH (16), LR (4e-4), WORKERS (8),
# DEVICE (cuda), RAYCASTER (torch-cuda), WORK (/tmp/devtrain), PYTHON (python3), INSET_BAKE (0: the
# shipped model's training rooms, with the dark creases of generator 1.0/1.1; 1: generator 1.2
# without them), LOOK_AROUND (0: the shipped model's plain paths; e.g. 0.25: the share of path legs
# that turn from almost the same spot, `models.scenes --look-around`), EMA (unset: off; e.g. 0.998,
# `models.train --ema`; the weight average makes last.pt 9.5 MB larger, which a resumed run carries
# too). The defaults render the shipped model's rooms: of the four CPU runs to step ~4000, the two on
# them scored best on the 7-Scenes dev frames (README, "A second run of the shipped recipe").
# A CPU rehearsal here:
#   OUT=/tmp/o PYTHON=.venv/bin/python DEVICE=cpu RAYCASTER=open3d ROOMS=2 VAL=1 FRAMES=14 BATCH=2 WORKERS=2 \
#     bash models/device_train.sh train
set -euo pipefail
KIT=.devkit
mode=${1:-}

case "$mode" in
prepare)
  tex=../shared/data/textures/permissive
  [ -d "$tex" ] || { echo "prepare: $tex not found (the textures the shipped model trains on)" >&2; exit 2; }
  grep -qx '/.devkit/' .gitignore || { echo "prepare: .devkit/ must be git-ignored" >&2; exit 2; }
  rm -rf "$KIT" && mkdir -p "$KIT"
  cp -r "$tex" "$KIT/textures"
  if [ -n "${2:-}" ]; then
    [ -f "$2/last.pt" ] || { echo "prepare: $2/last.pt not found" >&2; exit 2; }
    mkdir -p "$KIT/run" && cp "$2/last.pt" "$KIT/run/last.pt"
  fi
  du -sh "$KIT"
  echo "carry [\"$KIT\"]; the working tree plus $KIT must stay under 64 MiB"
  ;;

train)
  : "${OUT:?OUT must name the folder whose files come back}"
  BUDGET_S=${BUDGET_S:-560}; ROOMS=${ROOMS:-160}; VAL=${VAL:-4}; FRAMES=${FRAMES:-120}
  RENDER_S=${RENDER_S:-200}; BATCH=${BATCH:-16}; LR=${LR:-4e-4}; WORKERS=${WORKERS:-8}
  DEVICE=${DEVICE:-cuda}; RAYCASTER=${RAYCASTER:-torch-cuda}; WORK=${WORK:-/tmp/devtrain}; PY=${PYTHON:-python3}
  room_opts=(); [ "${INSET_BAKE:-0}" = 1 ] && room_opts=(--inset-bake)
  room_opts+=(--look-around "${LOOK_AROUND:-0}")
  export PYTHONUNBUFFERED=1
  t0=$(date +%s)
  left() { echo $(( BUDGET_S - ($(date +%s) - t0) )); }
  [ -d "$KIT/textures" ] || { echo "train: $KIT/textures missing: run 'prepare' here and carry $KIT" >&2; exit 2; }
  "$PY" -c 'import torch, sys; print("torch", torch.__version__, "cuda", torch.cuda.is_available()); '\
'sys.exit(0 if torch.cuda.is_available() or sys.argv[1] != "cuda" else 3)' "$DEVICE"
  mkdir -p "$WORK/run"
  [ -f "$KIT/run/last.pt" ] && cp "$KIT/run/last.pt" "$WORK/run/last.pt" && echo "resuming from the carried last.pt"
  # rendering: at most RENDER_S; the rooms complete by then are used
  timeout "$RENDER_S" "$PY" -m models.scenes --root "$WORK/rooms" --train "$ROOMS" --val "$VAL" \
    --frames "$FRAMES" --workers "$WORKERS" --raycaster "$RAYCASTER" --textures "$KIT/textures" "${room_opts[@]}" \
    2>&1 | tee "$OUT/render.log" || echo "rendering stopped after $RENDER_S s; training on the complete rooms"
  "$PY" - "$WORK/rooms" <<'PY'
import json, sys
from pathlib import Path
root = Path(sys.argv[1])
done = sorted(int(p.parent.name.split("_")[1]) for p in root.glob("scene_*/scene.json"))
train, val = [s for s in done if s < 9000], [s for s in done if s >= 9000]
if not train or not val:
    sys.exit(f"only {len(train)} training and {len(val)} validation rooms were rendered: nothing to train on")
(root / "splits.json").write_text(json.dumps({"train": train, "val": val, "size_wh": [256, 192], "fps": 10.0}))
print(f"{len(train)} training rooms, {len(val)} validation rooms")
PY
  hours=$("$PY" -c "print(max(0.01, ($(left) - 45) / 3600))")
  "$PY" -m models.train --config edge --data "$WORK/rooms" --out "$WORK/run" --device "$DEVICE" \
    --batch "$BATCH" --lr "$LR" --loader-workers "$WORKERS" --hours "$hours" --steps 1000000 \
    --hint-from 1000000000 --val-every 500 --ckpt-minutes 3 --log-every 50 ${EMA:+--ema "$EMA"} \
    || echo "training exited with $?"
  [ -f "$WORK/run/last.pt" ] || { echo "train: no checkpoint was written" >&2; exit 1; }
  cp "$WORK/run/train.log" "$OUT/train.log"
  [ -f "$WORK/run/val.jsonl" ] && cp "$WORK/run/val.jsonl" "$OUT/val.jsonl"
  (cd "$WORK/run" && sha256sum last.pt > "$OUT/last.pt.sha256")
  split -b 15M -d "$WORK/run/last.pt" "$OUT/last.pt.part"
  ls -la "$OUT"
  echo "done in $(( $(date +%s) - t0 )) s"
  ;;

fetch)
  src=${2:?fetch FILES_AT RUN}; run=${3:?fetch FILES_AT RUN}
  mkdir -p "$run"
  cat "$src"/last.pt.part* > "$run/last.pt.new"
  (cd "$run" && echo "$(cut -d' ' -f1 "$src/last.pt.sha256")  last.pt.new" | sha256sum -c --quiet) \
    || { echo "fetch: the reassembled checkpoint does not match $src/last.pt.sha256" >&2; rm -f "$run/last.pt.new"; exit 1; }
  mv "$run/last.pt.new" "$run/last.pt"
  for f in train.log val.jsonl render.log; do [ -f "$src/$f" ] && cp "$src/$f" "$run/device_$f"; done
  echo "$run/last.pt ready (python -m models.package --run $run ...)"
  ;;

*)
  echo "usage: $0 prepare [RUN] | train | fetch FILES_AT RUN" >&2
  exit 2
  ;;
esac
