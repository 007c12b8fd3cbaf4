"""The per-dataset hyperparameter tables of every script, each transcribed once from its source.

A script fills each field its user left unset from its table (its ``resolve``), so the defaults of a run are
the published ones. The tables' sources, and the test that checks each row against a transcription in tests/data:

- ``GRPO_DT``: the paper's appendix Table "domain-specific"; grpo_dt.py and q_grpo_dt.py (tests/test_grpo_dt.py
  against tests/data/grpo_dt_hyperparameters.csv);
- ``PPO_DT``: the paper's appendix Table "ppo-domain-specific"; ppo_dt.py (tests/test_ppo_dt.py,
  tests/data/ppo_dt_hyperparameters.csv);
- ``ODT_TD3``: Yan et al.'s published commands; odt_td3.py (tests/test_odt_td3.py, tests/data/odt_td3_commands.csv);
- ``IQL``: Yan et al.'s code and IQL's own settings; iql.py (tests/test_iql.py, tests/data/iql_presets.csv);
- ``PRETRAIN_DT``: the pretraining lengths and evaluation settings of pretrain_dt.py.

Only data lives here: what a value does is said where the script uses it.
"""

from __future__ import annotations

# The paper's GRPO-DT table (appendix, Table "domain-specific"), one row per dataset name.
# Columns: n_batch, c_offline, c_online, g_online, L_traj, L_eval, gamma, epsilon, Delta_r, lr, kappa_init.
_GRPO_DT_COLUMNS = ("n_batch", "c_offline", "c_online", "g_online", "l_traj", "l_eval", "gamma", "clip_eps", "delta_r",
            "learning_rate", "kappa_init")  # fmt: skip
_GRPO_DT_TABLE = {
    "hopper-medium-v2":          (256, 20, 1, 7200, 15, 400, 0.995, 0.2, 2.0, 5e-5, 0.20),
    "hopper-medium-replay-v2":   (256, 20, 1, 7200, 15, 400, 0.995, 0.2, 2.0, 5e-5, 0.20),
    "hopper-random-v2":          (256, 20, 1, 7200, 15, 400, 0.995, 0.2, 2.0, 5e-5, 0.20),
    "walker2d-medium-v2":        (256, 20, 1, 10000, 15, 400, 0.995, 0.3, 2.0, 5e-5, 0.04),
    "walker2d-medium-replay-v2": (256, 20, 1, 10000, 15, 400, 0.995, 0.3, 2.0, 5e-5, 0.04),
    "walker2d-random-v2":        (256, 20, 1, 10000, 15, 400, 0.995, 0.3, 2.0, 5e-5, 0.20),
    "ant-medium-v2":             (256, 20, 1, 12000, 15, 200, 0.995, 0.3, 2.0, 5e-5, 0.04),
    "ant-medium-replay-v2":      (256, 20, 1, 12000, 15, 200, 0.995, 0.3, 2.0, 5e-5, 0.04),
    "ant-random-v2":             (256, 20, 1, 12000, 15, 200, 0.995, 0.3, 2.0, 5e-5, 0.20),
    "door-cloned-v1":            (512, 5, 1, 3000, 10, 100, 0.99, 0.3, 0.5, 3e-5, 0.10),
    "door-human-v1":             (512, 5, 1, 3000, 10, 100, 0.99, 0.3, 0.4, 3e-5, 0.04),
    "pen-cloned-v1":             (512, 5, 1, 6000, 3, 30, 0.99, 0.3, 0.0, 3e-5, 0.02),
    "pen-human-v1":              (512, 5, 1, 6000, 3, 30, 0.99, 0.3, 0.0, 3e-5, 0.02),
    "hammer-cloned-v1":          (512, 5, 5, 4000, 10, 100, 0.99, 0.3, 0.0, 3e-5, 0.05),
    "hammer-human-v1":           (512, 5, 5, 4000, 10, 100, 0.99, 0.3, 0.8, 3e-5, 0.05),
    "antmaze-umaze-v2":          (256, 5, 1, 2, 10, 200, 1.0, 0.2, 0.0, 5e-5, 0.05),
    "antmaze-umaze-diverse-v2":  (256, 1, 5, 2, 10, 200, 1.0, 0.2, 0.0, 5e-5, 0.05),
}  # fmt: skip
GRPO_DT = {name: dict(zip(_GRPO_DT_COLUMNS, row)) for name, row in _GRPO_DT_TABLE.items()}
# Paper appendix: 1 full trajectory per iteration on MuJoCo and AntMaze, 5 on Adroit.
N_FULL = {"mujoco": 1, "adroit": 5, "antmaze": 1}


