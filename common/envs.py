"""Dataset names -> the gymnasium environment that matches the data, plus D4RL score constants.

D4RL's own environments (hopper-medium-v2, ...) need mujoco-py, which does not install on a
current Python. We therefore run each dataset on the gymnasium / gymnasium-robotics
environment whose observation layout, action space and episode limit match the D4RL data
(the layouts of D4RL's HDF5 files and of gymnasium-robotics 1.4's environments):

- MuJoCo: Hopper-v5 (obs 11), Walker2d-v5 (17), Ant-v5 without contact forces (27; D4RL's ant
  observation is 111 = these 27 + 84 contact forces, the loader keeps the first 27).
- Adroit: AdroitHand{Door,Hammer,Pen}-v1; pen's D4RL episode limit is 100 steps, not 200.
- AntMaze: AntMaze_UMaze-v4 with the U-maze rows reversed and explicit start ("r") and goal
  ("g") cells, so that the maze is D4RL's umaze and not its mirror image. The dict observation is
  flattened to D4RL's 29 numbers, concat(xy, the other 27), with xy moved into D4RL's frame.
"""

from __future__ import annotations

import contextlib
import io
import os
import warnings
from dataclasses import dataclass
from typing import Optional

import gymnasium as gym
import numpy as np

with contextlib.redirect_stderr(io.StringIO()):
    # gymnasium-robotics 1.4.2 prints on import that the Adroit dense rewards changed in 1.2.1
    # (a sign fix, gymnasium-robotics PR 220). It concerns reproducing older releases only,
    # so it is kept out of every run's output.
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)

# D4RL's umaze (rows along +y, origin at the start cell) with its rows reversed: gymnasium-robotics lays rows
# along -y, centred on the maze.
ANTMAZE_UMAZE_MAP = [
    [1, 1, 1, 1, 1],
    [1, "g", 0, 0, 1],
    [1, 1, 1, 0, 1],
    [1, "r", 0, 0, 1],
    [1, 1, 1, 1, 1],
]
# D4RL xy = gymnasium-robotics xy + this offset (measured: a translation, no mirror).
ANTMAZE_D4RL_XY_OFFSET = np.array([4.0, 4.0])


@dataclass(frozen=True)
class DatasetSpec:
    """Everything that follows from a D4RL dataset name."""

    name: str
    """D4RL name, e.g. ``hopper-medium-v2``."""
    family: str
    """hopper, walker2d, ant, door, hammer, pen or antmaze."""
    domain: str
    """mujoco, adroit or antmaze: the paper's three benchmark groups."""
    env_id: str
    """gymnasium id of the environment we run."""
    max_episode_steps: int
    """D4RL's episode limit."""
    obs_dim: int
    act_dim: int
    ref_min_score: float
    """D4RL normalised score = 100 * (return - ref_min) / (ref_max - ref_min)."""
    ref_max_score: float
    d4rl_filename: str
    """File name in D4RL's cache ``~/.d4rl/datasets/`` (last part of its download address)."""
    minari_id: Optional[str] = None
    """Minari dataset holding the same data, where one exists."""

    def normalized_score(self, raw_return):
        """D4RL normalised score, x100 (works on floats and arrays)."""
        return 100.0 * (np.asarray(raw_return) - self.ref_min_score) / (self.ref_max_score - self.ref_min_score)


def _mujoco(family, env_id, obs_dim, act_dim, lo, hi):
    out = {}
    for quality in ("random", "medium", "medium-replay"):
        name = f"{family}-{quality}-v2"
        fname = f"{family}_{quality.replace('-', '_')}-v2.hdf5"
        out[name] = DatasetSpec(name, family, "mujoco", env_id, 1000, obs_dim, act_dim, lo, hi, fname)
    return out


def _adroit(family, env_id, obs_dim, act_dim, horizon, lo, hi):
    out = {}
    for quality in ("human", "cloned"):
        name = f"{family}-{quality}-v1"
        out[name] = DatasetSpec(
            name,
            family,
            "adroit",
            env_id,
            horizon,
            obs_dim,
            act_dim,
            lo,
            hi,
            f"{name}.hdf5",
            f"D4RL/{family}/{quality}-v2",
        )
    return out


DATASETS: dict[str, DatasetSpec] = {
    **_mujoco("hopper", "Hopper-v5", 11, 3, -20.272305, 3234.3),
    **_mujoco("walker2d", "Walker2d-v5", 17, 6, 1.629008, 4592.3),
    **_mujoco("ant", "Ant-v5", 27, 8, -325.6, 3879.7),
    **_adroit("door", "AdroitHandDoor-v1", 39, 28, 200, -56.512833, 2880.5693087298737),
    **_adroit("hammer", "AdroitHandHammer-v1", 46, 26, 200, -274.856578, 12794.134825156867),
    **_adroit("pen", "AdroitHandPen-v1", 45, 24, 100, 96.262799, 3076.8331017826877),
    "antmaze-umaze-v2": DatasetSpec(
        "antmaze-umaze-v2", "antmaze", "antmaze", "AntMaze_UMaze-v4", 700, 29, 8, 0.0, 1.0,
        "Ant_maze_u-maze_noisy_multistart_False_multigoal_False_sparse_fixed.hdf5", "D4RL/antmaze/umaze-v1",
    ),
    "antmaze-umaze-diverse-v2": DatasetSpec(
        "antmaze-umaze-diverse-v2", "antmaze", "antmaze", "AntMaze_UMaze-v4", 700, 29, 8, 0.0, 1.0,
        "Ant_maze_u-maze_noisy_multistart_True_multigoal_True_sparse_fixed.hdf5", "D4RL/antmaze/umaze-diverse-v1",
    ),
}  # fmt: skip


