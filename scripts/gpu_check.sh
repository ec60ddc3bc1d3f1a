#!/usr/bin/env bash
# GPU check of the CNNs (about 8 minutes on one H100):
#   1. hybridforce bench cnn --device cuda --json      -> $OUT/bench_cnn_cuda.json
#   2. pipelines/paper_phantom.yaml at 64^3 under mixed precision (bfloat16 autocast where
#      the GPU has it, else float16 with gradient scaling), every CNN capped at
#      CNN_BUDGET_S seconds of training                 -> $OUT/paper_phantom_results.json,
#                                                          $OUT/paper_phantom_report.pdf
#   plus $OUT/environment.txt and $OUT/gpu_check.log (phase timings, the study's log tail).
#
# Usage, from anywhere:   OUT=/some/folder bash scripts/gpu_check.sh
# Needs what install.sh installs, with a CUDA build of PyTorch (install.sh's constraints pin
# the CPU build: on a GPU machine install the package with the CUDA torch already present,
# e.g. `pip install -e .` without `-c constraints.txt`). Nothing is downloaded here.
#
# Knobs (environment): PAIRS (default 6600, the paper's), CNN_BUDGET_S (default 45),
# STUDY_TIMEOUT_S (default 390), PYTHON (default python), and for a smoke test of this
# script on a CPU: DEVICE (default cuda), BENCH_SIZES (default "32 64"), SHAPE (default 64),
# e.g. DEVICE=cpu BENCH_SIZES=16 SHAPE=16 PAIRS=60 CNN_BUDGET_S=5.
set -uo pipefail
cd "$(dirname "$0")/.."

OUT="${OUT:?set OUT to the folder that receives the results}"
PAIRS="${PAIRS:-6600}"
CNN_BUDGET_S="${CNN_BUDGET_S:-45}"
STUDY_TIMEOUT_S="${STUDY_TIMEOUT_S:-390}"
PYTHON="${PYTHON:-python}"
DEVICE="${DEVICE:-cuda}"
BENCH_SIZES="${BENCH_SIZES:-32 64}"
SHAPE="${SHAPE:-64}"
WORK="$(mktemp -d "${TMPDIR:-/tmp}/hybridforce-gpu-check.XXXXXX")"
mkdir -p "$OUT"
LOG="$OUT/gpu_check.log"
: >"$LOG"

say() { echo "[gpu_check $(date +%H:%M:%S)] $*" | tee -a "$LOG"; }

# -- 0. environment: the package imports and torch sees a GPU ---------------------------------
if ! "$PYTHON" - "$DEVICE" >"$OUT/environment.txt" 2>>"$LOG" <<'EOF'
import importlib, platform, sys
missing = []
for name in ("numpy", "scipy", "sklearn", "skimage", "torch", "open3d", "cv2", "filterpy",
             "h5py", "yaml", "pydantic", "matplotlib", "tqdm", "safetensors", "distributed"):
    try:
        importlib.import_module(name)
    except Exception as exc:  # noqa: BLE001 - report every missing dependency at once
        missing.append(f"{name} ({type(exc).__name__}: {exc})")
if missing:
    sys.exit("missing dependencies (run install.sh with a CUDA torch): " + "; ".join(missing))
import torch
import hybridforce
print("python", platform.python_version(), "| hybridforce", hybridforce.__version__,
      "from", hybridforce.__file__)
print("torch", torch.__version__, "| CUDA", torch.version.cuda,
      "| cuDNN", torch.backends.cudnn.version())
if sys.argv[1] == "cpu":
    sys.exit(0)
if not torch.cuda.is_available():
    sys.exit("torch sees no CUDA device (a CPU build of torch, or no driver)")
p = torch.cuda.get_device_properties(0)
print("GPU", p.name, f"{p.total_memory / 2**30:.1f} GiB", "| bf16", torch.cuda.is_bf16_supported())
EOF
then
  reason="$(tail -n 1 "$LOG")"
  say "environment check failed: $reason"; exit 3
fi
cat "$OUT/environment.txt" | tee -a "$LOG"
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,driver_version,memory.total \
  --format=csv,noheader >>"$OUT/environment.txt" 2>/dev/null

