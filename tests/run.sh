#!/usr/bin/env bash
# The whole test suite, as README.md gives it: installs the independent Python readers
# (pydicom, nibabel, mcap, rosbags, Pillow, jsonschema, lark, pyarrow, polars, DuckDB) into
# .venv, then runs cargo test with the JPEG-LS decoder (feature `jpeg-ls`: CharLS, built from
# C++ source by cmake, which comes from PyPI into .venv too, so no system package is needed).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
.venv/bin/python -m pip install --quiet --no-cache-dir --disable-pip-version-check -r tests/python/requirements.txt
export ARTHROCUT_PYTHON="$PWD/.venv/bin/python"
export PATH="$PWD/.venv/bin:$PATH"
cargo test --locked --features jpeg-ls
