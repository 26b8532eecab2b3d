#!/bin/bash
cd /work/main
TRAIN=$(cat /tmp/sweep/train_files.txt)
run() { name=$1; ov=$2; OMP_NUM_THREADS=1 nice -n 5 timeout 900 .venv/bin/python /tmp/sweep/md_sweep.py /tmp/sweep/$name.json /tmp/interim/best_step5999.ckpt "$ov" $TRAIN > /tmp/sweep/$name.log 2>&1; }
# raw network plan for reference
OMP_NUM_THREADS=1 nice -n 5 timeout 900 .venv/bin/hpp simulate --sim metadrive --traffic reactive --data $TRAIN --checkpoint /tmp/interim/best_step5999.ckpt --planner hpp --replan-hz 2 --threads 1 --quiet --out /tmp/sweep/raw.json > /tmp/sweep/raw.log 2>&1
run default '{}'
run progress1 '{"w_progress": 1.0}'
run accel01 '{"w_accel": 0.1, "w_jerk": 0.03}'
run anchor3 '{"w_anchor": 3.0}'
run safety1 '{"w_safety": 1.0}'
run stop0 '{"w_stop": 0.0}'
echo done
