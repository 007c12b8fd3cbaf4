"""Offline datasets as lists of trajectories, plus the sequence statistics a Decision Transformer trains on.

A trajectory is a plain dict of numpy arrays, one row per environment step:

    observations       [T, obs_dim] float32
    actions            [T, act_dim] float32
    rewards            [T]          float32
    terminals          [T]          bool     True only at a true terminal step (a fall, the goal), never at a time-out
    next_observations  [T, obs_dim] float32  optional: where the file has them (D4RL MuJoCo, Minari, generated)
    qpos, qvel         [T, nq], [T, nv] float64  optional: the simulator state before each step (``infos/qpos``)

``load_trajectories(name)`` finds the data for a D4RL dataset name (D4RL's file names and HDF5 layout), in this order:

1. ``--dataset-path FILE``: a D4RL HDF5 file given explicitly;
2. D4RL's own cache, ``$D4RL_DATASET_DIR/<file name>`` (default ``~/.d4rl/datasets``), where ``d4rl`` and
   ``--download`` (``download_d4rl``, from D4RL's addresses in ``common.download``) put it;
3. a local Minari dataset (Adroit and AntMaze only), downloaded first with ``--minari-download``;
4. for ``*-random-*`` names only, a generated stand-in: a uniform-random policy in our own environment, written in
   D4RL's layout to a cache kept apart from D4RL's (``~/.cache/puredt/generated``), so that no one mistakes it for
   D4RL's data (D4RL's random datasets come from a randomly initialised SAC policy, not uniform actions);
5. otherwise a ``DatasetError`` that says where to get the file.

The rest is what every script needs from the data: returns-to-go, the state mean and std, and batches of
left-padded K-step segments sampled as Online Decision Transformer samples them (p(tau) proportional to length,
uniform start).

Command line (writes a generated dataset, e.g. to pre-fill the cache):

    python -m common.datasets --env-id hopper-random-v2 --n-steps 1000000 --seed 0
    python -m common.datasets --env-id hopper-medium-v2 --checkpoint runs/x/model.pt --out hopper_dt.hdf5
"""

from __future__ import annotations

import functools
import os
import time
from dataclasses import dataclass

import h5py
import minari
import numpy as np
import torch

from common.download import d4rl_url, download_file
from common.envs import ANTMAZE_D4RL_XY_OFFSET, DatasetError, DatasetSpec, get_spec, make_env, puredt_cache_root
from common.model import ACTION_CLAMP

# ODT (facebookresearch/online-dt, data loading in main.py) normalises states with the dataset's mean and std + 1e-6.
STATE_STD_EPS = 1e-6
# D4RL's observations for ant hold 27 numbers and then 84 contact forces; our Ant-v5 leaves the forces out.
D4RL_ANT_OBS_DIM = 111
# 'timeouts' is not among them: D4RL's older releases have none, and D4RL's own loaders (qlearning_dataset,
# sequence_dataset in d4rl/__init__.py) then end an episode at the environment's time limit (read_d4rl_hdf5).
D4RL_REQUIRED_KEYS = ("observations", "actions", "rewards", "terminals")
# Actions may lie outside the action space by at most what the model's clamp before atanh absorbs
# (ODT clamps to +-(1 - 1e-6)): more is not a rounding error but data for another action space.
ACTION_BOUND_TOLERANCE = 1.0 - ACTION_CLAMP
# Steps of a generated stand-in unless the caller says otherwise (pretrain_dt.py's --generated-steps default).
DEFAULT_GENERATED_STEPS = 1_000_000
# Per-step arrays that must hold only finite numbers (the flags are booleans).
FINITE_KEYS = ("observations", "actions", "rewards", "next_observations", "qpos", "qvel")
# A line of progress at least this often while generating a dataset.
PROGRESS_EVERY_FRACTION = 0.1
PROGRESS_EVERY_SECONDS = 10.0


# ---------------------------------------------------------------------------------------------------------------------
# Where the data lives
# ---------------------------------------------------------------------------------------------------------------------
def d4rl_cache_path(spec: DatasetSpec) -> str:
    """The path D4RL itself would download this dataset to (it honours ``D4RL_DATASET_DIR`` the same way)."""
    folder = os.environ.get("D4RL_DATASET_DIR", os.path.join("~", ".d4rl", "datasets"))
    return os.path.join(os.path.expanduser(folder), spec.d4rl_filename)


