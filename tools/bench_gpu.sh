#!/usr/bin/env bash
# Fluid benchmark on a CUDA GPU: tools/bench.py with backend.arch: cuda, next to the CPU run.
#
#   tools/bench_gpu.sh                    # sizes 9000 20000 80000, PCG (multicolour-SSOR PCG on the GPU, docs/performance.md "GPU.")
#   tools/bench_gpu.sh 9000 300000        # other sizes
#   PYTHON=.venv/bin/python tools/bench_gpu.sh
#
# Detects the GPU first (nvidia-smi, then Taichi's own CUDA init); without one it says so and exits 3,
# running nothing. JSON goes to out/bench_gpu.json (GPU) and out/bench_gpu_cpu.json (CPU, same sizes).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="${PYTHON:-$ROOT/.venv/bin/python}"
[ -x "$PY" ] || PY="$(command -v python3)"
SIZES=("$@")
[ ${#SIZES[@]} -gt 0 ] || SIZES=(9000 20000 80000)
export TI_SKIP_VERSION_CHECK=ON

if ! command -v nvidia-smi >/dev/null 2>&1 || ! nvidia-smi -L >/dev/null 2>&1; then
    echo "bench_gpu: no CUDA GPU on this machine (nvidia-smi not found or lists no GPU): nothing run." >&2
    exit 3
fi
if ! "$PY" - <<'EOF' 2>/dev/null
import taichi as ti
ti.init(arch=ti.cuda, log_level=ti.ERROR)
raise SystemExit(0 if ti.lang.impl.current_cfg().arch == ti.cuda else 1)
EOF
then
    echo "bench_gpu: nvidia-smi sees a GPU but Taichi cannot start its CUDA backend (driver/runtime?): nothing run." >&2
    exit 3
fi
nvidia-smi -L
cd "$ROOT"
"$PY" -m tools.bench --sizes "${SIZES[@]}" --schemes cmps-hs --solvers pcg --set backend.arch=cuda \
    --json out/bench_gpu.json
"$PY" -m tools.bench --sizes "${SIZES[@]}" --schemes cmps-hs --solvers pcg --json out/bench_gpu_cpu.json
