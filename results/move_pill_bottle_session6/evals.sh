#!/bin/bash
# usage: evals.sh NAME  (runs dev 3 starts then train 1 start, one worker, seed 1000 = evaluation seeds)
n=$1
export OMP_NUM_THREADS=1
/work/main/.venv/bin/python evaluate.py $n/policy/bundle dev 3 $n/dev.json > $n.dev.log 2>&1
/work/main/.venv/bin/python evaluate.py $n/policy/bundle train 1 $n/train.json > $n.train.log 2>&1
