#!/bin/bash
# The study at the paper's per-iteration configuration (scale cpu-paper; docs/results.md), in the order that makes a
# partial study most useful: the SAC data before the random stand-in, the paper's methods before the baselines, one
# seed of everything before the next. Resumable: rerun it; finished runs are skipped, interrupted ones continue from
# their checkpoint. About 35 h on 2 cores (repro/registry.py, SCALES["cpu-paper"]). Run it in the background from a
# git worktree at one commit, so that the main tree can change meanwhile:
#   nohup nice -n 19 repro/cpu_paper_study.sh >> study-paper.log 2>&1 &
# `repro/cpu_paper_study.sh --dry-run` prints every command in the study's order and starts or writes nothing.
# The run directories go to $STUDY_RUNS_DIR (default runs/repro, the runner's) and the generated hopper-random
# stand-in to $PUREDT_STUDY_DATA (default data/, registry.PAPER_RANDOM); the script writes the stand-in when it is
# missing. Both default to folders git ignores; where only what git sees of a tree is kept from one session to the
# next (our development machines), point both at folders git does not ignore, or a restart loses the study.
# Two runs share the 2 cores: a waiting libgomp thread sleeps instead of spinning (docs/grpo_dt.md "Speed"); the
# scripts set this themselves, the environment makes it hold for every run of the study alike.
export OMP_WAIT_POLICY=PASSIVE
cd "$(dirname "$0")/.."
if [ -f .venv/bin/activate ]; then . .venv/bin/activate; fi  # README's set-up
# without the requirements every run below would fail the same way: say so once and stop
python -c "import repro.cli" 2>/dev/null || {
    echo "cpu_paper_study.sh: cannot import repro (install README's requirements into .venv first)" >&2; exit 1; }
dry_run=()
if [ "${1:-}" = --dry-run ]; then dry_run=(--dry-run); elif [ $# -gt 0 ]; then
    echo "cpu_paper_study.sh: unknown argument $1 (the only one is --dry-run)" >&2; exit 2; fi
runs_dir=${STUDY_RUNS_DIR:-runs/repro}
random_data=$(python -c "from repro.registry import PAPER_RANDOM; print(PAPER_RANDOM)")
write_random=(python -m common.datasets --env-id hopper-random-v2 --n-steps 20000 --seed 100 --out "$random_data")
if [ ! -f "$random_data" ]; then  # the command registry.PAPER_RANDOM gives; deterministic (its seed)
    if [ ${#dry_run[@]} -gt 0 ]; then echo "${write_random[*]}"; else "${write_random[@]}" || exit 1; fi
fi
# a failed run stops only the runs that start from it (the runner says which); the rest of the study goes on
run() { python -m repro run "$@" --scale cpu-paper --max-parallel 2 --runs-dir "$runs_dir" "${dry_run[@]}"; }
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
if [ ${#dry_run[@]} -gt 0 ]; then exit 0; fi  # the reports write docs/
report() { python -m repro report "$@" --scale cpu-paper --runs-dir "$runs_dir" --out docs/results --copy-logs docs/results/logs; }
report study-paper --embed docs/results.md README.md
report study-paper-ablation --embed docs/results.md
