#!/bin/bash
# usage: evals.sh BUNDLE OUT.json SPLIT STARTS  (one thread, evaluation seed 1000: episodes pair with sessions 6-8)
export OMP_NUM_THREADS=1 PYTHONPATH=${SNAP:?set SNAP to a copy of the tree}
/work/main/.venv/bin/t3dp sim eval --bundle "$1" --task move_pill_bottle --split "$3" --starts "$4" --seed 1000 --json > "$2" 2> "$2.log"