# -- 1. the CNN benchmark on the GPU ------------------------------------------------------------
start=$SECONDS
say "bench cnn --device $DEVICE --sizes $BENCH_SIZES"
# shellcheck disable=SC2086  # BENCH_SIZES is a list of numbers
if timeout 150 "$PYTHON" -m hybridforce -q bench cnn --device "$DEVICE" --sizes $BENCH_SIZES --json \
    >"$OUT/bench_cnn_$DEVICE.json" 2>>"$LOG"; then
  "$PYTHON" - "$OUT/bench_cnn_$DEVICE.json" <<'EOF' | tee -a "$LOG"
import json, sys
for r in json.load(open(sys.argv[1]))["records"]:
    if r["metric"] in ("latency_ms_median", "train_pairs_per_s"):
        extra = f" ({r['precision']}, {r['memory_format']})" if "precision" in r else ""
        print(f"  {r['name']:<14} {r['size']:>3}^3 {r['metric']:<18} {r['value']:10.2f} "
              f"{r['unit']}{extra}")
EOF
else
  say "bench cnn failed or timed out (rc $?)"
fi
say "bench took $((SECONDS - start)) s"

# -- 2. the paper's phantom protocol at 64^3, mixed precision, CNN budgets capped -----------------
start=$SECONDS
STUDY_YAML="$WORK/paper_phantom_gpu.yaml"
"$PYTHON" - pipelines/paper_phantom.yaml "$STUDY_YAML" "$PAIRS" "$CNN_BUDGET_S" "$DEVICE" \
  "$SHAPE" <<'EOF' 2>>"$LOG"
import sys
import yaml
source, target, device = sys.argv[1], sys.argv[2], sys.argv[5]
pairs, budget, shape = int(sys.argv[3]), float(sys.argv[4]), int(sys.argv[6])
study = yaml.safe_load(open(source))
study["name"] = "paper_phantom_gpu"
study["dataset"]["simulate"]["n_pairs"] = pairs
study["dataset"]["simulate"]["shape"] = [shape] * 3
for pipeline in study["pipelines"]:
    cnn = pipeline.get("cnn")
    if cnn is not None:  # mixed precision on CUDA: bfloat16 autocast, else float16 + scaling
        cnn.update(device=device, precision="auto", mixed_precision=True,
                   max_train_time_s=budget, num_workers=3, batch_size=64,
                   learning_rate=1e-3, max_epochs=30, patience=5, lr_patience=2)
# four cells at a time: up to four CNNs share the GPU, each fed by three loader processes
study["executor"] = {"kind": "local", "workers": 4, "threads_per_worker": 3}
yaml.safe_dump(study, open(target, "w"), sort_keys=False)
EOF
say "study: $PAIRS pairs at ${SHAPE}^3, CNN budget ${CNN_BUDGET_S} s each, timeout ${STUDY_TIMEOUT_S} s"
timeout "$STUDY_TIMEOUT_S" "$PYTHON" -m hybridforce study run "$STUDY_YAML" \
  --out "$WORK/paper_phantom" >"$WORK/study.log" 2>&1
rc=$?
tail -n 40 "$WORK/study.log" >>"$LOG"
say "study rc $rc after $((SECONDS - start)) s (124: timed out)"
cp "$STUDY_YAML" "$OUT/paper_phantom_gpu.yaml"
[ -f "$WORK/paper_phantom/results.json" ] && cp "$WORK/paper_phantom/results.json" \
  "$OUT/paper_phantom_results.json"
[ -f "$WORK/paper_phantom/report.pdf" ] && cp "$WORK/paper_phantom/report.pdf" \
  "$OUT/paper_phantom_report.pdf"
if [ -f "$OUT/paper_phantom_results.json" ]; then
  "$PYTHON" - "$OUT/paper_phantom_results.json" <<'EOF' 2>&1 | tee -a "$LOG"
import json, sys
from hybridforce.study.runner import format_results_table
print(format_results_table(sys.argv[1]))
for p in json.load(open(sys.argv[1]))["pipelines"]:
    if "stopped_by" in p:
        print(f"  {p['run']:<16} stopped by {p['stopped_by']}")
EOF
fi
rm -rf "$WORK"
say "done; files in $OUT"