# The paper's PPO-DT table (appendix, Table "ppo-domain-specific"), one row per dataset name.
# Columns: n_batch, c_offline, c_online, g_online, K_PPO, lr_policy, lr_value, kappa_init.
_PPO_DT_COLUMNS = ("n_batch", "c_offline", "c_online", "g_online", "k_ppo", "learning_rate", "value_learning_rate",
            "kappa_init")  # fmt: skip
_PPO_DT_TABLE = {
    "hopper-medium-v2":          (256, 20, 1, 7200, 8, 5e-5, 1e-3, 0.02),
    "hopper-medium-replay-v2":   (256, 20, 1, 7200, 8, 5e-5, 1e-3, 0.02),
    "hopper-random-v2":          (256, 20, 1, 7200, 8, 5e-5, 1e-3, 0.04),
    "walker2d-medium-v2":        (256, 20, 1, 10000, 8, 5e-5, 1e-3, 0.02),
    "walker2d-medium-replay-v2": (256, 20, 1, 10000, 8, 5e-5, 1e-3, 0.02),
    "walker2d-random-v2":        (256, 20, 1, 10000, 8, 5e-5, 1e-3, 0.20),
    "ant-medium-v2":             (256, 20, 1, 12000, 8, 5e-5, 1e-3, 0.02),
    "ant-medium-replay-v2":      (256, 20, 1, 12000, 8, 5e-5, 1e-3, 0.02),
    "ant-random-v2":             (256, 20, 1, 12000, 8, 5e-5, 1e-3, 0.02),
    "door-cloned-v1":            (512, 5, 1, 3000, 16, 3e-5, 2e-4, 0.002),
    "door-human-v1":             (512, 5, 1, 3000, 16, 3e-5, 2e-4, 0.002),
    "pen-cloned-v1":             (512, 5, 1, 6000, 8, 3e-5, 2e-4, 0.04),
    "pen-human-v1":              (512, 5, 1, 6000, 8, 3e-5, 2e-4, 0.04),
    "hammer-cloned-v1":          (512, 5, 5, 4000, 16, 3e-5, 2e-4, 0.005),
    "hammer-human-v1":           (512, 5, 5, 4000, 16, 3e-5, 2e-4, 0.005),
    "antmaze-umaze-v2":          (256, 5, 1, 2, 8, 5e-5, 1e-3, 0.02),
    "antmaze-umaze-diverse-v2":  (256, 1, 5, 2, 8, 5e-5, 1e-3, 0.02),
}  # fmt: skip
PPO_DT = {name: dict(zip(_PPO_DT_COLUMNS, row)) for name, row in _PPO_DT_TABLE.items()}


