#!/usr/bin/env bash
# Create the project's virtual environment in .venv and install ahs into it.
#
# Dr.Jit 1.5 (the AD/JIT compiler under Mitsuba 3) needs LLVM >= 16 for its CPU
# backend: with LLVM 15 (Debian 12's default) every kernel that uses a min/max
# aborts the whole process.  When no libLLVM >= 16 is found, this script installs
# Debian's libllvm19 (as root, with apt-get).  On other systems install LLVM 16+
# yourself, or point DRJIT_LIBLLVM_PATH at a libLLVM.so of version 16 or newer.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
VENV=${VENV:-.venv}

"$PY" - <<'PYEOF' || { echo "ahs: Python 3.11 or newer is needed (found $("$PY" --version 2>&1))" >&2; exit 1; }
import sys
sys.exit(0 if sys.version_info >= (3, 11) else 1)
PYEOF

llvm_major() {
    # Largest major version of a libLLVM shared library the dynamic loader can find.
    { ldconfig -p 2>/dev/null | grep -oE 'libLLVM-?[0-9]+' ;
      ls /usr/lib/*/libLLVM* /usr/lib/libLLVM* /usr/lib/llvm-*/lib/libLLVM* 2>/dev/null | grep -oE 'libLLVM-?[0-9]+' ; } \
        | grep -oE '[0-9]+$' | sort -n | tail -1
}

if [ -n "${DRJIT_LIBLLVM_PATH:-}" ]; then
    echo "ahs setup: using DRJIT_LIBLLVM_PATH=$DRJIT_LIBLLVM_PATH"
else
    major=$(llvm_major || true)
    if [ -z "$major" ] || [ "$major" -lt 16 ]; then
        echo "ahs setup: LLVM ${major:-none} found; Dr.Jit needs >= 16, installing Debian's libllvm19"
        if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
            apt-get update -qq
            DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19 >/dev/null
        else
            echo "ahs setup: cannot install libllvm19 here (needs apt-get as root)." >&2
            echo "  Install LLVM >= 16 and/or set DRJIT_LIBLLVM_PATH to its libLLVM.so, then rerun." >&2
            exit 1
        fi
    fi
fi

# Headless Chromium checks that generated reports render (tests/report) and prints
# them to PDF (ahs report --pdf).  Optional: without it those tests skip.
if ! command -v chromium >/dev/null 2>&1 && ! command -v chromium-browser >/dev/null 2>&1; then
    if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
        echo "ahs setup: installing Debian's chromium (headless report checks)"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null \
            || echo "ahs setup: chromium could not be installed; the report rendering tests will skip" >&2
    else
        echo "ahs setup: no chromium (needs apt-get as root); the report rendering tests will skip" >&2
    fi
fi

if [ ! -x "$VENV/bin/python" ]; then
    "$PY" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --disable-pip-version-check --upgrade pip
"$VENV/bin/python" -m pip install -q --disable-pip-version-check -e ".[test]"
echo "ahs setup: environment ready in $VENV"