def download_d4rl(name: str, base_url: str | None = None) -> str:
    """``--download``: D4RL's file for ``name`` in D4RL's cache (``d4rl_cache_path``), fetched unless it is there.

    From D4RL's address (``common.download.d4rl_url``; ``base_url`` or ``$PUREDT_D4RL_URL_BASE`` replaces its
    host), resumable, moved into place only when complete and read as ``read_d4rl_hdf5`` reads it: a truncated,
    HTML or malformed file is a ``DatasetError`` and is not left in the cache. Returns the file's path.
    """
    spec = get_spec(name)
    path = d4rl_cache_path(spec)
    if os.path.isfile(path):
        print(f"--download: {path} is there already")
        return path
    return download_file(d4rl_url(name, base_url), path, lambda part: read_d4rl_hdf5(part, spec), spec.d4rl_filename)


def generated_cache_dir(cache_dir: str | None = None) -> str:
    """The folder of generated stand-ins: ``cache_dir`` if given (it holds the files itself), else
    ``<PureDT cache>/generated``."""
    return os.path.expanduser(cache_dir) if cache_dir is not None else os.path.join(puredt_cache_root(), "generated")


def generated_path(name: str, n_steps: int, seed: int, cache_dir: str | None = None) -> str:
    """The file of the uniform-random stand-in for ``name`` with this many steps and this seed."""
    return os.path.join(generated_cache_dir(cache_dir), f"{name}_uniform-random_{n_steps}steps_seed{seed}.hdf5")


def how_to_get(spec: DatasetSpec) -> str:
    """One sentence on where to get the real data for ``spec``."""
    text = f"pass --download to fetch D4RL's {d4rl_url(spec.name)} into {os.path.dirname(d4rl_cache_path(spec))}"
    text += " (or set D4RL_DATASET_DIR), or pass --dataset-path FILE"
    if spec.minari_id is not None:
        text += f", or fetch Minari's {spec.minari_id} with --minari-download (needs the network and huggingface_hub)"
    return text


# ---------------------------------------------------------------------------------------------------------------------
# D4RL HDF5 files
# ---------------------------------------------------------------------------------------------------------------------
def _check_width(array: np.ndarray, expected: int, where: str, key: str) -> None:
    if array.ndim != 2 or array.shape[1] != expected:
        raise DatasetError(f"{where}: '{key}' has shape {array.shape}, expected [N, {expected}]")


def _check_lengths(arrays: dict, where: str) -> None:
    lengths = {key: len(value) for key, value in arrays.items()}
    if len(set(lengths.values())) != 1:
        raise DatasetError(f"{where}: arrays of different lengths {lengths}")


# ---------------------------------------------------------------------------------------------------------------------
# Validation: one check for every source (HDF5, Minari, generated), before anything trains
# ---------------------------------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def action_bounds(name: str) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) [act_dim] of the environment the dataset runs on, read from its action space."""
    env = make_env(name)
    low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    env.close()
    return low, high


def _where_bad(bad: np.ndarray, values: np.ndarray, episode_ends: np.ndarray) -> str:
    """'row 17 (episode 2, step 5), column 3 (nan); 4 row(s) in all' for a bad-entry mask [N] or [N, D].

    The row is the row of the flat arrays (the file's row for HDF5); episode and step say where it lies.
    """
    bad_rows = bad.reshape(len(bad), -1).any(axis=1)
    row = int(np.argmax(bad_rows))
    ends = np.flatnonzero(episode_ends[:row])  # episode ends before this row
    episode, step = len(ends), row - (ends[-1] + 1 if len(ends) else 0)
    text = f"row {row} (episode {episode}, step {step})"
    if values.ndim > 1:
        column = int(np.argmax(bad[row].reshape(-1)))
        text += f", column {column} ({values[row].reshape(-1)[column]})"
    else:
        text += f" ({values[row]})"
    return f"{text}; {int(bad_rows.sum())} row(s) in all"


def validate_dataset(data: dict, episode_ends: np.ndarray, spec: DatasetSpec, where: str) -> None:
    """Raise a ``DatasetError`` naming the key and the first bad row unless the data is usable for ``spec``.

    ``data`` maps keys to per-step arrays of equal length (rows = steps, in the source's order); ``episode_ends``
    [N] bool marks the last step of each episode (D4RL: terminals | timeouts; Minari: each episode's last step
    when it terminated or was truncated). Checks, in order: observation and action widths match the environment;
    every array of ``FINITE_KEYS`` is finite; every action lies in the environment's action space up to
    ``ACTION_BOUND_TOLERANCE``; at least one episode ends (without an end the whole file would become one
    episode, its RTG summed over unrelated steps).
    """
    for key, width in (("observations", spec.obs_dim), ("actions", spec.act_dim), ("next_observations", spec.obs_dim)):
        if key in data:
            _check_width(data[key], width, where, key)
    n = len(episode_ends)
    if n == 0:
        raise DatasetError(f"{where}: no steps")
    for key in FINITE_KEYS:
        if key not in data:
            continue
        bad = ~np.isfinite(data[key])
        if bad.any():
            raise DatasetError(f"{where}: '{key}' is not finite at {_where_bad(bad, data[key], episode_ends)}")
    low, high = action_bounds(spec.name)
    actions = data["actions"]
    outside = (actions < low - ACTION_BOUND_TOLERANCE) | (actions > high + ACTION_BOUND_TOLERANCE)
    if outside.any():
        raise DatasetError(
            f"{where}: 'actions' outside the action space [{low.min():g}, {high.max():g}] at "
            f"{_where_bad(outside, actions, episode_ends)}"
        )
    if not episode_ends.any():
        raise DatasetError(
            f"{where}: no episode ends: 'terminals' and 'timeouts' are False at all {n} rows (a file needs at least "
            f"one complete episode)"
        )