# Per-dataset values: Yan et al.'s published commands (KaiYan289/RL_as_Vitamin_for_Online_Decision_Transformers,
# readme.md "Commands for Reproducing Results"), with get_args.py's defaults where a command sets nothing. The
# paper runs both baselines from that code with these values. tests/data/odt_td3_commands.csv transcribes the
# commands and tests/test_odt_td3.py checks this table against it row by row. Column <- their flag:
#   context <- --K (default 20); eval_context <- --eval_context_length (default 5: rollouts and evaluation);
#   batch_size <- --batch_size (default 256; no command sets it); eval_rtg, online_rtg <- --eval_rtg / --online_rtg
#     (defaults 3600 / 7200), in their transformed-reward units (reward_transform);
#   learning_rate, weight_decay <- --learning_rate / --weight_decay (defaults 1e-4 / 5e-4);
#   pretrain_updates <- --num_updates_per_pretrain_iter x --max_pretrain_iters (defaults 5000 x 1; AntMaze 5000 x 40),
#     counted in actor updates; actor_update_interval <- --num_actor_update_interval (default 2: one actor update
#     every 2 critic updates; 1 on Adroit and AntMaze); critic_lr <- --critic_learning_rate (default 1e-3);
#   gamma <- --gamma (default 0.99); replay_size <- --replay_size (default 1000 trajectories);
#   min_env_steps <- --minimum_sapairs_per_iter (default 0; main.py asserts > 0 on *-random-* datasets);
#   pretrain_alpha <- --RL_from_start 1 (AntMaze): the RL term's weight during pretraining is then --actor_rl_coeff.
_ODT_TD3_COLUMNS = ("context", "eval_context", "batch_size", "eval_rtg", "online_rtg", "learning_rate", "weight_decay",
            "pretrain_updates", "actor_update_interval", "critic_lr", "gamma", "replay_size", "min_env_steps",
            "pretrain_alpha")  # fmt: skip
_ODT_TD3_TABLE = {
    "hopper-medium-v2":          (20, 5, 256, 3600, 7200, 1e-4, 5e-4, 5000, 2, 1e-3, 0.99, 1000, 0, 0.0),
    "hopper-medium-replay-v2":   (20, 5, 256, 3600, 7200, 1e-4, 5e-4, 5000, 2, 1e-3, 0.99, 1000, 0, 0.0),
    "hopper-random-v2":          (20, 5, 256, 3600, 7200, 1e-4, 5e-4, 5000, 2, 1e-3, 0.99, 1000, 1000, 0.0),
    "walker2d-medium-v2":        (20, 5, 256, 5000, 10000, 1e-3, 1e-3, 10000, 2, 1e-3, 0.99, 1000, 0, 0.0),
    "walker2d-medium-replay-v2": (20, 5, 256, 5000, 10000, 1e-3, 1e-3, 10000, 2, 1e-3, 0.99, 1000, 0, 0.0),
    "walker2d-random-v2":        (20, 5, 256, 5000, 10000, 1e-3, 1e-3, 10000, 2, 1e-3, 0.99, 1000, 1000, 0.0),
    "ant-medium-v2":             (20, 5, 256, 5000, 10000, 1e-4, 1e-4, 5000, 2, 1e-3, 0.99, 1000, 0, 0.0),
    "ant-medium-replay-v2":      (20, 5, 256, 5000, 10000, 1e-4, 1e-4, 5000, 2, 1e-3, 0.99, 1000, 0, 0.0),
    "ant-random-v2":             (20, 5, 256, 5000, 10000, 1e-4, 1e-4, 5000, 2, 1e-3, 0.99, 1000, 1000, 0.0),
    "door-cloned-v1":            (5, 1, 256, 40, 40, 1e-4, 1e-4, 40000, 1, 2e-4, 0.99, 5000, 1000, 0.0),
    "door-human-v1":             (5, 1, 256, 40, 40, 1e-4, 1e-4, 40000, 1, 2e-4, 0.99, 5000, 1000, 0.0),
    "pen-cloned-v1":             (5, 5, 256, 120, 120, 1e-4, 1e-4, 40000, 1, 2e-4, 0.99, 5000, 1000, 0.0),
    "pen-human-v1":              (5, 5, 256, 120, 120, 1e-4, 1e-4, 40000, 1, 2e-4, 0.99, 5000, 1000, 0.0),
    "hammer-cloned-v1":          (5, 1, 256, 160, 160, 1e-4, 1e-4, 40000, 1, 2e-4, 0.99, 5000, 1000, 0.0),
    "hammer-human-v1":           (5, 1, 256, 160, 160, 1e-4, 1e-4, 40000, 1, 2e-4, 0.99, 5000, 1000, 0.0),
    "antmaze-umaze-v2":          (1, 1, 256, -100, -100, 1e-4, 1e-4, 200000, 1, 2e-4, 0.998, 2000, 1000, 0.1),
    "antmaze-umaze-diverse-v2":  (1, 1, 256, -100, -100, 1e-4, 1e-4, 200000, 1, 2e-4, 0.998, 2000, 1000, 0.1),
}  # fmt: skip
ODT_TD3 = {name: dict(zip(_ODT_TD3_COLUMNS, row)) for name, row in _ODT_TD3_TABLE.items()}


