#!/usr/bin/env bash
# Sets up everything the tests need (ffmpeg, ONNX Runtime, the pycolmap oracle venv) and runs the whole
# test suite. CI (.ci/run) calls exactly this.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
scripts/setup.sh --test
scripts/slurm/start.sh || echo "[slurm] not running: tests/batch.rs will fail and say why" >&2
# Oracle-backed tests fail instead of skipping when their tools are missing.
export ENDOSFM_REQUIRE_ORACLES=1
export ENDOSFM_PYTHON="$PWD/.endosfm/venv/bin/python"
# The training package's venv (torch), for tests/training_smoke.rs.
export ENDOSFM_TRAIN_PYTHON="$PWD/.endosfm/venv-export/bin/python"
cargo test --workspace --locked "$@"
