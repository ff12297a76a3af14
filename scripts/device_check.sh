#!/usr/bin/env bash
# GPU-backend check for a lent device machine (H100/H200). It ASSERTS; every check writes a line to
# $OUT/results.txt and the run ends with $OUT/summary.md. Budget: under 8 minutes.
#
# The device has Python 3.12 + CUDA torch but no mani-skill/sapien/torchrl/tensordict/av (REFERENCE.md
# s7): carry `.devbundle/` (make device-bundle; make device-bundle-check proves it complete offline)
# and, if `ldconfig -p | grep libvulkan` is empty there, the Vulkan loaders in `.gl/` (device notes).
#
# The checks live in scripts/device_check.py (one subcommand each). Before spending device time, run
# the same script here on the CPU backend with small sizes:
#     PY=.venv/bin/python DEVICE_CHECK_BACKEND=cpu DEVICE_CHECK_SMALL=1 DEVICE_CHECK_HIDE_AV=1 \
#         OUT=/tmp/dc bash scripts/device_check.sh
# PyAV is not bundled (it does not fit the 60 MiB beside SAPIEN): the codec half of check 8 runs
# afterwards, where PyAV is, on the frames the device saved:
#     python scripts/device_check.py codec-compare FILES_AT/blockmatch_frames.npz
#
# Not run on a GPU yet: no device was lent to the sessions that wrote it.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-/tmp/device_out}"; mkdir -p "$OUT"
RESULTS="$OUT/results.txt"; : > "$RESULTS"
BACKEND="${DEVICE_CHECK_BACKEND:-gpu}"
PY="${PY:-python3}"  # the rehearsal here: PY=.venv/bin/python
if [ -d .gl ] && [ "$BACKEND" = gpu ]; then for f in .gl/*.deb; do dpkg -x "$f" /; done; ldconfig; fi
if [ -d .devbundle ] && [ "$BACKEND" = gpu ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .devbundle/*.whl || exit 1
  export PYTHONPATH="/tmp/site:$(pwd)"
else
  export PYTHONPATH="$(pwd)"
fi
# The rehearsal can hide PyAV, as on the device: DEVICE_CHECK_HIDE_AV=1.
[ "${DEVICE_CHECK_HIDE_AV:-0}" = 1 ] && export PYTHONPATH="$(pwd)/scripts/no_pyav:$PYTHONPATH"
if [ "${DEVICE_CHECK_SMALL:-0}" = 1 ]; then  # the CPU rehearsal: same code, small sizes
  N_EXPERT=2; N_PARTIAL=2; EVAL_EPISODES=3; EVAL_ENVS=2; COLLECT=2; N_STATE=2; N_RGB=2; TASKS_LIMIT=1; BM_ENVS=1; BM_STEPS=16
else
  N_EXPERT=64; N_PARTIAL=4; EVAL_EPISODES=50; EVAL_ENVS=16; COLLECT=16; N_STATE=256; N_RGB=64; TASKS_LIMIT=0; BM_ENVS=4; BM_STEPS=40
fi
CHECK="$PY scripts/device_check.py --backend $BACKEND"
{ nvidia-smi -L 2>/dev/null || echo "no GPU (backend $BACKEND)"; } | tee "$OUT/gpu.txt"
FAILED=0
check() {  # check NAME TIMEOUT_S CMD...: run CMD, record pass/fail and its last output line
  local name=$1 limit=$2; shift 2
  local t0=$SECONDS
  if timeout "$limit" "$@" > "$OUT/$name.log" 2>&1; then status=PASS; else status=FAIL; FAILED=1; fi
  echo "$status $name ($((SECONDS - t0)) s): $(tail -1 "$OUT/$name.log")" | tee -a "$RESULTS"
}

# 1. The batched expert solves >= 90% of each task at N=64 (one process per task: PhysX GPU cannot be
#    re-initialised inside a process). The task list is the registry's.
TASKS=$($PY -c "from hifvla_ms.envs import our_task_ids; print(*our_task_ids())")
[ "$TASKS_LIMIT" -gt 0 ] && TASKS=$(echo $TASKS | cut -d' ' -f1-"$TASKS_LIMIT")
for task in $TASKS; do
  check "expert_$task" 120 $CHECK expert "$task" --num-envs $N_EXPERT
done

# 2. A partial reset gives env 1 its seed's initial state and leaves env 0 (state, latched targets) alone;
# 3. frames at step t are unchanged after step t+1 and differ from t+1 while the arm moves.
check partial_reset_and_frames 120 $CHECK partial-reset --num-envs $N_PARTIAL

# 4. The same seed's first RGB frame on GPU and CPU agree closely.
check first_frame 180 $CHECK first-frame

# 5. An evaluation with refills (50 episodes on 16 envs: partial resets and a last partial round), two videos.
check eval_refills 240 $PY -m hifvla_ms.eval --policy expert --task PressButtonsInOrder-v1 \
    --episodes-per-task $EVAL_EPISODES --num-envs $EVAL_ENVS --backend $BACKEND --video 2 --out "$OUT/eval"
check eval_results 30 $CHECK eval-results "$OUT/eval" --episodes $EVAL_EPISODES

# 6. A collection of 16 episodes at N=16 with motion (block matching: PyAV is not bundled), validated.
check collect 240 $PY -m hifvla_ms.collect --task PressButtonsInOrder-v1 --episodes-per-task $COLLECT \
    --num-envs $COLLECT --backend $BACKEND --cameras base --image-size 128 --motion blockmatch --out "$OUT/collect"
check validate 60 $PY -m hifvla_ms.data validate "$OUT/collect"

# 7. Throughput at N=256 (state) and N=64 (RGB, 128 px), env-steps/s.
check throughput_state 120 $CHECK throughput state $N_STATE
check throughput_rgb 120 $CHECK throughput rgb $N_RGB

# 8. Block matching on the GPU against the CPU on the same rendered frames (the same torch code: they
#    agree to rounding); the frames are saved for the codec comparison (`codec-compare`, where PyAV is).
check blockmatch 120 $CHECK blockmatch --num-envs $BM_ENVS --steps $BM_STEPS --save "$OUT/blockmatch_frames.npz"

{
  echo "# Device check"; echo; echo "GPU: $(head -1 "$OUT/gpu.txt")"; echo
  echo "| result | check |"; echo "|---|---|"
  sed -E 's/^(PASS|FAIL) (.*)$/| \1 | \2 |/' "$RESULTS"
} > "$OUT/summary.md"
cat "$OUT/summary.md"
exit $FAILED
