#!/usr/bin/env bash
# Which program (or part of servo_init) compiles slowly at large B on a GPU: compile-only cases
# of scripts/gpu_probe.py run three at a time (compilation is host work; no GPU timing is taken
# here), each with an XLA dump, and the fusions that XLA's slow-compile alarm names are cut out
# of the optimised HLO into OUTDIR/*/slow_fusions.txt.
#
#   bash scripts/gpu_pieces.sh OUTDIR "CASE CASE" "CASE CASE" ...   # one group per process
set -u
outdir=$1
shift
mkdir -p "$outdir"
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
{ nvidia-smi --query-gpu=name,driver_version --format=csv,noheader 2>/dev/null || echo no-gpu
  python -c "import jax; print('jax', jax.__version__, jax.devices())"; date -u; } \
  >"$outdir/machine.txt" 2>&1
i=0
for group in "$@"; do
  i=$((i + 1))
  # shellcheck disable=SC2086
  python scripts/gpu_probe.py --limit "${LIMIT:-240}" --dump "/tmp/gpu_pieces_dump/$i" $group \
    --out "$outdir/group$i.json" >"$outdir/group$i.log" 2>&1 &
done
wait
for f in /tmp/gpu_pieces_dump/*/*/slow_fusions.txt; do
  [ -f "$f" ] && cp "$f" "$outdir/$(basename "$(dirname "$f")")_slow_fusions.txt"
done
find /tmp/gpu_pieces_dump -name "*after_optimizations.txt" -size -8M -printf "%s %p\n" \
  | sort -n >"$outdir/dumps.txt"
cat "$outdir"/machine.txt "$outdir"/group*.json