def split_episodes(data: dict, terminals: np.ndarray, timeouts: np.ndarray) -> list[dict]:
    """Cut flat per-step arrays into trajectories at ``terminals | timeouts``.

    The step that carries a flag is the last step of its episode. Steps after the last flag (an episode the file
    stops in the middle of) are kept as one more, truncated trajectory: its ``terminals`` are all False, as for a
    time-out. ``data`` maps keys to arrays of equal length; the trajectories hold views into them.
    """
    n = len(terminals)
    ends = np.flatnonzero(terminals | timeouts) + 1  # one past the last step of each episode
    if len(ends) == 0 or ends[-1] != n:
        ends = np.append(ends, n)
    starts = np.concatenate([[0], ends[:-1]])
    return [{key: value[start:end] for key, value in data.items()} for start, end in zip(starts, ends)]


def check_dataset_file(path: str) -> None:
    """A ``DatasetError`` unless ``path`` is a file (``--dataset-path``: a directory or a missing path is a typo)."""
    if os.path.isdir(path):
        raise DatasetError(f"--dataset-path {path} is a directory, not a dataset file (a D4RL HDF5 file)")
    if not os.path.isfile(path):
        raise DatasetError(f"dataset file not found: {path}")


def time_limit_timeouts(terminals: np.ndarray, max_episode_steps: int) -> np.ndarray:
    """Time-outs [N] bool for a file without them: the last step of every ``max_episode_steps`` steps without a
    terminal, counted from the file's start and from the step after each terminal.

    D4RL's loaders do this for its older files (``final_timestep = episode_step == env._max_episode_steps - 1``
    in qlearning_dataset and sequence_dataset, d4rl/__init__.py). Their counter restarts at 1, not 0, after some
    episode ends (it is reset and then incremented), so their later episodes are one step short of the limit; here
    every episode that times out has exactly ``max_episode_steps`` steps, the environment's TimeLimit.
    """
    n = len(terminals)
    first = np.ones(n, bool)  # True where an episode starts after a terminal (and at row 0)
    first[1:] = terminals[:-1]
    start = np.maximum.accumulate(np.where(first, np.arange(n), 0))  # row where the stretch since a terminal began
    step = np.arange(n) - start  # [N] steps since that row; a time-out does not restart it (every limit steps)
    return ((step + 1) % max_episode_steps == 0) & ~terminals


def read_d4rl_hdf5(path: str, spec: DatasetSpec) -> list[dict]:
    """Read a file in D4RL's HDF5 layout and split it into trajectories (``_read_d4rl``)."""
    return _read_d4rl(path, spec)[0]


def _read_d4rl(path: str, spec: DatasetSpec) -> tuple[list[dict], str]:
    """(trajectories, a note for the log line: "" or how episodes end in a file without time-outs).

    Required keys: observations, actions, rewards, terminals. Read when present: timeouts, next_observations,
    infos/qpos, infos/qvel. Without timeouts (D4RL's older releases), episodes end at terminals and every
    ``spec.max_episode_steps`` steps (``time_limit_timeouts``), as D4RL's own loaders end them. D4RL's 111-number
    ant observations are cut to their first 27 (spec.obs_dim); any other width that differs from the spec is an
    error. Every error is a ``DatasetError`` that names the file.
    """
    check_dataset_file(path)
    try:
        with h5py.File(path, "r") as f:
            missing = [key for key in D4RL_REQUIRED_KEYS if key not in f]
            if missing:
                raise DatasetError(
                    f"{path}: missing key(s) {', '.join(missing)} (D4RL layout needs all of {D4RL_REQUIRED_KEYS})"
                )
            # D4RL's ant observations are 111 wide: read only the first 27 columns, the ones Ant-v5 gives us.
            wide_ant = spec.family == "ant" and f["observations"].shape[1:] == (D4RL_ANT_OBS_DIM,)

            def read_observations(key):
                return f[key][:, : spec.obs_dim] if wide_ant else f[key][()]

            data = {
                "observations": read_observations("observations"),
                "actions": f["actions"][()],
                "rewards": f["rewards"][()].reshape(-1),  # some files store [N, 1]
            }
            flags = {"terminals": f["terminals"][()].reshape(-1)}
            if "timeouts" in f:
                flags["timeouts"] = f["timeouts"][()].reshape(-1)
            if "next_observations" in f:
                data["next_observations"] = read_observations("next_observations")
            for key in ("qpos", "qvel"):
                if f"infos/{key}" in f:
                    data[key] = f[f"infos/{key}"][()]
    except OSError as error:  # not an HDF5 file, a truncated download, an unreadable dataset
        raise DatasetError(f"{path}: not a readable HDF5 file ({error})") from error

    _check_width(data["observations"], spec.obs_dim, path, "observations")
    _check_width(data["actions"], spec.act_dim, path, "actions")
    _check_lengths({**data, **flags}, path)
    terminals, note = flags["terminals"].astype(bool), ""
    if "timeouts" in flags:
        timeouts = flags["timeouts"].astype(bool)
    else:
        timeouts = time_limit_timeouts(terminals, spec.max_episode_steps)
        note = (
            f"no 'timeouts' in the file (an older D4RL release): episodes end at terminals and every "
            f"{spec.max_episode_steps} steps, the environment's time limit, as D4RL's loader ends them"
        )
    validate_dataset(data, terminals | timeouts, spec, path)  # rows are the file's rows

    for key in ("observations", "actions", "rewards", "next_observations"):
        if key in data:
            data[key] = data[key].astype(np.float32, copy=False)
    data["terminals"] = terminals
    return split_episodes(data, terminals, timeouts), note


