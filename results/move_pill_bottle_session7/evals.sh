#!/bin/bash
# usage: evals.sh RUN SPLIT STARTS  (one worker, evaluation seed 1000: as session 6, so episodes pair with its results)
n=$1; split=$2; starts=$3
export OMP_NUM_THREADS=1
/work/main/.venv/bin/python /work/main/results/move_pill_bottle_session7/evaluate.py $n/policy/bundle $split $starts $n/$split.json > $n.$split.log 2>&1
