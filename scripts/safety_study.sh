#!/usr/bin/env bash
# Runs Safety study variants over seeds, two at a time (JOBS; each run in one process, workers=1), each into results/safety_study/<variant>/.
#   bash scripts/safety_study.sh <variant> "<overrides>" [seeds...]
# e.g. bash scripts/safety_study.sh policy "actor.kind=policy" 0 1 2
set -euo pipefail
variant=$1; overrides=$2; shift 2
seeds=${*:-0 1 2}
mkdir -p results/safety_study/$variant
echo "$overrides" > results/safety_study/$variant/overrides.txt
for s in $seeds; do echo $s; done | xargs -P ${JOBS:-2} -I{} bash -c \
  "${PYTHON:-python} recipes/safety_online.py progress=false logger.backend=none workers=1 seed={} results_dir=results/safety_study/$variant $overrides > results/safety_study/$variant/log_seed{}.txt 2>&1"