# ---------------------------------------------------------------------------------------------------------------------
# Minari datasets
# ---------------------------------------------------------------------------------------------------------------------
def flatten_antmaze_observations(observations: dict) -> np.ndarray:
    """Minari's AntMaze dict observations [T, ...] -> D4RL's flat [T, 29] = concat(xy in D4RL's frame, 27 others).

    The batched form of ``common.envs.flatten_antmaze_obs``. Minari recorded its AntMaze data in gymnasium-robotics,
    so its xy (``achieved_goal``) is in gymnasium-robotics' frame and takes the same offset as our environment's.
    """
    xy = observations["achieved_goal"] + ANTMAZE_D4RL_XY_OFFSET  # [T, 2]
    return np.concatenate([xy, observations["observation"]], axis=-1)  # [T, 29]


def read_minari(dataset_id: str, spec: DatasetSpec, download: bool = False) -> list[dict] | None:
    """The trajectories of a Minari dataset, or None if it is not on this machine and ``download`` is False.

    Minari stores T+1 observations per episode (the last is the state after the last action): the first T are the
    observations, the last T the next observations. ``terminations`` become ``terminals``; ``truncations`` only
    mark the end of an episode, which Minari's episodes already are. Datasets live under
    ``$MINARI_DATASETS_PATH`` (default ``~/.minari/datasets``); Minari reads the variable at each call.
    """
    try:
        dataset = minari.load_dataset(dataset_id)
    except FileNotFoundError:
        if not download:
            return None
        try:
            dataset = minari.load_dataset(dataset_id, download=True)
        except Exception as error:  # no network, no huggingface_hub, unknown id: all mean "no data"
            raise DatasetError(
                f"could not download Minari dataset {dataset_id} ({type(error).__name__}: {error}); "
                f"downloads need the network and huggingface_hub (pip install 'minari[hf]'). "
                f"Otherwise: {how_to_get(spec)}"
            ) from error

    where = f"minari:{dataset_id}"
    trajectories, ends = [], []
    for episode in dataset.iterate_episodes():
        observations = episode.observations
        if isinstance(observations, dict):
            observations = flatten_antmaze_observations(observations)
        _check_width(observations, spec.obs_dim, where, "observations")
        _check_width(episode.actions, spec.act_dim, where, "actions")
        n = len(episode.actions)
        if len(observations) != n + 1 or len(episode.rewards) != n or len(episode.terminations) != n:
            raise DatasetError(
                f"{where}: episode {episode.id} has {len(observations)} observations, {n} actions, "
                f"{len(episode.rewards)} rewards, {len(episode.terminations)} terminations (expected T+1, T, T, T)"
            )
        trajectory = {
            "observations": observations[:-1].astype(np.float32),
            "actions": episode.actions.astype(np.float32),
            "rewards": episode.rewards.astype(np.float32),
            "terminals": episode.terminations.astype(bool),
            "next_observations": observations[1:].astype(np.float32),
        }
        # Minari's D4RL conversions keep the simulator state in infos, one entry per observation (T+1).
        infos = episode.infos or {}
        for key in ("qpos", "qvel"):
            if key in infos and len(infos[key]) == n + 1:
                trajectory[key] = np.asarray(infos[key][:-1])
        trajectories.append(trajectory)
        ended = n > 0 and bool(episode.terminations[-1] or episode.truncations[-1])
        ends.append((np.arange(n) == n - 1) & ended)  # the last step, where the episode terminated or was cut
    if trajectories:  # rows are the steps of the episodes, concatenated in Minari's order
        keys = [key for key in trajectories[0] if key != "terminals" and all(key in t for t in trajectories)]
        validate_dataset({key: np.concatenate([t[key] for t in trajectories]) for key in keys},
                         np.concatenate(ends), spec, where)  # fmt: skip
    return trajectories


