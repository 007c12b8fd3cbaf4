#!/bin/bash
# The CPU study (docs/results_small.md): one seed of everything at a time, so that a partial study
# covers every method. Resumable: rerun it; finished runs are skipped, interrupted ones continue from their
# checkpoint. About 4.5 hours on 2 cores (measured 4 h 20 min, docs/results_small.md); run it in the background:
#   nohup repro/cpu_study.sh >> runs/repro/study.log 2>&1 &
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 MUJOCO_GL=egl
cd "$(dirname "$0")/.."
if [ -f .venv/bin/activate ]; then . .venv/bin/activate; fi  # README's set-up
for seeds in 1 2; do
    python -m repro run study --scale cpu --seeds "$seeds" --max-parallel 2
    python -m repro run study-ablation --scale cpu --seeds "$seeds" --max-parallel 2
done
python -m repro run study --scale cpu --max-parallel 2  # seed 3 of the main comparison
python -m repro report study --scale cpu --out docs/results --embed docs/results_small.md
python -m repro report study-ablation --scale cpu --out docs/results --embed docs/results_small.md
