#!/usr/bin/env bash
# One-command, idempotent setup: system packages for CPU rendering, .venv, package + test, ray and lerobot extras,
# and a proof that SAPIEN finds a render device. A second run only re-checks (seconds).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT="$(pwd)"
VENV="$ROOT/.venv"
STAMP="$VENV/.hifvla-setup-stamp"
say() { printf '\033[1m[setup]\033[0m %s\n' "$*"; }

have_nvidia() { command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; }

as_root() { if [ "$(id -u)" = 0 ]; then "$@"; else sudo "$@"; fi; }

mesa_version() { dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null | sed -E 's/^[0-9]+://; s/[-+~].*//'; }

version_ge() { [ "$(printf '%s\n%s\n' "$2" "$1" | sort -V | head -1)" = "$2" ]; }

# --- 1. system packages: Vulkan lavapipe from Mesa >= 24.3 (SAPIEN needs VK_KHR_external_semaphore_fd) ---
if have_nvidia; then
    say "NVIDIA GPU present: skipping Mesa lavapipe (SAPIEN renders on the GPU)"
elif command -v dpkg >/dev/null 2>&1; then
    mv="$(mesa_version || true)"
    if [ -n "$mv" ] && version_ge "$mv" 24.3 && dpkg -s libvulkan1 >/dev/null 2>&1; then
        say "mesa-vulkan-drivers $mv already installed"
    else
        . /etc/os-release
        if [ "${VERSION_CODENAME:-}" = bookworm ]; then
            src=/etc/apt/sources.list.d/bookworm-backports.sources
            if [ ! -f "$src" ]; then
                say "adding bookworm-backports (Debian 12 ships Mesa 22.3, SAPIEN needs >= 24.3)"
                uri="$(awk '/^URIs:/{print $2; exit}' /etc/apt/sources.list.d/debian.sources 2>/dev/null || true)"
                uri="${uri:-http://deb.debian.org/debian}"
                printf 'Types: deb\nURIs: %s\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' "$uri" \
                    | as_root tee "$src" >/dev/null
            fi
            as_root apt-get update -qq
            as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1
        else
            as_root apt-get update -qq
            as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mesa-vulkan-drivers libvulkan1
        fi
        say "installed mesa-vulkan-drivers $(mesa_version)"
    fi
fi

# headless Chromium for the viewer's browser tests and screenshots (`playwright install` cannot download here)
if ! command -v chromium >/dev/null 2>&1 && command -v apt-get >/dev/null 2>&1; then
    say "installing chromium (viewer tests)"
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium
fi

# --- 2. virtual environment with the package (editable) and the test extra ---
PY="${PYTHON:-python3}"
[ -x "$VENV/bin/python" ] || { say "creating $VENV"; "$PY" -m venv "$VENV"; }
want="$(cat pyproject.toml scripts/setup.sh scripts/install_torch.sh | sha256sum | cut -d' ' -f1)"
if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$want" ]; then
    say "python packages up to date (delete $STAMP to force a reinstall)"
else
    "$VENV/bin/python" -m pip install -q --upgrade pip
    bash scripts/install_torch.sh "$VENV"  # the CPU build where there is no GPU; says which
    say "installing hifvla-ms[test,ray,lerobot] (editable; Ray and pyarrow/pandas for the --ray and LeRobot-export tests)"
    "$VENV/bin/pip" install -q -e ".[test,ray,lerobot]"
    echo "$want" > "$STAMP"
fi

# --- 3. prove that SAPIEN finds a render device ---
if ! "$VENV/bin/python" -m hifvla_ms.envs.render_check; then
    cat >&2 <<'MSG'
[setup] SAPIEN found no render device.
  On Debian 12 (CPU only): install Mesa >= 24.3 lavapipe from bookworm-backports:
      echo 'deb http://deb.debian.org/debian bookworm-backports main' | sudo tee /etc/apt/sources.list.d/backports.list
      sudo apt-get update && sudo apt-get install -t bookworm-backports mesa-vulkan-drivers libvulkan1
  With an NVIDIA GPU: install the NVIDIA driver with its Vulkan ICD (libnvidia-gl / nvidia_icd.json).
MSG
    exit 1
fi
say "ready: $VENV"
