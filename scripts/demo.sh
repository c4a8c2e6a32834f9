#!/usr/bin/env bash
# The main job on a generated demo: sets up (ffmpeg, ONNX Runtime), builds endosfm in release mode,
# renders a synthetic colonoscopy video with exact ground truth, reconstructs it with
# `endosfm reconstruct`, and evaluates the result against the truth.
#
#   scripts/demo.sh                    # easy_pinhole scene, 90 frames, into out/demo
#   SCENE=c3vd_fisheye FRAMES=120 OUT=out/fisheye scripts/demo.sh
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
SCENE="${SCENE:-easy_pinhole}"
FRAMES="${FRAMES:-90}"
OUT="${OUT:-out/demo}"

scripts/setup.sh
cargo build --release --locked -p endosfm
BIN=target/release/endosfm

if [ ! -f "$OUT/scene/summary.json" ]; then
  "$BIN" scene render "scenes/$SCENE.toml" --out "$OUT/scene" --frames "$FRAMES"
fi
# The scene's calibration, from its ground-truth COLMAP model (cameras.txt: ID MODEL W H PARAMS...).
read -r MODEL PARAMS < <(awk '!/^#/ && NF > 4 { p = $5; for (i = 6; i <= NF; i++) p = p "," $i; print $2, p; exit }' \
  "$OUT/scene/sparse/0_text/cameras.txt")

"$BIN" reconstruct "$OUT/scene/video.mp4" --out "$OUT/run" --camera "$MODEL" --camera-params "$PARAMS"
"$BIN" db info "$OUT/run/database.db"
"$BIN" eval gt "$OUT/run" --scene-gt "$OUT/scene" --json "$OUT/eval_gt.json"
if [ -f "$OUT/run/sparse/0/points.ply" ]; then
  "$BIN" ply inspect "$OUT/run/sparse/0/points.ply" --png "$OUT/points.png"
fi
echo "demo: models in $OUT/run/sparse/, database $OUT/run/database.db, evaluation $OUT/eval_gt.json"
