#!/bin/bash
# The study at the paper's per-iteration configuration (scale cpu-paper; docs/results.md), in the order that makes a
# partial study most useful: the SAC data before the random stand-in, the paper's methods before the baselines, one
# seed of everything before the next. Resumable: rerun it; finished runs are skipped, interrupted ones continue from
# their checkpoint. About 35 h on 2 cores (repro/registry.py, SCALES["cpu-paper"]). Run it in the background from a
# git worktree at one commit, so that the main tree can change meanwhile:
#   nohup nice -n 19 repro/cpu_paper_study.sh >> study-paper.log 2>&1 &
# The generated hopper-random stand-in must exist first (registry.PAPER_RANDOM says how it is written).
# Two runs share the 2 cores: a waiting libgomp thread sleeps instead of spinning (docs/grpo_dt.md "Speed"); the
# scripts set this themselves, the environment makes it hold for every run of the study alike.
export OMP_WAIT_POLICY=PASSIVE
cd "$(dirname "$0")/.."
if [ -f .venv/bin/activate ]; then . .venv/bin/activate; fi  # README's set-up
# a failed run stops only the runs that start from it (the runner says which); the rest of the study goes on
run() { python -m repro run "$@" --scale cpu-paper --max-parallel 2; }
run study-paper --methods dt  # the two shared DTs, side by side
for data in hopper-medium-v2 hopper-random-v2; do
    for seeds in 1 2 3; do
        run study-paper --datasets "$data" --seeds "$seeds" --methods grpo_dt ppo_dt q_grpo_dt
        run study-paper --datasets "$data" --seeds "$seeds" \
            --methods odt_td3_shared odt_shared iql odt_td3_no_rl grpo_dt_c5
        if [ "$data" = hopper-medium-v2 ] && [ "$seeds" -le 2 ]; then
            run study-paper-ablation --seeds "$seeds"  # 2 seeds, the SAC data only
        fi
    done
done
run study-paper  # README's DT and GRPO-DT from it
python -m repro report study-paper --scale cpu-paper --out docs/results --embed docs/results.md README.md
python -m repro report study-paper-ablation --scale cpu-paper --out docs/results --embed docs/results.md
