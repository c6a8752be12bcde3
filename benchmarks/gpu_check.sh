#!/usr/bin/env bash
# GPU check: both stages at the `quest` preset for a few hundred steps on one CUDA device, an
# fp16 + grad-scaler Stage I run, a Meta-World evaluation in simulator workers, the GPU-trained run
# scored offline on the CPU (a checkpoint crossing devices), and the re-plan latency on the GPU.
# Prints one JSON document on stdout; logs go to stderr and $WORK. Under 5 minutes on an H100.
#
#   benchmarks/gpu_check.sh                  # needs CUDA; exits 1 with one line without it
#   DEVICE=cpu STEPS=2 EPOCHS=2 BATCH=8 IMAGE=32 EPISODES=2 WORKERS=2 REPEATS=5 benchmarks/gpu_check.sh  # plumbing
#
# Knobs (environment): PY (python with arpctl), WORK (scratch folder), DEVICE [cuda], STEPS per
# epoch [100], EPOCHS per stage [3], BATCH [128, QueST's], IMAGE px [128], EPISODES [16],
# WORKERS [8], TASK [button-press-topdown-v3], REPEATS of the re-plan timing [100].
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-$( [ -x .venv/bin/python ] && echo .venv/bin/python || command -v python3 )}
WORK=${WORK:-$(mktemp -d -t arpctl-gpu-check-XXXX)}
DEVICE=${DEVICE:-cuda}
STEPS=${STEPS:-100}
EPOCHS=${EPOCHS:-3}
BATCH=${BATCH:-128}
IMAGE=${IMAGE:-128}
EPISODES=${EPISODES:-16}
WORKERS=${WORKERS:-8}
TASK=${TASK:-button-press-topdown-v3}
REPEATS=${REPEATS:-100}
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
ARPCTL=("$PY" -m arpctl)
t_start=$(date +%s)

if ! "$PY" -c "import arpctl, torch" 2>/dev/null; then
  echo "gpu_check: $PY cannot import arpctl and torch (set PY=/path/to/venv/bin/python)" >&2
  exit 1
fi
if [ "$DEVICE" != cpu ] && ! "$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)"; then
  echo "gpu_check: no CUDA device (torch $("$PY" -c 'import torch; print(torch.__version__)')); DEVICE=cpu for a plumbing run" >&2
  exit 1
fi
echo "gpu_check: work folder $WORK" >&2

[ -d "$WORK/data" ] || "${ARPCTL[@]}" collect metaworld --task "$TASK" --episodes 10 --image-size "$IMAGE" \
  --out "$WORK/data" --no-progress >&2
common=(--preset quest --device "$DEVICE" --batch-size "$BATCH" --steps-per-epoch "$STEPS" --no-progress --no-plot)
"${ARPCTL[@]}" train "$WORK/data" --out "$WORK/run" "${common[@]}" --tokenizer-epochs "$EPOCHS" \
  --policy-epochs "$EPOCHS" --force >&2
fp16=()
if [ "$DEVICE" != cpu ]; then  # float16 + GradScaler is the CUDA path for cards without bf16
  "${ARPCTL[@]}" train "$WORK/data" --out "$WORK/fp16" "${common[@]}" --stage tokenizer --tokenizer-epochs 2 \
    --precision fp16 --force >&2
  fp16=("$WORK/fp16")
fi
t_eval=$(date +%s)
"${ARPCTL[@]}" eval "$WORK/run" --task "$TASK" --episodes "$EPISODES" --eval-workers "$WORKERS" \
  --device "$DEVICE" --no-progress > "$WORK/eval.jsonl"
eval_s=$(( $(date +%s) - t_eval ))
"${ARPCTL[@]}" eval "$WORK/run" --dataset "$WORK/data" --device cpu > "$WORK/offline_cpu.json"

"$PY" - "$WORK" "$DEVICE" "$eval_s" "$t_start" "$REPEATS" "${fp16[@]}" <<'EOF'
import json, statistics, sys, time
from pathlib import Path

import torch

from arpctl.train.devices import resolve_precision
from arpctl.train.run_folder import load_policy, read_run_config

work, device, eval_s, t_start, repeats = Path(sys.argv[1]), sys.argv[2], float(sys.argv[3]), float(sys.argv[4]), \
    int(sys.argv[5])
fp16_run = Path(sys.argv[6]) if len(sys.argv) > 6 else None


def speed(run, stage):
    """Steps/s over the epochs after the first (which pays for CUDA start-up and autotuning)."""
    recs = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
    recs = [r for r in recs if r["stage"] == stage]
    if len(recs) > 1:
        steps, seconds = recs[-1]["step"] - recs[0]["step"], sum(r["time_s"] for r in recs[1:])
    else:
        steps, seconds = recs[0]["step"], recs[0]["time_s"]
    batch = read_run_config(run)[0].train.batch_size
    return {"steps_per_s": round(steps / seconds, 2), "samples_per_s": round(steps * batch / seconds, 1),
            "steps_timed": steps, "last": {k: v for k, v in recs[-1].items() if k.startswith(("train/loss", "val/"))}}


def replan_ms(run, device, repeats):
    cfg, meta, _ = read_run_config(run)
    policy = load_policy(run, cfg, meta).to(device)
    h, w = meta.image_shape
    batch = {"images": {c: torch.randint(0, 255, (1, cfg.train.history, h, w, 3), dtype=torch.uint8, device=device)
                        for c in meta.cameras},
             "states": torch.randn(1, cfg.train.history, meta.state_dim, device=device),
             "task_index": torch.zeros(1, dtype=torch.long, device=device)}
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    times = []
    warmup = min(10, repeats)
    for i in range(repeats + warmup):
        sync(); t0 = time.perf_counter()
        policy.act(batch)   # ends in .cpu(): the chunk is on the host, as the robot needs it
        sync()
        if i >= warmup:
            times.append((time.perf_counter() - t0) * 1e3)
    return {"median_ms": round(statistics.median(times), 3), "min_ms": round(min(times), 3)}


lines = [json.loads(l) for l in (work / "eval.jsonl").read_text().splitlines()]
summary = lines[-1]
report = {
    "benchmark": "gpu_check",
    "device": torch.cuda.get_device_name() if device.startswith("cuda") else "cpu",
    "torch": torch.__version__, "cuda": torch.version.cuda,
    "preset": "quest",
    "precision": resolve_precision(read_run_config(work / "run")[0].train.precision, torch.device(device)).name,
    "batch_size": read_run_config(work / "run")[0].train.batch_size,
    "stage1": speed(work / "run", "tokenizer"), "stage2": speed(work / "run", "policy"),
    "stage1_fp16": speed(fp16_run, "tokenizer") if fp16_run else None,
    "replan": replan_ms(work / "run", device, repeats),
    "eval": {"episodes": summary["episodes"], "success_rate": summary["success_rate"], "wall_s": eval_s},
    "offline_on_cpu": json.loads((work / "offline_cpu.json").read_text()),
    "total_s": round(time.time() - t_start, 1),
}
print(json.dumps(report, indent=2))
EOF
