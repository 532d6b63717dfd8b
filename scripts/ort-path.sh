#!/usr/bin/env bash
# Print the path of the ONNX Runtime shared library of the pinned
# onnxruntime wheel in target/pyenv (created by scripts/python-env.sh),
# for ORT_DYLIB_PATH:   export ORT_DYLIB_PATH=$(scripts/ort-path.sh)
set -euo pipefail
cd "$(dirname "$0")/.."
py=target/pyenv/bin/python
if [[ ! -x "$py" ]] || ! "$py" -c 'import onnxruntime' 2>/dev/null; then
  py=$(scripts/python-env.sh --tests-only)
fi
"$py" - <<'PY'
import glob, os, onnxruntime
capi = os.path.join(os.path.dirname(onnxruntime.__file__), "capi")
libs = sorted(glob.glob(os.path.join(capi, "libonnxruntime.so*")))
if not libs:
    raise SystemExit(f"no libonnxruntime in {capi}")
print(os.path.abspath(libs[-1]))
PY
