#!/usr/bin/env bash
# Outputs-unchanged check for refactors (docs/BENCHMARKS.md, issue #24): reconstructs a fixed set of
# rendered scenes with a given endosfm binary and prints one md5 line per model file and per
# database table, so that two binaries' outputs can be compared with `diff`.
#
#   scripts/bench/md5_check.sh render BIN REFDIR      # once: the reference renders (4 bundled scenes,
#                                                     # 40 frames at half scale, and the demo's 90 frames)
#   scripts/bench/md5_check.sh run BIN REFDIR OUT > a.md5
#   diff a.md5 b.md5                                  # empty: the same models and databases
#
# The database's wall-time table (endosfm_extract_runs) is left out: it records seconds.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
mode=${1:?usage: md5_check.sh render BIN REFDIR | run BIN REFDIR OUT}
BIN=$(realpath "${2:?binary}")
REF=${3:?reference folder}
SCENES="easy_pinhole c3vd_fisheye hard long"
case "$mode" in
  render)
    for s in $SCENES; do
      "$BIN" -q scene render "$s" --frames 40 --scale 0.5 --out "$REF/$s" --no-mesh
    done
    "$BIN" -q scene render scenes/easy_pinhole.toml --frames 90 --out "$REF/demo" --no-mesh
    ;;
  run)
    OUT=${4:?output folder}
    mkdir -p "$OUT"
    for s in $SCENES demo; do
      rm -rf "${OUT:?}/$s"
      args=()
      if [ "$s" = demo ]; then
        # The demo runs with the scene's camera, as scripts/demo.sh does.
        cams="$REF/$s/sparse/0_text/cameras.txt"
        args=(--camera "$(awk '!/^#/ && NF {print $2; exit}' "$cams")"
              --camera-params "$(awk '!/^#/ && NF {for (i = 5; i <= NF; i++) printf "%s%s", $i, (i < NF ? "," : ""); exit}' "$cams")")
      fi
      "$BIN" -q reconstruct "$REF/$s/video.mp4" --out "$OUT/$s" "${args[@]}" > "$OUT/$s.log" 2>&1 \
        || echo "FAIL $s (see $OUT/$s.log)"
      (cd "$OUT/$s" && md5sum sparse/*/*.bin 2>/dev/null | sed "s|^|$s |")
      for t in $(sqlite3 "$OUT/$s/database.db" "SELECT name FROM sqlite_master WHERE type='table' ORDER BY name"); do
        [ "$t" = endosfm_extract_runs ] && continue
        echo "$s table:$t $(sqlite3 "$OUT/$s/database.db" "SELECT * FROM $t" | md5sum | cut -c1-32)"
      done
    done
    ;;
  *) echo "unknown mode $mode" >&2; exit 2 ;;
esac