# Per-dataset values (docs/iql.md, implementation details 2-5). Yan et al.'s code is the source wherever its values
# carry over (get_args.py defaults and the per-dataset flags of its readme.md commands):
#   expectile, beta: get_args.py's IQL_ratio 0.7 / IQL_beta 3, "adroit: 0.9 / 10". Their code names no AntMaze value:
#     0.9 / 10 there is IQL's own AntMaze setting (Kostrikov et al. 2021, also CORL's) (decision);
#   critic_lr, gamma: 1e-3 / 0.99 by default; 2e-4 on Adroit and AntMaze, gamma 0.998 on AntMaze (readme);
#   batch_size: 256 (get_args.py; the readme changes it nowhere);
#   learning_rate, weight_decay: the DT's LAMB settings, 1e-4 / 5e-4 by default; walker2d 1e-3 / 1e-3; ant, Adroit
#     and AntMaze weight decay 1e-4 (readme);
#   eval_context: 5 by default, 1 on hammer, door and AntMaze (readme's eval_context_length), capped at the DT's K;
#   eval_rtg, online_rtg: raw reward units. MuJoCo: the readme's (hopper 3600 / 7200, walker2d and ant
#     5000 / 10000). Adroit and AntMaze: the readme's values are in their transformed-reward units with a per-family
#     RTG scale that this project does not use, so these are odt_td3.py's: both = the paper's g_online (decision);
#   replay_size: 1000 by default, 5000 Adroit, 2000 AntMaze (readme);
#   min_env_steps: the readme's minimum_sapairs_per_iter: 1000 on random, Adroit and AntMaze datasets;
#   pretrain_updates: the pretraining length of every method here (odt_td3.py's: ODT's main.py default 5000 and Yan
#     et al.'s readme commands), used when the DT checkpoint does not record its own (paper appendix: IQL's
#     pretraining matches the other methods').
# fmt: off
_IQL_COLUMNS = ("expectile", "beta", "critic_lr", "gamma", "batch_size", "learning_rate", "weight_decay",
                "eval_context", "eval_rtg", "online_rtg", "replay_size", "min_env_steps", "pretrain_updates")
