#!/bin/sh
# Every step that builds coexist's runtime: a virtual environment at $1 holding the project from
# $2. The Dockerfile RUNs this very script in its build stage, and tests/deploy/test_docker_files.py
# runs it into a temporary directory on this machine, so the image's build and the tested build
# cannot drift apart.
#
#   build-steps.sh VENV SOURCE_DIR
#
# COEXIST_EXTRAS   extras to install (default: serve,compiled,postgres, a serving replica; a training
#                  image adds train, and distributed for Ray: serve,train,postgres,distributed)
# COEXIST_TORCH_INDEX
#                  a wheel index holding the CPU build of torch. On a normal build host (the
#                  Dockerfile) this is the PyTorch CPU wheel index; on this project's machines the
#                  CPU build of torch==2.13.0 is a local file that pip finds by its configured
#                  find-links, so the variable stays unset and the step installs offline.
# PYTHON           the interpreter to build the environment with (default: python3.11)
# COEXIST_TRIM_TORCH
#                  1: remove torch's C++ headers and test programs (the image sets it)
set -eu

VENV=${1:?usage: build-steps.sh VENV SOURCE_DIR}
SOURCE=${2:?usage: build-steps.sh VENV SOURCE_DIR}
EXTRAS=${COEXIST_EXTRAS:-serve,compiled,postgres}
PYTHON=${PYTHON:-python3.11}

# pip's own configuration, when the image build hands it in as secrets (docs/deploying.md): a
# pip.conf (index, find-links, trusted hosts) and a CA bundle for a TLS-intercepting proxy.
if [ -s /run/secrets/pipconf ]; then export PIP_CONFIG_FILE=/run/secrets/pipconf; fi
if [ -s /run/secrets/pipcert ]; then export PIP_CERT=/run/secrets/pipcert; fi

"$PYTHON" -m venv "$VENV"
# Every package at the version requirements.lock.txt pins; the venv's own pip is used as it is.
LOCK="$SOURCE/requirements.lock.txt"
PIP="$VENV/bin/python -m pip --no-input"

# torch first and pinned, alone: any other resolution of it pulls a multi-GB CUDA build.
if [ -n "${COEXIST_TORCH_INDEX:-}" ]; then
  # its dependencies come from the ordinary index, at the lock's versions, with the project below
  $PIP install --quiet --no-deps --index-url "$COEXIST_TORCH_INDEX" torch==2.13.0
else
  $PIP install --quiet -c "$LOCK" torch==2.13.0
fi

# The project itself, not editable: the environment must not point back at the source tree.
$PIP install --quiet -c "$LOCK" "$SOURCE[$EXTRAS]"
# COEXIST_TRIM_TORCH=1 (the Dockerfile's): drop what only building or testing C++ against torch
# uses (headers, C++ test programs, protoc), about 190 MB that no coexist process ever opens.
if [ "${COEXIST_TRIM_TORCH:-0}" = 1 ]; then
  TORCH=$("$VENV/bin/python" -c "import os, importlib.util as u; print(os.path.dirname(u.find_spec('torch').origin))")
  rm -rf "$TORCH/include" "$TORCH/test"
  find "$TORCH/bin" -maxdepth 1 -type f ! -name torch_shm_manager -delete
fi
"$VENV/bin/python" -c "import torch, sys; assert torch.__version__.startswith('2.13.0'), torch.__version__"
"$VENV/bin/coexist" --help >/dev/null