# ---------------------------------------------------------------------------------------------------------------------
# Generated stand-ins (random datasets only)
# ---------------------------------------------------------------------------------------------------------------------
def _mujoco_data(env):
    """The MjData of an environment: AntMaze keeps the ant's simulator one level down."""
    unwrapped = env.unwrapped
    return unwrapped.ant_env.data if hasattr(unwrapped, "ant_env") else unwrapped.data


def generate_dataset(name: str, out_path: str, n_steps: int, seed: int, policy=None, progress: bool = True) -> str:
    """Roll out a policy in ``make_env(name)`` for exactly ``n_steps`` steps and write them in D4RL's layout.

    Args:
        name: D4RL dataset name; picks the environment and its episode limit.
        out_path: the HDF5 file to write. It is written to a temporary file and renamed at the end, so an
            interrupted run never leaves a half-written file behind.
        n_steps: total steps. Episodes run until they terminate or hit the limit; the last one is cut so that the
            total is exact, and its last step is marked ``timeouts=True`` (a cut, like D4RL's time-outs).
        seed: seeds the first ``env.reset`` and the action space; later resets continue the environment's RNG.
        policy: None for uniform-random actions, else an object with ``reset()`` (called at each episode start)
            and ``act(obs, reward) -> action``, where ``reward`` is the reward of the previous step (0.0 first).
        progress: print a line every 10% of the steps or every 10 s.

    Returns:
        out_path.
    """
    env = make_env(name)
    env.action_space.seed(seed)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    mj_data = _mujoco_data(env)
    nq, nv = mj_data.qpos.shape[0], mj_data.qvel.shape[0]
    buffers = {
        "observations": np.zeros((n_steps, obs_dim), np.float32),
        "next_observations": np.zeros((n_steps, obs_dim), np.float32),
        "actions": np.zeros((n_steps, act_dim), np.float32),
        "rewards": np.zeros(n_steps, np.float32),
        "terminals": np.zeros(n_steps, bool),
        "timeouts": np.zeros(n_steps, bool),
        "qpos": np.zeros((n_steps, nq), np.float64),
        "qvel": np.zeros((n_steps, nv), np.float64),
    }
    policy_name = "uniform-random" if policy is None else getattr(policy, "name", type(policy).__name__)

    obs, _ = env.reset(seed=seed)
    reward = 0.0
    if policy is not None:
        policy.reset()
    n_episodes, started = 0, time.time()
    last_print_step, last_print_time = 0, started
    for t in range(n_steps):
        buffers["observations"][t] = obs
        buffers["qpos"][t] = mj_data.qpos  # the state the observation was taken in
        buffers["qvel"][t] = mj_data.qvel
        action = env.action_space.sample() if policy is None else np.asarray(policy.act(obs, reward), np.float32)
        obs, reward, terminated, truncated, _ = env.step(action)
        buffers["actions"][t] = action
        buffers["rewards"][t] = reward
        buffers["next_observations"][t] = obs
        buffers["terminals"][t] = terminated
        buffers["timeouts"][t] = truncated or t == n_steps - 1  # the last episode is cut: a time-out
        if terminated or truncated:
            n_episodes += 1
            if t + 1 < n_steps:  # no new episode after the last step
                obs, _ = env.reset()
                reward = 0.0
                if policy is not None:
                    policy.reset()
        now = time.time()
        if progress and (
            t + 1 - last_print_step >= PROGRESS_EVERY_FRACTION * n_steps
            or now - last_print_time >= PROGRESS_EVERY_SECONDS
        ):
            print(f"generating {name}: {t + 1}/{n_steps} steps, {n_episodes} episodes, {now - started:.0f} s")
            last_print_step, last_print_time = t + 1, now
    env.close()

    out_dir = os.path.dirname(os.path.abspath(out_path))
    os.makedirs(out_dir, exist_ok=True)
    tmp_path = f"{out_path}.tmp-{os.getpid()}"
    try:
        with h5py.File(tmp_path, "w") as f:
            for key in ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations"):
                f.create_dataset(key, data=buffers[key])
            f.create_dataset("infos/qpos", data=buffers["qpos"])
            f.create_dataset("infos/qvel", data=buffers["qvel"])
            f.attrs.update(name=name, env_id=get_spec(name).env_id, source="generated", policy=policy_name)
            f.attrs.update(seed=seed, n_steps=n_steps)
        os.replace(tmp_path, out_path)  # atomic on one file system
    finally:
        if os.path.exists(tmp_path):
            os.remove(tmp_path)
    return out_path


