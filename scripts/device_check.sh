#!/usr/bin/env bash
# GPU-backend check for a lent device machine (H100/H200), under 8 minutes:
#   1. physx_cuda with many envs for each of our tasks: check_env_specs, state and RGB stepping,
#      partial resets, and the batched expert's success;
#   2. GPU motion extraction (BlockMatchMotion on CUDA) throughput;
#   3. evaluator throughput with the expert on physx_cuda.
# The device has Python 3.12 + CUDA torch but no mani-skill/sapien/torchrl/av (REFERENCE.md s7):
# carry cp312 wheels in wheels/ (64 MiB per call in total: trim mani-skill's robot assets to the
# Panda) and they are installed offline first. Results go to $OUT (default /tmp/device_out).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-/tmp/device_out}"; mkdir -p "$OUT"
if [ -d wheels ]; then python3 -m pip install -q --no-index --find-links wheels mani-skill sapien torchrl tensordict av 2>&1 | tail -3; fi
export PYTHONPATH="$(pwd)"
nvidia-smi -L | tee "$OUT/gpu.txt"

# One physx_cuda env per process: PhysX GPU cannot be re-initialised inside a process.
TASKS=$(python3 -c "from hifvla_ms.envs import our_task_ids; print(*our_task_ids())")  # the registry
for task in $TASKS; do
  for n in 64 512; do
    timeout 120 python3 - "$task" "$n" <<'PY' 2>&1 | tee -a "$OUT/gpu_tasks.txt" || echo "FAILED $task N=$n" | tee -a "$OUT/gpu_tasks.txt"
import sys, time, torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs
from hifvla_ms.envs import make_env
from hifvla_ms.policies import ExpertPolicy
task, n = sys.argv[1], int(sys.argv[2])
env = make_env(task, num_envs=n, backend="gpu", obs="rgb" if n <= 64 else "state", cameras=("base",), image_size=128, seed=0)
if n == 64:
    check_env_specs(env)
policy = ExpertPolicy(task, n, device="cuda")
td = env.reset(); steps = 0; t = time.perf_counter(); success = torch.zeros(n, dtype=torch.bool, device=td.device)
horizon = env.max_episode_steps
for _ in range(horizon):
    td = env.step(policy(td))["next"]; steps += n
    success |= td["info", "success"]
torch.cuda.synchronize()
print(f"{task} N={n}: {steps / (time.perf_counter() - t):.0f} env-steps/s, expert success {success.float().mean():.1%}")
mask = torch.zeros(n, 1, dtype=torch.bool, device=td.device); mask[1] = True
td = env.reset(td.set("_reset", mask).set("reset_seed", torch.arange(n, device=td.device)))
assert int(td["info", "elapsed_steps"][1]) == 0 and int(td["info", "elapsed_steps"][0]) == horizon, "partial reset"
env.close()
PY
  done
done

timeout 120 python3 - <<'PY' 2>&1 | tee "$OUT/gpu_motion.txt"
import time, torch
from hifvla_ms.motion import BlockMatchMotion
for n in (64, 1024):
    prev = torch.randint(0, 255, (n, 3, 256, 256), dtype=torch.uint8, device="cuda")
    curr = torch.roll(prev, shifts=(2, 3), dims=(2, 3))
    bm = BlockMatchMotion(radius=7)
    bm(prev, curr); torch.cuda.synchronize(); t = time.perf_counter()
    for _ in range(5):
        bm(prev, curr)
    torch.cuda.synchronize()
    print(f"blockmatch 256 px N={n}: {5 * n / (time.perf_counter() - t):.0f} frames/s")
PY

timeout 200 python3 -m hifvla_ms.eval --policy expert --task PressButtonsInOrder-v1 --episodes-per-task 50 \
    --num-envs 50 --backend gpu --out "$OUT/eval_gpu" 2>&1 | tail -3 | tee "$OUT/gpu_eval.txt"
