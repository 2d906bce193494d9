#!/usr/bin/env bash
# The sweeps of README.md, one after the other, from the repository root (ideally a frozen worktree with
# traffic_out/mixed linked in). Each is resumable: rerun this script after a kill and finished runs are kept.
set -euo pipefail
PY=${PY:-.venv/bin/python}
T=traffic_out/mixed
F="--react brake --seeds 0 --equip-probability 0.4 --end 240 --samples 30 --every 10 --model mixed --no-progress --workers 2 --equip-vclass passenger"
export OMP_NUM_THREADS=1 PYTHONPATH=.
for S in 41 45; do
  echo "start clear$S $(date)"
  $PY -m risk_plugin.cli sweep --out $T/clear$S --sumocfg $T/loop_nets$S/*/scenario.sumocfg --variants dpm,ttc \
    --brake-until-clear 1 $F > $T/clear$S.log 2>&1
done
echo "start oracle $(date)"
$PY docs/experiments/closed-loop-outcomes-2026-12-25/oracle.py $T/closed_loop45_or $T/oracle45_lead3_clear 3 --until-clear 1 \
  > $T/oracle45_lead3_clear.log 2>&1
echo "done $(date)"