# ---------------------------------------------------------------------------------------------------------------------
# The one entry point
# ---------------------------------------------------------------------------------------------------------------------
def minari_dataset_dir(dataset_id: str) -> str:
    """Where Minari keeps a local dataset: ``$MINARI_DATASETS_PATH/<id>`` (default ``~/.minari/datasets/<id>``)."""
    root = os.environ.get("MINARI_DATASETS_PATH", os.path.join("~", ".minari", "datasets"))
    return os.path.join(os.path.expanduser(root), dataset_id)


def find_source(
    name: str,
    dataset_path: str | None = None,
    minari_download: bool = False,
    generated_steps: int = DEFAULT_GENERATED_STEPS,
    seed: int = 0,
    cache_dir: str | None = None,
) -> tuple[str, str]:
    """(kind, where): the source ``load_trajectories`` reads for these arguments, found without reading it.

    kind is ``d4rl-hdf5`` (``dataset_path``), ``d4rl-cache``, ``minari`` (where = the dataset id) or ``generated``
    (where = the stand-in's file, which may not exist yet). Raises ``DatasetError`` when there is no source.
    """
    spec = get_spec(name)
    if dataset_path is not None:
        return "d4rl-hdf5", dataset_path
    if os.path.isfile(d4rl_cache_path(spec)):
        return "d4rl-cache", d4rl_cache_path(spec)
    if spec.minari_id is not None and (minari_download or os.path.isdir(minari_dataset_dir(spec.minari_id))):
        return "minari", spec.minari_id
    if "-random-" in name:
        return "generated", generated_path(name, generated_steps, seed, cache_dir)
    raise DatasetError(f"no data for '{name}': {how_to_get(spec)}")


def _file_identity(path: str) -> str:
    if not os.path.isfile(path):
        return f"{os.path.abspath(path)} (no file)"
    stat = os.stat(path)
    return f"{os.path.abspath(path)} {stat.st_size} bytes mtime_ns {stat.st_mtime_ns}"


def data_identity(
    name: str,
    dataset_path: str | None = None,
    minari_download: bool = False,
    generated_steps: int = DEFAULT_GENERATED_STEPS,
    seed: int = 0,
    cache_dir: str | None = None,
) -> str:
    """A string that changes when the data ``load_trajectories`` would read changes (the pretraining cache's key).

    A file (``dataset_path``, D4RL's cache): its absolute path, size and modification time, so a fixed or replaced
    file gives another identity (a content hash would cost a full read of a 1 GB file per run). A Minari dataset:
    the same for each of its files. A generated stand-in: its parameters (name, steps, seed), which determine its
    content; its file does not exist before the first pretraining generates it, and must not change the key.
    A D4RL file or Minari dataset that appears later changes the source, and so the identity.
    """
    kind, where = find_source(name, dataset_path, minari_download, generated_steps, seed, cache_dir)
    if kind == "generated":
        return f"generated {name} {generated_steps} steps seed {seed}"
    if kind == "minari":
        folder = minari_dataset_dir(where)
        files = sorted(os.path.join(d, f) for d, _, names in os.walk(folder) for f in names)
        return (
            f"minari {where}: " + "; ".join(_file_identity(f) for f in files) if files else f"minari {where} (download)"
        )
    return f"{kind} {_file_identity(where)}"


