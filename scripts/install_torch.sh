#!/usr/bin/env bash
# Install torch==$TORCH_VERSION into the venv $1 unless it already imports there, choosing the build:
#   NVIDIA GPU    -> the configured index (its Linux wheel is the CUDA build)
#   no GPU        -> PyTorch's CPU index ($TORCH_CPU_INDEX), passed explicitly: on Linux the public
#                    index's torch is the multi-GB CUDA build
#   CPU index unreachable -> the configured index, with a warning if that gives a CUDA build
# and say which build was installed. Sourced by scripts/setup.sh; runnable alone (tests/test_install.py).
set -euo pipefail
VENV="$1"
TORCH_VERSION="${TORCH_VERSION:-2.13.0}"
TORCH_CPU_INDEX="${TORCH_CPU_INDEX:-https://download.pytorch.org/whl/cpu}"
say() { printf '\033[1m[setup]\033[0m %s\n' "$*"; }
have_nvidia() { command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; }
reachable() { "$VENV/bin/python" -c 'import sys, urllib.request; urllib.request.urlopen(sys.argv[1], timeout=10)' "$1" >/dev/null 2>&1; }

if "$VENV/bin/python" -c "import torch" >/dev/null 2>&1; then
    exit 0
fi
if have_nvidia; then
    say "installing torch==$TORCH_VERSION (CUDA build, configured index)"
    "$VENV/bin/pip" install -q "torch==$TORCH_VERSION"
elif reachable "$TORCH_CPU_INDEX/torch/"; then
    say "installing torch==$TORCH_VERSION from $TORCH_CPU_INDEX (no GPU: the CPU build)"
    "$VENV/bin/pip" install -q --index-url "$TORCH_CPU_INDEX" "torch==$TORCH_VERSION"
else
    say "$TORCH_CPU_INDEX is unreachable: installing torch==$TORCH_VERSION from the configured index"
    "$VENV/bin/pip" install -q "torch==$TORCH_VERSION"
fi
build="$("$VENV/bin/python" -c 'import torch; print(torch.__version__, "CUDA " + torch.version.cuda if torch.version.cuda else "CPU")')"
say "installed torch $build build"
case "$build" in
    *CUDA*) have_nvidia || say "warning: that is a CUDA build on a machine without a GPU (large, unused); point TORCH_CPU_INDEX at a reachable CPU index and delete $VENV to reinstall" ;;
esac
