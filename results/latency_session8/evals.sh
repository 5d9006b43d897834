#!/bin/bash
# Session 8: the shipped bundle (move_pill_bottle_fine) on dev (10 specifications x 3 starts, evaluation seed 1000, as
# session 7) with chunks reaching the bridge 0 / 1 / 2 control periods after their observation (the graph's latency;
# make demo measured camera stamp -> chunk p50 80 ms, p99 177 ms at a 100 ms period), before (DP3's sequential
# execution, no lead) and after (timed schedule, lead from the measured latency, optional blending).
# usage: evals.sh NAME LATENCY [extra t3dp sim eval flags]
name=$1; lat=$2; shift 2
export OMP_NUM_THREADS=1
out=/work/main/results/latency_session8
/work/main/.venv/bin/t3dp sim eval --bundle /work/main/bundles/move_pill_bottle_fine --task move_pill_bottle --split dev \
  --starts 3 --seed 1000 --latency-steps $lat "$@" --json > $out/$name.json 2> $out/$name.log
