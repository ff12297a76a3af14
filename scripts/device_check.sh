#!/usr/bin/env bash
# GPU-backend check for a lent device machine (H100/H200). It ASSERTS; every check writes a line to
# $OUT/results.txt and the run ends with $OUT/summary.md. Budget: under 8 minutes.
#
# The device has Python 3.12 + CUDA torch but no mani-skill/sapien/torchrl/tensordict/av (REFERENCE.md
# s7): carry `.devbundle/` (make device-bundle; make device-bundle-check proves it complete offline)
# and, if `ldconfig -p | grep libvulkan` is empty there, the Vulkan loaders in `.gl/` (device notes).
#
# Not run on a GPU yet: no device was lent to the session that wrote it.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-/tmp/device_out}"; mkdir -p "$OUT"
RESULTS="$OUT/results.txt"; : > "$RESULTS"
if [ -d .gl ]; then for f in .gl/*.deb; do dpkg -x "$f" /; done; ldconfig; fi
if [ -d .devbundle ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .devbundle/*.whl || exit 1
  export PYTHONPATH="/tmp/site:$(pwd)"
else
  export PYTHONPATH="$(pwd)"
fi
nvidia-smi -L | tee "$OUT/gpu.txt"
FAILED=0
check() {  # check NAME TIMEOUT_S CMD...: run CMD, record pass/fail and its last output line
  local name=$1 limit=$2; shift 2
  local t0=$SECONDS
  if timeout "$limit" "$@" > "$OUT/$name.log" 2>&1; then status=PASS; else status=FAIL; FAILED=1; fi
  echo "$status $name ($((SECONDS - t0)) s): $(tail -1 "$OUT/$name.log")" | tee -a "$RESULTS"
}

# 1. The batched expert solves >= 90% of each task at N=64 (one physx_cuda env per process: PhysX GPU
#    cannot be re-initialised inside a process).
TASKS=$(python3 -c "from hifvla_ms.envs import our_task_ids; print(*our_task_ids())")  # the registry
for task in $TASKS; do
  check "expert_$task" 120 python3 - "$task" <<'PY'
import sys, torch
from hifvla_ms.envs import make_env
from hifvla_ms.policies import ExpertPolicy
task, n = sys.argv[1], 64
env = make_env(task, num_envs=n, backend="gpu", obs="state", seed=0)
policy = ExpertPolicy(task, n, device=env.device)
td = env.reset(); success = torch.zeros(n, dtype=torch.bool, device=env.device)
for _ in range(env.max_episode_steps):
    td = env.step(policy(td))["next"]; success |= td["info", "success"]
rate = success.float().mean().item()
assert rate >= 0.9, f"{task}: expert success {rate:.1%} < 90% at N={n}"
print(f"{task}: expert success {rate:.1%} at N={n}")
PY
done

# 2. A partial reset gives env 1 its seed's initial state and leaves env 0 (state and latched targets) alone;
# 3. frames at step t are unchanged after step t+1 and differ from t+1 while the arm moves.
check partial_reset_and_frames 120 python3 - <<'PY'
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp
from hifvla_ms.envs import make_env
from hifvla_ms.policies import ExpertPolicy
task, n = "PressButtonsInOrder-v1", 4
env = make_env(task, num_envs=n, backend="gpu", obs="rgb", cameras=("base",), image_size=128, seed=0)
policy = ExpertPolicy(task, n, device=env.device)
seeds = torch.arange(100, 100 + n, device=env.device)
td = env.reset(TensorDict({"reset_seed": seeds}, batch_size=[n], device=env.device))
initial = td["privileged"].clone()
frames = []
for _ in range(20):
    out = env.step(policy(td)); frames.append((out["next", "rgb", "base"], out["next", "rgb", "base"].clone()))
    td = step_mdp(out)
for (live, copy) in frames:
    assert torch.equal(live, copy), "a returned frame changed after later steps (render-buffer aliasing)"
assert not torch.equal(frames[-2][1], frames[-1][1]), "consecutive frames identical while the arm moves"
before = td["privileged"].clone(); subgoals = td["info", "subgoals"].clone()
mask = torch.zeros(n, 1, dtype=torch.bool, device=env.device); mask[1] = True
td = env.reset(td.set("_reset", mask).set("reset_seed", seeds))
after = td["privileged"]
for key in after.keys():
    assert torch.allclose(after[key][1], initial[key][1], atol=1e-4), f"env 1 {key} is not its seed's initial state"
    assert torch.equal(after[key][0], before[key][0]), f"env 0 {key} changed on env 1's reset"
assert torch.equal(td["info", "subgoals"][0], subgoals[0]), "env 0's latched subgoals changed"
print("partial reset and frame copies ok")
PY

# 4. The same seed's first RGB frame on GPU and CPU agree closely.
check gpu_cpu_first_frame 180 python3 - <<'PY'
import torch
from hifvla_ms.envs import make_env
def first(backend):
    env = make_env("PressButtonsInOrder-v1", num_envs=1, backend=backend, obs="rgb", cameras=("base",), image_size=128, seed=7)
    try:
        return env.reset()["rgb", "base"][0].float().cpu()
    finally:
        env.close()
if __name__ == "__main__":
    gpu, cpu = first("gpu"), first("cpu")
    diff = (gpu - cpu).abs().mean().item()
    assert diff < 8.0, f"mean abs difference {diff:.2f} of 255 between GPU and CPU first frames"
    print(f"first frame GPU vs CPU: mean abs difference {diff:.2f} / 255")
PY

# 5. An evaluation with refills: 50 episodes on 16 envs, two videos.
check eval_refills 240 python3 -m hifvla_ms.eval --policy expert --task PressButtonsInOrder-v1 \
    --episodes-per-task 50 --num-envs 16 --backend gpu --video 2 --out "$OUT/eval_gpu"
check eval_results 30 python3 -c "
import json; r = json.load(open('$OUT/eval_gpu/results.json'))
eps = [e for t in r['tasks'] for e in t['per_episode']] if isinstance(r['tasks'], list) else [e for t in r['tasks'].values() for e in t['per_episode']]
assert len(eps) == 50, len(eps); print(f'{len(eps)} episodes, success {sum(e[\"success_once\"] for e in eps) / 50:.0%}')"

# 6. A collection of 16 episodes at N=16 with motion, which then validates.
check collect 240 python3 -m hifvla_ms.collect --task PressButtonsInOrder-v1 --num-episodes 16 --num-envs 16 \
    --backend gpu --cameras base --image-size 128 --motion mpeg4 --out "$OUT/collect_gpu"
check validate 60 python3 -m hifvla_ms.data validate "$OUT/collect_gpu"

# 7. Throughput at N=256 (state) and N=64 (RGB, 128 px), env-steps/s.
for spec in "state 256" "rgb 64"; do
  set -- $spec
  check "throughput_$1_$2" 120 python3 - "$1" "$2" <<'PY'
import sys, time, torch
from hifvla_ms.envs import make_env
obs, n = sys.argv[1], int(sys.argv[2])
env = make_env("PressButtonsInOrder-v1", num_envs=n, backend="gpu", obs=obs, cameras=("base",), image_size=128, seed=0)
td = env.reset()
for _ in range(5):
    td = env.rand_step(td)["next"]
torch.cuda.synchronize(); t0 = time.perf_counter()
for _ in range(50):
    td = env.rand_step(td)["next"]
torch.cuda.synchronize()
print(f"{obs} N={n}: {50 * n / (time.perf_counter() - t0):.0f} env-steps/s")
PY
done

# 8. GPU block matching against the CPU codec on the same rendered (GPU) frames; and GPU against CPU
#    block matching on them (the same torch code: they must agree to rounding).
check blockmatch_vs_codec 120 python3 - <<'PY'
import numpy as np, torch
from torchrl.envs.utils import step_mdp
from hifvla_ms.envs import make_env
from hifvla_ms.motion import BlockMatchMotion, extract_video
from hifvla_ms.motion.metrics import motion_agreement
from hifvla_ms.policies import ExpertPolicy
task = "PressButtonsInOrder-v1"
env = make_env(task, num_envs=4, backend="gpu", obs="rgb", cameras=("base",), image_size=256, seed=0)
policy = ExpertPolicy(task, 4, device=env.device)
td = env.reset(); frames = [td["rgb", "base"][0]]
for _ in range(40):
    out = env.step(policy(td)); frames.append(out["next", "rgb", "base"][0]); td = step_mdp(out)
gpu_frames = torch.stack(frames).permute(0, 3, 1, 2)  # [T+1, 3, H, W] on the GPU
bm = BlockMatchMotion(radius=16, normalize=False)
on_gpu = bm(gpu_frames[:-1], gpu_frames[1:]).cpu().numpy()
cpu_frames = gpu_frames.cpu()
on_cpu = bm(cpu_frames[:-1], cpu_frames[1:]).numpy()
codec = extract_video(cpu_frames.permute(0, 2, 3, 1).numpy(), codec="mpeg4", normalize=False)[1:]
same = motion_agreement(on_cpu, on_gpu)
vs_codec = motion_agreement(codec, on_gpu)
assert same["epe_all_px"] < 0.05, f"GPU and CPU block matching differ: {same}"
# CPU figure on rendered rollouts (README, motion_agreement.py): cosine 0.74-0.81 on moving blocks.
assert vs_codec["moving_fraction"] > 0 and vs_codec["cos_moving"] > 0.6, f"GPU block matching vs codec: {vs_codec}"
print(f"GPU blockmatch vs CPU codec: EPE moving {vs_codec['epe_moving_px']:.2f} px, cosine {vs_codec['cos_moving']:.2f}; vs CPU blockmatch EPE {same['epe_all_px']:.3f} px")
PY

{
  echo "# Device check"; echo; echo "GPU: $(head -1 "$OUT/gpu.txt")"; echo
  echo "| result | check |"; echo "|---|---|"
  sed -E 's/^(PASS|FAIL) (.*)$/| \1 | \2 |/' "$RESULTS"
} > "$OUT/summary.md"
cat "$OUT/summary.md"
exit $FAILED
