#!/usr/bin/env bash
# The batch figures that want a GPU, in one call (about 5-8 minutes on one H100/H200 after the
# wheels of docs/engine_speed.md are installed): the smoke and paper ablations under the default
# (OAK-D-like) world, the pixel-vs-keypoint consistency (keypoint stage, against the pixel rows
# that scripts/servo_seeds.py wrote into results/), and the rollout benchmark.
#
#   bash scripts/gpu_figures.sh [OUTDIR]        # OUTDIR default: results/gpu
#   STEPS="paper consistency" bash scripts/gpu_figures.sh   # some steps only
#
# Each step has its own time limit, so one slow step leaves the others' figures; the step log
# is OUTDIR/gpu_figures.log and every result lands in OUTDIR (a tarball of it when $OUT is set,
# so that it comes back from a device machine).
set -u -o pipefail
cd "$(dirname "$0")/.."
outdir=${1:-results/gpu}
mkdir -p "$outdir"
log="$outdir/gpu_figures.log"
export PYTHONUNBUFFERED=1
: "${STEPS:=paper paper_warm paper_cpusize bench_rollouts smoke consistency}"
: "${STEP_LIMIT_PAPER:=330}" "${STEP_LIMIT:=150}"
# The paper ablation cold (a fresh compilation cache), then warm (the same cache), then at the
# CPU-sized settings that scripts/compare_ablations.py sets beside the CPU run.
cache="/tmp/kpservo_gpu_figures_cache_$$"

step() {  # step NAME LIMIT_S COMMAND...
  local name=$1 limit=$2
  shift 2
  echo "=== $name ($(date -u +%T), limit ${limit}s): $*" | tee -a "$log"
  local t0=$SECONDS
  case " $STEPS " in *" $name "*) ;; *) echo "(skipped)"; return ;; esac
  timeout "$limit" "$@" >>"$log" 2>&1
  local rc=$?
  grep -v -i "warning" "$log" | tail -n 25
  echo "=== $name: rc=$rc in $((SECONDS - t0)) s" | tee -a "$log"
}

{ date -u; nvidia-smi --query-gpu=name,driver_version --format=csv,noheader; } 2>&1 | tee -a "$log"
python - <<'EOF' 2>&1 | tee -a "$log"
import jax
print("jax", jax.__version__, jax.devices())
EOF
step smoke "$STEP_LIMIT" python experiments/ablate.py ablation=smoke \
  hydra.run.dir="$outdir/ablation_smoke"
step paper "$STEP_LIMIT_PAPER" python experiments/ablate.py ablation=paper \
  hydra.run.dir="$outdir/ablation_paper" jax_cache_dir="$cache"
step paper_warm "$STEP_LIMIT_PAPER" python experiments/ablate.py ablation=paper \
  hydra.run.dir="$outdir/ablation_paper_warm" jax_cache_dir="$cache"
step paper_cpusize "$STEP_LIMIT_PAPER" python experiments/ablate.py ablation=paper worlds=64 \
  max_batch=1024 engine.servo_steps=120 hydra.run.dir="$outdir/ablation_paper_cpusize" \
  jax_cache_dir="$cache"
step consistency "$STEP_LIMIT" python scripts/consistency.py --stage keypoint --seeds 30 \
  --worlds 256 --pixel-from results/servo_seeds_tshape_oakd_reprojection.json \
  results/servo_seeds_tshape_oakd_reprojection_20-29.json --out "$outdir/consistency.json"
step bench_rollouts "${STEP_LIMIT_BENCH:-500}" python scripts/bench_rollouts.py --no-scaling \
  --repeats 5 --batches 1,16,256,4096,16384 --out "$outdir/bench_rollouts.json"
if [ -n "${OUT:-}" ]; then
  tar czf "$OUT/gpu_results.tgz" "$outdir" && cp "$log" "$OUT/"
fi