# The critic's reward transform of each family, from Yan et al.'s main.py (KaiYan289/RL_as_Vitamin_for_Online_
# Decision_Transformers, ``_load_dataset`` and its ``TransformReward`` wrapper): HAMMER_REWARD_SCALE_CONST 1000,
# PEN_REWARD_SCALE_CONST 100 (pen and door), MUJOCO_REWARD_SCALE_CONST 1; AntMaze rewards minus 1.
REWARD_DIVISOR = {"hammer": 1000.0, "pen": 100.0, "door": 100.0}
ANTMAZE_REWARD_SHIFT = 1.0


def transform_reward(family: str, rewards):
    """Yan et al.'s per-family reward transform: hammer r / 1000, pen and door r / 100, AntMaze r - 1, MuJoCo r.

    ``rewards`` is a float or an array, returned in its own dtype (a float32 array stays float32); the
    family is ``DatasetSpec.family``. Which quantities see transformed rewards is each script's choice.
    """
    if family in REWARD_DIVISOR:
        return rewards / REWARD_DIVISOR[family]
    if family == "antmaze":
        return rewards - ANTMAZE_REWARD_SHIFT
    return rewards


class DatasetError(Exception):
    """A user mistake about data (unknown name, missing or malformed file, wrong dimensions).

    Scripts catch it and exit with its one-line message, without a traceback.
    """


class UnknownDatasetError(DatasetError):
    """A dataset name we do not support; the message lists the ones we do."""


def get_spec(name: str) -> DatasetSpec:
    """The spec of a D4RL dataset name, or an error that lists the known names."""
    if name not in DATASETS:
        raise UnknownDatasetError(f"unknown dataset '{name}'; known: {', '.join(DATASETS)}")
    return DATASETS[name]


def flatten_antmaze_obs(obs: dict) -> np.ndarray:
    """gymnasium-robotics' dict observation -> D4RL's flat 29: concat(xy in D4RL's frame, 27 others)."""
    return np.concatenate([obs["achieved_goal"] + ANTMAZE_D4RL_XY_OFFSET, obs["observation"]]).astype(np.float64)


def make_env(name: str, render_mode: Optional[str] = None) -> gym.Env:
    """The environment for a dataset name, with D4RL's episode limit as the outer TimeLimit.

    ``render_mode="rgb_array"`` renders offscreen (``--capture-video``; MuJoCo envs at 240 x 240).

    AntMaze ends an episode when the goal is reached (``continuing_task=False``, D4RL's eval mode)
    and starts at the maze's "r" cell with the goal near its "g" cell (plus gymnasium-robotics'
    +-1 position noise). D4RL's umaze-diverse eval env uses the same fixed start and goal; only
    its data was collected with random starts and goals.
    """
    spec = get_spec(name)
    kwargs = dict(max_episode_steps=spec.max_episode_steps, disable_env_checker=True)
    if spec.family == "ant":
        kwargs["include_cfrc_ext_in_observation"] = False
    if spec.domain == "antmaze":
        kwargs.update(maze_map=ANTMAZE_UMAZE_MAP, continuing_task=False, reward_type="sparse")
    if render_mode is not None:
        kwargs["render_mode"] = render_mode
        if spec.domain == "mujoco":
            # the model's own "track" camera (mode trackcom: it follows the body's centre of mass). Without a camera
            # named, gymnasium 1.4 renders from MuJoCo's free camera, which stays where the episode started: a
            # hopper that hops leaves the picture after about 2 m (200 steps of a good policy).
            kwargs.update(width=240, height=240, camera_name="track")
    with warnings.catch_warnings():
        # AntMaze_UMaze-v4 is the version Minari's D4RL antmaze data was recorded on; gymnasium
        # warns that v5 exists.
        warnings.simplefilter("ignore", DeprecationWarning)
        env = gym.make(spec.env_id, **kwargs)
    if spec.domain == "antmaze":
        # gymnasium-robotics 1.4.2 writes the maze's MJCF to $TMPDIR/ant_maze<time>.xml and never deletes it (one
        # file per env made: about 300 from one test run). MuJoCo has read it by now (MujocoEnv.__init__ parses it
        # once), so it goes here. Fixed upstream after 1.4.2 (Gymnasium-Robotics PR #308: a per-env temporary
        # directory, removed on close, which a file already gone does not trouble; an env without the attribute
        # has no file to remove).
        with contextlib.suppress(FileNotFoundError, AttributeError):
            os.remove(env.unwrapped.tmp_xml_file_path)
        box = gym.spaces.Box(-np.inf, np.inf, (spec.obs_dim,), np.float64)
        env = gym.wrappers.TransformObservation(env, flatten_antmaze_obs, box)
    return env


def puredt_cache_root() -> str:
    """PureDT's own cache (generated datasets, cached pretraining): ``$PUREDT_CACHE_DIR`` or
    ``~/.cache/puredt``, kept apart from D4RL's ``~/.d4rl`` so a stand-in is never taken for D4RL data."""
    return os.path.expanduser(os.environ.get("PUREDT_CACHE_DIR", os.path.join("~", ".cache", "puredt")))
