#!/usr/bin/env bash
# Set-up for rtfit: a libLLVM >= 17 for Dr.Jit's CPU backend, then .venv with rtfit editable.
# The installed packages are byte-compiled once, here, in parallel: where PYTHONDONTWRITEBYTECODE
# is set, Python would otherwise compile JAX's sources again at every start of every process.
set -euo pipefail
cd "$(dirname "$0")/.."

have_llvm() {
    local d f
    for d in /usr/lib/x86_64-linux-gnu /usr/lib/aarch64-linux-gnu /usr/lib64 /usr/lib /usr/local/lib; do
        for f in "$d"/libLLVM-{17,18,19,20,21,22}.so "$d"/libLLVM.so.{17,18,19,20,21,22}*; do
            [ -e "$f" ] && return 0
        done
    done
    [ -n "${DRJIT_LIBLLVM_PATH:-}" ] && [ -e "$DRJIT_LIBLLVM_PATH" ] && return 0
    return 1
}

if ! have_llvm; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "setup: installing libllvm19 (Dr.Jit's CPU backend needs LLVM >= 17)"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19 >/dev/null
    else
        echo "setup: no libLLVM >= 17 found; install it first: sudo apt-get install libllvm19" >&2
        exit 1
    fi
fi

PYTHON=${PYTHON:-}
if [ -z "$PYTHON" ]; then
    for p in python3.11 python3; do
        if command -v "$p" >/dev/null && "$p" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then
            PYTHON=$p; break
        fi
    done
fi
[ -n "$PYTHON" ] || { echo "setup: Python 3.11 is required" >&2; exit 1; }

if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install -q --disable-pip-version-check --no-compile -e '.[test,bench]'
site=$(.venv/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
.venv/bin/python -m compileall -q -j 0 "$site" >/dev/null \
    || echo "setup: some installed files were not byte-compiled; they compile when imported"
echo "setup: done (.venv ready)"