_IQL_TABLE = {
    "hopper-medium-v2":          (0.7, 3.0, 1e-3, 0.99, 256, 1e-4, 5e-4, 5, 3600, 7200, 1000, 0, 5000),
    "hopper-medium-replay-v2":   (0.7, 3.0, 1e-3, 0.99, 256, 1e-4, 5e-4, 5, 3600, 7200, 1000, 0, 5000),
    "hopper-random-v2":          (0.7, 3.0, 1e-3, 0.99, 256, 1e-4, 5e-4, 5, 3600, 7200, 1000, 1000, 5000),
    "walker2d-medium-v2":        (0.7, 3.0, 1e-3, 0.99, 256, 1e-3, 1e-3, 5, 5000, 10000, 1000, 0, 10000),
    "walker2d-medium-replay-v2": (0.7, 3.0, 1e-3, 0.99, 256, 1e-3, 1e-3, 5, 5000, 10000, 1000, 0, 10000),
    "walker2d-random-v2":        (0.7, 3.0, 1e-3, 0.99, 256, 1e-3, 1e-3, 5, 5000, 10000, 1000, 1000, 10000),
    "ant-medium-v2":             (0.7, 3.0, 1e-3, 0.99, 256, 1e-4, 1e-4, 5, 5000, 10000, 1000, 0, 5000),
    "ant-medium-replay-v2":      (0.7, 3.0, 1e-3, 0.99, 256, 1e-4, 1e-4, 5, 5000, 10000, 1000, 0, 5000),
    "ant-random-v2":             (0.7, 3.0, 1e-3, 0.99, 256, 1e-4, 1e-4, 5, 5000, 10000, 1000, 1000, 5000),
    "door-cloned-v1":            (0.9, 10.0, 2e-4, 0.99, 256, 1e-4, 1e-4, 1, 3000, 3000, 5000, 1000, 40000),
    "door-human-v1":             (0.9, 10.0, 2e-4, 0.99, 256, 1e-4, 1e-4, 1, 3000, 3000, 5000, 1000, 40000),
    "pen-cloned-v1":             (0.9, 10.0, 2e-4, 0.99, 256, 1e-4, 1e-4, 5, 6000, 6000, 5000, 1000, 40000),
    "pen-human-v1":              (0.9, 10.0, 2e-4, 0.99, 256, 1e-4, 1e-4, 5, 6000, 6000, 5000, 1000, 40000),
    "hammer-cloned-v1":          (0.9, 10.0, 2e-4, 0.99, 256, 1e-4, 1e-4, 1, 4000, 4000, 5000, 1000, 40000),
    "hammer-human-v1":           (0.9, 10.0, 2e-4, 0.99, 256, 1e-4, 1e-4, 1, 4000, 4000, 5000, 1000, 40000),
    "antmaze-umaze-v2":          (0.9, 10.0, 2e-4, 0.998, 256, 1e-4, 1e-4, 1, 2, 2, 2000, 1000, 200000),
    "antmaze-umaze-diverse-v2":  (0.9, 10.0, 2e-4, 0.998, 256, 1e-4, 1e-4, 1, 2, 2, 2000, 1000, 200000),
}
# fmt: on
IQL = {name: dict(zip(_IQL_COLUMNS, row)) for name, row in _IQL_TABLE.items()}


# Per-dataset values. c_offline and n_batch: the paper's GRPO-DT table (Table "domain-specific");
# num_updates: the pretraining lengths of ODT's main.py (5000) and of Yan et al.'s readme commands
# (KaiYan289/RL_as_Vitamin_for_Online_Decision_Transformers: 10000 on walker2d, 40000 on Adroit, 5000 x 40
# on AntMaze); g_online (used as the evaluation RTG) and c_online (evaluation context) from the same
# table, so the pretrained DT is scored the way finetuning will condition it.
PRETRAIN_DT = {
    **{f"hopper-{q}-v2": dict(context=20, batch_size=256, num_updates=5000, eval_rtg=7200, eval_context=1)
       for q in ("random", "medium", "medium-replay")},
    **{f"walker2d-{q}-v2": dict(context=20, batch_size=256, num_updates=10000, eval_rtg=10000, eval_context=1)
       for q in ("random", "medium", "medium-replay")},
    **{f"ant-{q}-v2": dict(context=20, batch_size=256, num_updates=5000, eval_rtg=12000, eval_context=1)
       for q in ("random", "medium", "medium-replay")},
    **{f"door-{q}-v1": dict(context=5, batch_size=512, num_updates=40000, eval_rtg=3000, eval_context=1)
       for q in ("human", "cloned")},
    **{f"pen-{q}-v1": dict(context=5, batch_size=512, num_updates=40000, eval_rtg=6000, eval_context=1)
       for q in ("human", "cloned")},
    **{f"hammer-{q}-v1": dict(context=5, batch_size=512, num_updates=40000, eval_rtg=4000, eval_context=5)
       for q in ("human", "cloned")},
    "antmaze-umaze-v2": dict(context=5, batch_size=256, num_updates=200000, eval_rtg=2, eval_context=1),
    "antmaze-umaze-diverse-v2": dict(context=1, batch_size=256, num_updates=200000, eval_rtg=2, eval_context=5),
}  # fmt: skip
