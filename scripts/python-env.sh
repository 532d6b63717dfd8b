#!/usr/bin/env bash
# Create (or update) the Python environment for the tests against real
# MAVLink peers: a venv under target/pyenv with the pinned pymavlink and
# pytest of tests/python/requirements.txt, and MAVProxy
# (tests/python/requirements-mavproxy.txt) for manual checks.
#
#   scripts/python-env.sh               # tests + MAVProxy
#   scripts/python-env.sh --tests-only  # just what the tests need
#
# Idempotent: each requirements file is installed once; a stamp file beside
# the venv holds the hash of what was installed, and nothing is downloaded
# while it matches. Prints the venv's python path as its last line.
set -euo pipefail
cd "$(dirname "$0")/.."

venv=target/pyenv
reqs=(tests/python/requirements.txt)
if [[ "${1:-}" != "--tests-only" ]]; then
  reqs+=(tests/python/requirements-mavproxy.txt)
fi

if [[ ! -x "$venv/bin/python" ]]; then
  mkdir -p target
  "${PYTHON:-python3}" -m venv "$venv"
fi
for r in "${reqs[@]}"; do
  stamp="$venv/.installed-$(basename "$r").sha256"
  want=$(sha256sum "$r" | cut -d' ' -f1)
  if [[ -f "$stamp" ]] && grep -qx "$want" "$stamp"; then
    continue
  fi
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$r" >&2
  echo "$want" > "$stamp"
done
echo "$venv/bin/python"