def load_trajectories(
    name: str,
    dataset_path: str | None = None,
    minari_download: bool = False,
    generated_steps: int = DEFAULT_GENERATED_STEPS,
    seed: int = 0,
    cache_dir: str | None = None,
    download: bool = False,
) -> tuple[list[dict], str]:
    """The trajectories of D4RL dataset ``name`` and a one-line description of where they came from.

    Sources, in order (module docstring, ``find_source``): ``dataset_path``, D4RL's cache (with ``download``,
    fetched there first when missing: ``download_d4rl``), a local (or, with ``minari_download``, downloaded) Minari
    dataset, and for ``*-random-*`` names a generated stand-in of ``generated_steps`` steps made with ``seed`` and
    kept in ``cache_dir`` (reused when present). Every source is checked by ``validate_dataset``. AntMaze's 1-step
    trajectories are dropped, as ODT+TD3 does (paper footnote). Raises ``UnknownDatasetError`` for an unknown name
    and ``DatasetError`` when no source has the data or the data is malformed.
    """
    spec = get_spec(name)
    if download:
        if dataset_path is not None:
            raise DatasetError("--download fetches D4RL's file for --env-id into D4RL's cache, but --dataset-path "
                               f"{dataset_path} names the file to read: pass one of the two")  # fmt: skip
        download_d4rl(name)
    kind, where = find_source(name, dataset_path, minari_download, generated_steps, seed, cache_dir)
    note = ""
    if kind == "d4rl-hdf5":
        (trajectories, note), source = _read_d4rl(where, spec), f"d4rl-hdf5:{os.path.abspath(where)}"
    elif kind == "d4rl-cache":
        (trajectories, note), source = _read_d4rl(where, spec), f"d4rl-cache:{where}"
    elif kind == "minari":
        trajectories, source = read_minari(where, spec, minari_download), f"minari:{where}"
        if trajectories is None:  # the folder is there but Minari does not know the dataset
            raise DatasetError(f"{minari_dataset_dir(where)}: not a Minari dataset; {how_to_get(spec)}")
    else:
        if not os.path.isfile(where):
            print(f"no D4RL file for {name}: generating a uniform-random stand-in at {where}")
            generate_dataset(name, where, generated_steps, seed)
        trajectories = read_d4rl_hdf5(where, spec)
        source = f"generated:{where} (uniform-random policy, {generated_steps} steps, seed {seed})"

    if spec.domain == "antmaze":
        # ODT+TD3 (Yan et al. 2024), as the paper's footnote says: AntMaze's 1-step trajectories are dropped.
        trajectories = [trajectory for trajectory in trajectories if len(trajectory["rewards"]) > 1]
    if not trajectories:
        raise DatasetError(f"{source}: no trajectories")
    n_steps = sum(len(trajectory["rewards"]) for trajectory in trajectories)
    print(
        f"dataset {name}: {len(trajectories)} trajectories, {n_steps} steps, from {source}"
        + (f"; {note}" if note else "")
    )
    return trajectories, source


# ---------------------------------------------------------------------------------------------------------------------
# Returns, statistics and segment batches
# ---------------------------------------------------------------------------------------------------------------------
def discount_cumsum(x: np.ndarray, gamma: float) -> np.ndarray:
    """y[t] = sum_{t' >= t} gamma^(t' - t) x[t'], in float64."""
    y = np.zeros(len(x), np.float64)
    running = 0.0
    for t in reversed(range(len(x))):
        running = x[t] + gamma * running
        y[t] = running
    return y


def returns_to_go(rewards: np.ndarray, scale: float) -> np.ndarray:
    """ODT's RTG: scale * sum_{t' >= t} r[t'] (undiscounted), float32 [T].

    Equal to ``scale * discount_cumsum(rewards, 1.0)``, computed with a reversed cumulative sum in float64.
    """
    return (scale * np.cumsum(np.asarray(rewards, np.float64)[::-1])[::-1]).astype(np.float32)


def state_mean_std(trajectories: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std (+1e-6, as ODT) of the observations over every step of every trajectory; float32 [obs_dim]."""
    observations = np.concatenate([trajectory["observations"] for trajectory in trajectories]).astype(np.float64)
    mean, std = observations.mean(axis=0), observations.std(axis=0) + STATE_STD_EPS
    return mean.astype(np.float32), std.astype(np.float32)


def sample_trajectory_indices(lengths, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` trajectory indices drawn with replacement, p(tau) proportional to its length (ODT's replay sampling)."""
    lengths = np.asarray(lengths, np.float64)
    return rng.choice(len(lengths), size=n, p=lengths / lengths.sum())


class SegmentBatcher:
    """Batches of K-step segments, sampled as ODT samples them (``TransformSamplingSubTraj`` in ODT's data.py).

    A trajectory is drawn with p proportional to its length, a start step uniformly in [0, T-1], and the segment is
    steps [start, start + K) cut at the trajectory's end and left-padded to K (padding first, then the real steps).
    All trajectories are concatenated once, with their RTGs and normalised states computed once, so a batch is a
    few fancy-indexing gathers. Padded positions hold zeros; ``mask`` tells them apart (ODT pads normalised states
    with (0 - mean) / std and actions with zeros, neither of which any loss sees). Two ODT details are left to the
    model, which owns them: clamping actions to +-(1 - 1e-6) before atanh, and capping timesteps at the episode
    limit (ODT's MAX_EPISODE_LEN) where a timestep embedding is used.
    """

    def __init__(self, trajectories: list[dict], context_len: int, rtg_scale: float, state_mean, state_std):
        self.context_len = context_len
        self.lengths = np.array([len(trajectory["rewards"]) for trajectory in trajectories])
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)[:-1]])  # first row of each trajectory
        observations = np.concatenate([trajectory["observations"] for trajectory in trajectories])
        self.states = ((observations - state_mean) / state_std).astype(np.float32)  # [N, obs_dim]
        self.actions = np.concatenate([trajectory["actions"] for trajectory in trajectories]).astype(np.float32)
        self.rewards = np.concatenate([trajectory["rewards"] for trajectory in trajectories]).astype(np.float32)
        self.terminals = np.concatenate([trajectory["terminals"] for trajectory in trajectories]).astype(bool)
        # RTG once per trajectory, scaled (ODT: reward_scale); timesteps count from each trajectory's start.
        self.rtg = np.concatenate([returns_to_go(trajectory["rewards"], rtg_scale) for trajectory in trajectories])
        self.timesteps = np.concatenate([np.arange(length) for length in self.lengths])

    def sample(self, batch_size: int, rng: np.random.Generator, device="cpu") -> dict[str, torch.Tensor]:
        """One batch of ``batch_size`` segments of ``context_len`` steps.

        Returns a dict of tensors on ``device``:
            states     [B, K, obs_dim] float32, normalised (s - mean) / std
            actions    [B, K, act_dim] float32
            rtg        [B, K, 1]       float32, scaled returns-to-go
            rewards    [B, K]          float32
            terminals  [B, K]          bool
            timesteps  [B, K]          int64, step index within the trajectory
            mask       [B, K]          bool, True at real steps, False at the left padding
        """
        flat = {
            "lengths": self.lengths,
            "offsets": self.offsets,
            "states": self.states,
            "actions": self.actions,
            "rtg": self.rtg,
            "rewards": self.rewards,
            "terminals": self.terminals,
            "timesteps": self.timesteps,
        }
        return sample_segments(flat, self.context_len, batch_size, rng, device)


