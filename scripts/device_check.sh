#!/usr/bin/env bash
# GPU-backend check for a lent device machine (H100/H200). Keep it under 8 minutes.
# The device has Python 3.12 + torch (CUDA) but no mani-skill/sapien/torchrl: carry wheels in
# wheels/ (see README "GPU notes") and install them offline first.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-/tmp/device_out}"; mkdir -p "$OUT"
if [ -d wheels ]; then python3 -m pip install -q --no-index --find-links wheels mani-skill sapien torchrl tensordict av 2>&1 | tail -3; fi
export PYTHONPATH="$(pwd)"
nvidia-smi -L | tee "$OUT/gpu.txt"
# One physx_cuda env per process: PhysX GPU cannot be re-initialised inside a process.
for n in 16 256; do
  for obs in state rgb; do
    python3 - "$n" "$obs" <<'PY' 2>&1 | tee -a "$OUT/gpu_env.txt"
import sys, time, torch
from hifvla_ms.envs import make_env
from torchrl.envs.utils import check_env_specs
n, obs = int(sys.argv[1]), sys.argv[2]
env = make_env("PushCube-v1", num_envs=n, backend="gpu", obs=obs, image_size=128, seed=0)
if n == 16:
    check_env_specs(env)
td = env.reset(); t = time.perf_counter()
for _ in range(50):
    td = env.rand_step(td)["next"]
torch.cuda.synchronize()
print(f"gpu N={n} obs={obs}: {50 * n / (time.perf_counter() - t):.0f} env-steps/s")
env.close()
PY
  done
done
