#!/usr/bin/env bash
# Makes the Python environment of the LIBERO tools: tools/libero/make_venv.sh DIR
#
# DIR gets a venv with tools/libero/requirements.txt (LIBERO with its assets and init states,
# MuJoCo 2.3.7, the openpi client, pyarrow). Rendering also needs `apt-get install -y
# libosmesa6` (or a working EGL), and the dataset writer needs the ffmpeg CLI. Re-running it on
# a finished venv does nothing (the requirements' hash is kept in DIR/.strata-requirements).
# The interpreter is $PYTHON, else python3.11, else python3 (it must be CPython 3.10 or 3.11).
set -euo pipefail
if [ $# -ne 1 ]; then
    echo "usage: $0 DIR" >&2
    exit 2
fi
dir=$1
here=$(cd "$(dirname "$0")" && pwd)
req="$here/requirements.txt"
stamp="$dir/.strata-requirements"
want=$(sha256sum "$req" | cut -d' ' -f1)
if [ -x "$dir/bin/python" ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
    exit 0
fi
py=${PYTHON:-}
if [ -z "$py" ]; then
    if command -v python3.11 >/dev/null; then py=python3.11; else py=python3; fi
fi
if ! "$py" -c 'import sys; sys.exit(0 if sys.version_info[:2] in ((3, 10), (3, 11)) else 1)'; then
    echo "$0: $py is $("$py" --version 2>&1); MuJoCo 2.3.7 needs CPython 3.10 or 3.11 (set PYTHON)" >&2
    exit 1
fi
rm -f "$stamp"
"$py" -m venv "$dir"
"$dir/bin/python" -m pip install -q --disable-pip-version-check -r "$req"
# Imports everything the tools use, so a broken install fails here and not in the first test.
check='import libero.libero.envs, openpi_client, pyarrow.parquet, PIL, typing_extensions'
if ! MUJOCO_GL=${MUJOCO_GL:-osmesa} "$dir/bin/python" -c "$check" >/dev/null 2>&1; then
    echo "$0: the new venv fails to import the LIBERO tools' packages:" >&2
    MUJOCO_GL=${MUJOCO_GL:-osmesa} "$dir/bin/python" -c "$check" >&2 || true
    exit 1
fi
echo "$want" > "$stamp"