def sample_segments(flat: dict, context_len: int, batch_size: int, rng: np.random.Generator, device="cpu") -> dict:
    """``batch_size`` K-step segments of concatenated trajectories, drawn as ODT draws them (``SegmentBatcher``).

    flat: ``lengths`` [n] and ``offsets`` [n] (first row of each trajectory), and any arrays [N, ...] of the
    N = sum(lengths) concatenated steps. A trajectory is drawn with p proportional to its length, a start
    uniformly in [0, T-1]; the real steps [start, min(start + K, T)) are right-aligned, so position K-1 is
    always real. Returns every array gathered to [B, K, ...] with zeros at the left padding (``rtg`` as
    [B, K, 1], ``timesteps`` as int64), and ``mask`` [B, K] bool, True at real steps.
    """
    K = context_len
    traj = sample_trajectory_indices(flat["lengths"], batch_size, rng)  # [B]
    length = flat["lengths"][traj]  # [B]
    start = rng.integers(0, length)  # [B], uniform in [0, T-1]
    n_real = np.minimum(K, length - start)  # [B], real steps in each segment
    position = np.arange(K)[None, :]  # [1, K]
    mask = position >= (K - n_real)[:, None]  # [B, K], padding on the left
    # Row of the flat arrays for each position; padded positions point at row 0 and are zeroed after.
    rows = flat["offsets"][traj, None] + start[:, None] + position - (K - n_real)[:, None]  # [B, K]
    rows = np.where(mask, rows, 0)

    def gather(array):
        out = array[rows]  # [B, K, ...]
        out[~mask] = 0
        return torch.from_numpy(out).to(device)

    batch = {key: gather(array) for key, array in flat.items() if key not in ("lengths", "offsets")}
    batch["rtg"] = batch["rtg"][..., None]  # [B, K, 1]
    batch["timesteps"] = batch["timesteps"].long()
    batch["mask"] = torch.from_numpy(mask).to(device)
    return batch


# ---------------------------------------------------------------------------------------------------------------------
# Command line: write a generated dataset
# ---------------------------------------------------------------------------------------------------------------------
@dataclass
class Args:
    env_id: str = "hopper-random-v2"
    """D4RL dataset name whose environment to roll out in (e.g. hopper-random-v2)"""
    out: str | None = None
    """HDF5 file to write; default: the generated-stand-in cache file that load_trajectories would use"""
    n_steps: int = 1_000_000
    """total environment steps (the last episode is cut to make it exact)"""
    seed: int = 0
    """seed of the first reset and of the random actions"""
    checkpoint: str | None = None
    """roll out this Decision Transformer checkpoint instead of uniform-random actions (needs --out)"""


def main(args: Args) -> None:
    policy = None
    if args.checkpoint is not None:
        if args.out is None:
            raise DatasetError("--checkpoint needs --out: the generated-stand-in cache is for uniform-random data only")
        from common.checkpoint import load_policy  # only this command needs torch checkpoints

        policy = load_policy(args.checkpoint, device="cpu")
    out = args.out if args.out is not None else generated_path(args.env_id, args.n_steps, args.seed)
    generate_dataset(args.env_id, out, args.n_steps, args.seed, policy=policy)
    print(f"wrote {out}")


if __name__ == "__main__":
    import tyro

    try:
        main(tyro.cli(Args))
    except DatasetError as error:
        raise SystemExit(f"error: {error}")
