#!/usr/bin/env bash
# Reproduce docs/RESULTS.md: all seven algorithms on peg insertion (one seed), two at a time.
#   bench/run_results.sh [TASK] [SEED] [JOBS] [OUT_SUFFIX] [EXTRA experiment flags...]
# e.g. the reduced protocol of docs/RESULTS.md:
#   bench/run_results.sh peg 0 1 -reduced --online-steps 2000 --iteration-steps 1000 \
#     --eval-episodes 10 --q-rollouts 5
# Demos are collected once (45 key-press supervisor demos; BC uses all 45, the others the first
# 30), then each run is `thrifty-study experiment` (resumable: re-run this script after a crash).
set -euo pipefail
# one BLAS/OpenMP thread per run: several runs share 2 cores
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
cd "$(dirname "$0")/.."
TASK="${1:-peg}"
SEED="${2:-0}"
JOBS="${3:-2}"
SUFFIX="${4:-}"
shift $(( $# < 4 ? $# : 4 ))
EXTRA="$*"
OUT="runs/$TASK-seed$SEED$SUFFIX"
mkdir -p "$OUT"
DEMOS="runs/${TASK}_demos45.hdf5"
[ -f "$DEMOS" ] || .venv/bin/thrifty-study demos --task "$TASK" --episodes 45 --out "$DEMOS"
printf '%s\n' thrifty hgdagger lazydagger safedagger bc thrifty-no-novelty thrifty-no-risk |
  xargs -P "$JOBS" -I{} sh -c \
    "/usr/bin/time -v .venv/bin/thrifty-study experiment --algo {} --task $TASK --seed $SEED \
       --demos-file $DEMOS --out $OUT/{} $EXTRA > $OUT/{}.log 2>&1 || echo 'FAILED {}'"
.venv/bin/thrifty-study table "$OUT"/*/ --csv "$OUT/table.csv" | tee "$OUT/table.md"
