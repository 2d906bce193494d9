#!/usr/bin/env bash
# Diagnostics on the held-out nets of seed 45 with the same release (README.md): the union brake and the
# fallback of issue 33. Run after chain.sh, from the same root; resumable.
set -euo pipefail
PY=${PY:-.venv/bin/python}
T=traffic_out/mixed
F="--react brake --seeds 0 --equip-probability 0.4 --end 240 --samples 30 --every 10 --model mixed --no-progress --workers 2 --equip-vclass passenger"
export OMP_NUM_THREADS=1 PYTHONPATH=.
echo "start fallback45_clear $(date)"
$PY -m risk_plugin.cli sweep --out $T/fallback45_clear --sumocfg $T/loop_nets45/*/scenario.sumocfg --variants dpm \
  --fallback ttc --brake-until-clear 1 $F > $T/fallback45_clear.log 2>&1
echo "start union45_clear $(date)"
$PY -m risk_plugin.cli sweep --out $T/union45_clear --sumocfg $T/loop_nets45/*/scenario.sumocfg --variants dpm \
  --react-on flag --brake-or-ttc 1.25 --brake-until-clear 1 $F > $T/union45_clear.log 2>&1
echo "done $(date)"
