"""Tests of common/datasets.py on files made here in D4RL's and Minari's formats (no dataset host is reachable)."""

import os
import subprocess
import sys
import tempfile
import warnings
from unittest import mock

import h5py
import minari
import numpy as np
import pytest
import torch
import tyro
from minari.data_collector import EpisodeBuffer

from common import datasets
from common.datasets import (
    Args,
    SegmentBatcher,
    discount_cumsum,
    generate_dataset,
    generated_path,
    load_trajectories,
    read_d4rl_hdf5,
    returns_to_go,
    sample_trajectory_indices,
    state_mean_std,
)
from common.envs import ANTMAZE_D4RL_XY_OFFSET, DATASETS, DatasetError, UnknownDatasetError, get_spec


@pytest.fixture(autouse=True)
def isolated_data_dirs(tmp_path, monkeypatch):
    """Point D4RL's cache, Minari's datasets and our generated cache at empty folders of this test."""
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path / "d4rl"))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("PUREDT_CACHE_DIR", str(tmp_path / "puredt-cache"))


def write_d4rl(path, **arrays):
    """Write arrays in D4RL's layout; keys like 'infos/qpos' become groups."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with h5py.File(path, "w") as f:
        for key, value in arrays.items():
            f.create_dataset(key, data=value)


def hopper_arrays(n=11, obs_dim=11, act_dim=3):
    """11 steps: an episode ending in a terminal (4 steps), one in a time-out (3), one with both flags (2),
    then 2 steps with no flag (a trailing, truncated episode)."""
    terminals = np.zeros(n, bool)
    timeouts = np.zeros(n, bool)
    terminals[3] = True
    timeouts[6] = True
    terminals[8] = timeouts[8] = True
    steps = np.arange(n, dtype=np.float32)
    return {
        "observations": steps[:, None] + np.arange(obs_dim, dtype=np.float32) / 100,  # row t starts with t
        "actions": np.tile(steps[:, None] / 10, (1, act_dim)),
        "rewards": steps * 2,
        "terminals": terminals,
        "timeouts": timeouts,
        "infos/qpos": np.tile(steps[:, None], (1, 6)).astype(np.float64),
        "infos/qvel": np.tile(-steps[:, None], (1, 6)).astype(np.float64),
    }


# ---------------------------------------------------------------------------------------------------------------------
# D4RL HDF5 reading
# ---------------------------------------------------------------------------------------------------------------------
def test_d4rl_split_at_terminals_and_timeouts(tmp_path):
    arrays = hopper_arrays()
    path = tmp_path / "hopper.hdf5"
    write_d4rl(str(path), **arrays)
    trajectories, source = load_trajectories("hopper-medium-v2", dataset_path=str(path))

    assert source == f"d4rl-hdf5:{path}"
    assert [len(t["rewards"]) for t in trajectories] == [4, 3, 2, 2]
    assert [t["terminals"].tolist() for t in trajectories] == [
        [False, False, False, True],
        [False, False, False],  # a time-out is not a terminal
        [False, True],
        [False, False],  # the trailing episode, kept as truncated
    ]
    second = trajectories[1]
    np.testing.assert_array_equal(second["observations"], arrays["observations"][4:7])
    np.testing.assert_array_equal(second["actions"], arrays["actions"][4:7])
    np.testing.assert_array_equal(second["rewards"], [8.0, 10.0, 12.0])
    np.testing.assert_array_equal(second["qpos"], arrays["infos/qpos"][4:7])
    np.testing.assert_array_equal(trajectories[3]["qvel"][:, 0], [-9.0, -10.0])
    assert second["observations"].dtype == np.float32 and second["actions"].dtype == np.float32
    assert second["rewards"].dtype == np.float32 and second["terminals"].dtype == bool


def test_d4rl_ant_keeps_first_27_of_111(tmp_path):
    arrays = hopper_arrays(obs_dim=111, act_dim=8)
    arrays["next_observations"] = arrays["observations"] + 1
    path = tmp_path / "ant.hdf5"
    write_d4rl(str(path), **arrays)
    trajectories = read_d4rl_hdf5(str(path), get_spec("ant-medium-v2"))

    assert trajectories[0]["observations"].shape == (4, 27)
    np.testing.assert_array_equal(trajectories[0]["observations"], arrays["observations"][:4, :27])
    np.testing.assert_array_equal(trajectories[0]["next_observations"], arrays["observations"][:4, :27] + 1)


def test_d4rl_wrong_observation_width(tmp_path):
    path = tmp_path / "bad.hdf5"
    write_d4rl(str(path), **hopper_arrays(obs_dim=12))
    with pytest.raises(DatasetError, match=r"bad\.hdf5.*'observations'.*\(11, 12\).*\[N, 11\]"):
        load_trajectories("hopper-medium-v2", dataset_path=str(path))
    # 111 columns are only accepted (and cut) for ant.
    write_d4rl(str(path), **hopper_arrays(obs_dim=111))
    with pytest.raises(DatasetError, match="observations"):
        load_trajectories("hopper-medium-v2", dataset_path=str(path))


def test_d4rl_wrong_action_width(tmp_path):
    path = tmp_path / "bad.hdf5"
    write_d4rl(str(path), **hopper_arrays(act_dim=4))
    with pytest.raises(DatasetError, match=r"'actions'.*\[N, 3\]"):
        load_trajectories("hopper-medium-v2", dataset_path=str(path))


def test_d4rl_missing_key_is_named(tmp_path):
    arrays = hopper_arrays()
    del arrays["terminals"]
    path = tmp_path / "no_terminals.hdf5"
    write_d4rl(str(path), **arrays)
    with pytest.raises(DatasetError, match="missing key.*terminals"):
        load_trajectories("hopper-medium-v2", dataset_path=str(path))


def test_a_file_without_timeouts_ends_episodes_at_terminals_and_at_the_time_limit(tmp_path, capsys):
    """D4RL's older releases have no 'timeouts'; D4RL's loaders then end an episode at a terminal or after the
    environment's max_episode_steps steps (hopper: 1000). Rows 0..2499 with terminals at rows 1499 and 1999:
    episodes [0, 1000) time-out, [1000, 1500) terminal, [1500, 2000) terminal, [2000, 2500) cut by the file's end."""
    n = 2500
    rng = np.random.default_rng(0)
    terminals = np.zeros(n, bool)
    terminals[[1499, 1999]] = True
    path = tmp_path / "hopper_medium-v0.hdf5"
    write_d4rl(str(path), observations=rng.normal(size=(n, 11)).astype(np.float32),
               actions=rng.uniform(-1, 1, size=(n, 3)).astype(np.float32), rewards=np.arange(n, dtype=np.float32),
               terminals=terminals)  # fmt: skip
    trajectories, _ = load_trajectories("hopper-medium-v2", dataset_path=str(path))
    firsts = [int(t["rewards"][0]) for t in trajectories]  # reward = row: the row each episode starts at
    assert firsts == [0, 1000, 1500, 2000]
    assert [len(t["rewards"]) for t in trajectories] == [1000, 500, 500, 500]
    assert [bool(t["terminals"][-1]) for t in trajectories] == [False, True, True, False]
    assert sum(int(t["terminals"].sum()) for t in trajectories) == 2  # a time-out is not a terminal
    line = [x for x in capsys.readouterr().out.splitlines() if x.startswith("dataset hopper-medium-v2:")][-1]
    assert "no 'timeouts' in the file" in line and "every 1000 steps, the environment's time limit" in line

    # a longer stretch without a terminal times out every 1000 steps, counted from the step after a terminal
    terminals = np.zeros(3200, bool)
    terminals[99] = True
    ends = np.flatnonzero(datasets.time_limit_timeouts(terminals, 1000))
    np.testing.assert_array_equal(ends, [1099, 2099, 3099])


def test_d4rl_inconsistent_lengths(tmp_path):
    arrays = hopper_arrays()
    arrays["rewards"] = arrays["rewards"][:-1]
    path = tmp_path / "short_rewards.hdf5"
    write_d4rl(str(path), **arrays)
    with pytest.raises(DatasetError, match=r"different lengths.*'rewards': 10"):
        load_trajectories("hopper-medium-v2", dataset_path=str(path))


def test_d4rl_not_hdf5_truncated_and_missing(tmp_path):
    text = tmp_path / "notes.hdf5"
    text.write_text("this is not an HDF5 file\n")
    with pytest.raises(DatasetError, match="not a readable HDF5 file"):
        load_trajectories("hopper-medium-v2", dataset_path=str(text))

    truncated = tmp_path / "truncated.hdf5"
    write_d4rl(str(truncated), **hopper_arrays(n=2000))
    data = truncated.read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="truncated.hdf5"):
        load_trajectories("hopper-medium-v2", dataset_path=str(truncated))

    with pytest.raises(DatasetError, match="not found"):
        load_trajectories("hopper-medium-v2", dataset_path=str(tmp_path / "nowhere.hdf5"))


def test_unknown_name_lists_known_names():
    with pytest.raises(UnknownDatasetError, match="known: .*hopper-medium-v2.*door-human-v1.*antmaze-umaze-v2"):
        load_trajectories("hopper-expert-v2")


def test_d4rl_cache_lookup(tmp_path):
    cache = tmp_path / "d4rl"  # D4RL_DATASET_DIR, set by the fixture
    write_d4rl(str(cache / "hopper_medium-v2.hdf5"), **hopper_arrays())
    trajectories, source = load_trajectories("hopper-medium-v2")
    assert source == f"d4rl-cache:{cache / 'hopper_medium-v2.hdf5'}"
    assert len(trajectories) == 4


def test_no_data_says_how_to_get_it(tmp_path):
    with pytest.raises(DatasetError) as error:
        load_trajectories("hopper-medium-v2")
    message = str(error.value)
    assert "gym_mujoco_v2/hopper_medium-v2.hdf5" in message
    assert str(tmp_path / "d4rl") in message and "--dataset-path" in message

    with pytest.raises(DatasetError, match=r"door-human-v1\.hdf5.*D4RL/door/human-v2 with --minari-download"):
        load_trajectories("door-human-v1")


# ---------------------------------------------------------------------------------------------------------------------
# Minari
# ---------------------------------------------------------------------------------------------------------------------
def make_minari_dataset(dataset_id, env_id, episodes):
    # Minari makes the env from its id; gymnasium-robotics 1.4.2's AntMaze leaves its maze XML in the temp dir
    # (common.envs.make_env removes it for our own envs), so that file goes into a scratch folder removed here
    with warnings.catch_warnings(), tempfile.TemporaryDirectory() as scratch:
        warnings.simplefilter("ignore")  # Minari's "no author / no description" and AntMaze-v4 deprecation
        with mock.patch.object(tempfile, "tempdir", scratch):
            minari.create_dataset_from_buffers(dataset_id, [EpisodeBuffer(**e) for e in episodes], env=env_id)


def test_minari_door(tmp_path):
    rng = np.random.default_rng(0)
    episodes = []
    for length, terminated in [(5, False), (3, True)]:
        episodes.append(
            {
                "observations": rng.normal(size=(length + 1, 39)),
                "actions": rng.uniform(-1, 1, size=(length, 28)).astype(np.float32),
                "rewards": rng.normal(size=length),
                "terminations": np.arange(length) == length - 1 if terminated else np.zeros(length, bool),
                "truncations": np.zeros(length, bool) if terminated else np.arange(length) == length - 1,
                # one simulator state per observation, as Minari's D4RL conversions store it
                "infos": {"qpos": rng.normal(size=(length + 1, 30)), "qvel": rng.normal(size=(length + 1, 30))},
            }
        )
    make_minari_dataset("D4RL/door/human-v2", "AdroitHandDoor-v1", episodes)
    assert (tmp_path / "minari" / "D4RL" / "door" / "human-v2" / "data").is_dir()  # MINARI_DATASETS_PATH is read

    trajectories, source = load_trajectories("door-human-v1")
    assert source == "minari:D4RL/door/human-v2"
    assert [len(t["rewards"]) for t in trajectories] == [5, 3]
    for trajectory, episode in zip(trajectories, episodes):
        np.testing.assert_allclose(trajectory["observations"], episode["observations"][:-1], rtol=1e-6)
        np.testing.assert_allclose(trajectory["next_observations"], episode["observations"][1:], rtol=1e-6)
        np.testing.assert_array_equal(trajectory["actions"], episode["actions"])
        np.testing.assert_allclose(trajectory["rewards"], episode["rewards"], rtol=1e-6)
        np.testing.assert_array_equal(trajectory["terminals"], episode["terminations"])
        np.testing.assert_array_equal(trajectory["qpos"], episode["infos"]["qpos"][:-1])
    assert trajectories[0]["observations"].dtype == np.float32


def test_minari_antmaze_flattened_and_one_step_dropped():
    rng = np.random.default_rng(1)
    episodes = []
    for length in (4, 1, 3):
        episodes.append(
            {
                "observations": {
                    "observation": rng.normal(size=(length + 1, 27)),
                    "achieved_goal": rng.normal(size=(length + 1, 2)),
                    "desired_goal": rng.normal(size=(length + 1, 2)),
                },
                "actions": rng.uniform(-1, 1, size=(length, 8)).astype(np.float32),
                "rewards": np.zeros(length),
                "terminations": np.zeros(length, bool),
                "truncations": np.arange(length) == length - 1,
            }
        )
    make_minari_dataset("D4RL/antmaze/umaze-v1", "AntMaze_UMaze-v4", episodes)

    trajectories, source = load_trajectories("antmaze-umaze-v2")
    assert source == "minari:D4RL/antmaze/umaze-v1"
    assert [len(t["rewards"]) for t in trajectories] == [4, 3]  # the 1-step episode is dropped
    kept = episodes[2]["observations"]
    expected = np.concatenate([kept["achieved_goal"] + ANTMAZE_D4RL_XY_OFFSET, kept["observation"]], axis=1)
    assert trajectories[1]["observations"].shape == (3, 29)
    np.testing.assert_allclose(trajectories[1]["observations"], expected[:-1], rtol=1e-6, atol=1e-6)


def test_minari_download_failure_is_a_dataset_error(monkeypatch):
    def offline_load_dataset(dataset_id, download=False):
        if download:
            raise ConnectionError("no network")
        raise FileNotFoundError(dataset_id)

    monkeypatch.setattr(minari, "load_dataset", offline_load_dataset)
    with pytest.raises(DatasetError, match=r"could not download Minari dataset D4RL/door/human-v2.*no network"):
        load_trajectories("door-human-v1", minari_download=True)


# ---------------------------------------------------------------------------------------------------------------------
# Generated stand-ins
# ---------------------------------------------------------------------------------------------------------------------
def test_generated_random_stand_in_is_made_once_and_reused(tmp_path, monkeypatch):
    cache = tmp_path / "my_cache"
    trajectories, source = load_trajectories("hopper-random-v2", generated_steps=2000, seed=3, cache_dir=str(cache))
    path = generated_path("hopper-random-v2", 2000, 3, str(cache))
    assert os.path.dirname(path) == str(cache)
    assert source == f"generated:{path} (uniform-random policy, 2000 steps, seed 3)"
    assert sum(len(t["rewards"]) for t in trajectories) == 2000
    assert os.listdir(cache) == [os.path.basename(path)]  # no temporary file left behind

    # The second call reads the file: generating again would fail here.
    mtime = os.stat(path).st_mtime_ns
    monkeypatch.setattr(datasets, "generate_dataset", lambda *args, **kwargs: pytest.fail("regenerated"))
    again, source_again = load_trajectories("hopper-random-v2", generated_steps=2000, seed=3, cache_dir=str(cache))
    assert source_again == source and os.stat(path).st_mtime_ns == mtime
    np.testing.assert_array_equal(again[0]["observations"], trajectories[0]["observations"])

    with h5py.File(path, "r") as f:
        assert f["infos/qpos"].shape == (2000, 6) and f["infos/qvel"].shape == (2000, 6)
        assert f.attrs["source"] == "generated" and f.attrs["policy"] == "uniform-random" and f.attrs["seed"] == 3
        assert f["timeouts"][-1]  # the cut last episode
        observations, qpos = f["observations"][()], f["infos/qpos"][()]
        next_observations, ends = f["next_observations"][()], f["terminals"][()] | f["timeouts"][()]
        actions = f["actions"][()]
    # Hopper's observation is qpos without x, then qvel: qpos is the state the observation was taken in.
    np.testing.assert_allclose(observations[:, :5], qpos[:, 1:], atol=1e-6)
    np.testing.assert_array_equal(next_observations[:-1][~ends[:-1]], observations[1:][~ends[:-1]])
    assert np.abs(actions).max() <= 1.0 and actions.std() > 0.5  # uniform on [-1, 1]: std 0.577


def test_generated_default_cache_dir_from_env(tmp_path):
    _, source = load_trajectories("hopper-random-v2", generated_steps=50)
    assert source.startswith(
        f"generated:{tmp_path / 'puredt-cache' / 'generated'}/hopper-random-v2_uniform-random_50steps_seed0"
    )


def test_generate_dataset_is_seeded(tmp_path):
    a = generate_dataset("walker2d-random-v2", str(tmp_path / "a.hdf5"), 300, seed=5, progress=False)
    b = generate_dataset("walker2d-random-v2", str(tmp_path / "b.hdf5"), 300, seed=5, progress=False)
    c = generate_dataset("walker2d-random-v2", str(tmp_path / "c.hdf5"), 300, seed=6, progress=False)
    with h5py.File(a) as fa, h5py.File(b) as fb, h5py.File(c) as fc:
        np.testing.assert_array_equal(fa["observations"][()], fb["observations"][()])
        np.testing.assert_array_equal(fa["actions"][()], fb["actions"][()])
        assert not np.array_equal(fa["actions"][()], fc["actions"][()])


def test_generate_dataset_with_a_policy(tmp_path):
    class ConstantPolicy:
        name = "constant-0.5"

        def __init__(self):
            self.resets, self.calls = 0, []

        def reset(self):
            self.resets += 1
            self.calls.append("reset")

        def act(self, obs, reward):
            self.calls.append(reward)
            return np.full(3, 0.5)

    policy = ConstantPolicy()
    path = generate_dataset("hopper-random-v2", str(tmp_path / "p.hdf5"), 500, seed=0, policy=policy, progress=False)
    trajectories = read_d4rl_hdf5(path, get_spec("hopper-random-v2"))
    assert policy.resets == len(trajectories)  # once at every episode start
    assert all((t["actions"] == 0.5).all() for t in trajectories)
    # act() sees 0.0 after a reset, then the reward of the previous step.
    expected_calls = []
    for trajectory in trajectories:
        expected_calls += ["reset", 0.0] + trajectory["rewards"][:-1].tolist()
    assert len(policy.calls) == len(expected_calls)
    for got, want in zip(policy.calls, expected_calls):
        assert got == want if isinstance(want, str) else got == pytest.approx(want, rel=1e-6)
    with h5py.File(path) as f:
        assert f.attrs["policy"] == "constant-0.5"


def test_generate_dataset_is_atomic(tmp_path, monkeypatch):
    def failing_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(OSError, match="disk full"):
        generate_dataset("hopper-random-v2", str(tmp_path / "x.hdf5"), 50, seed=0, progress=False)
    assert os.listdir(tmp_path) == []


def test_cli_arguments_and_main(tmp_path):
    out = tmp_path / "cli.hdf5"
    args = tyro.cli(Args, args=["--env-id", "hopper-random-v2", "--out", str(out), "--n-steps", "40", "--seed", "2"])
    assert (args.env_id, args.out, args.n_steps, args.seed, args.checkpoint) == (
        "hopper-random-v2",
        str(out),
        40,
        2,
        None,
    )
    datasets.main(args)
    with h5py.File(out) as f:
        assert f["observations"].shape == (40, 11) and f.attrs["seed"] == 2


# ---------------------------------------------------------------------------------------------------------------------
# Returns, statistics, sampling, segments
# ---------------------------------------------------------------------------------------------------------------------
def test_returns_to_go_and_discount_cumsum():
    rtg = returns_to_go(np.array([1.0, 2.0, 3.0]), scale=0.1)
    np.testing.assert_allclose(rtg, [0.6, 0.5, 0.3], rtol=1e-6)
    assert rtg.dtype == np.float32
    np.testing.assert_allclose(discount_cumsum(np.array([1.0, 1.0, 1.0]), 0.5), [1.75, 1.5, 1.0])
    np.testing.assert_allclose(discount_cumsum(np.array([1.0, 2.0, 3.0]), 1.0) * 0.1, rtg, rtol=1e-6)


def test_state_mean_std():
    trajectories = [
        {"observations": np.array([[0.0, 2.0], [2.0, 2.0]], np.float32)},
        {"observations": np.array([[4.0, 2.0]], np.float32)},
    ]
    mean, std = state_mean_std(trajectories)
    np.testing.assert_allclose(mean, [2.0, 2.0])
    np.testing.assert_allclose(std, [np.sqrt(8.0 / 3.0) + 1e-6, 1e-6], rtol=1e-6)
    assert mean.dtype == np.float32 and std.dtype == np.float32


def test_sampling_is_proportional_to_length():
    n = 200_000
    counts = np.bincount(sample_trajectory_indices([1, 3], n, np.random.default_rng(0)), minlength=2)
    expected = n * np.array([0.25, 0.75])
    chi_square = ((counts - expected) ** 2 / expected).sum()
    assert chi_square < 10.83  # p = 0.001 with one degree of freedom
    np.testing.assert_allclose(counts / n, [0.25, 0.75], atol=0.005)


def make_trajectory(traj_id, length, obs_dim=2, act_dim=1):
    t = np.arange(length, dtype=np.float32)
    return {
        "observations": np.stack([traj_id * 1000 + t, np.full(length, 5.0, np.float32)], axis=1)[:, :obs_dim],
        "actions": (traj_id + t / 100)[:, None].repeat(act_dim, axis=1),
        "rewards": t + 1,
        "terminals": np.arange(length) == length - 1,
    }


def test_segment_left_padding_mask_normalisation_and_rtg():
    trajectory = make_trajectory(0, 3)
    mean, std = np.array([1.0, 5.0], np.float32), np.array([2.0, 4.0], np.float32)
    batcher = SegmentBatcher([trajectory], context_len=5, rtg_scale=0.5, state_mean=mean, state_std=std)
    batch = batcher.sample(64, np.random.default_rng(0))

    assert batch["states"].shape == (64, 5, 2) and batch["states"].dtype == torch.float32
    assert batch["actions"].shape == (64, 5, 1) and batch["rtg"].shape == (64, 5, 1)
    assert batch["timesteps"].dtype == torch.int64 and batch["mask"].dtype == torch.bool
    starts = set()
    for row in range(64):
        n_real = int(batch["mask"][row].sum())
        start = 3 - n_real  # a segment runs to the end of this 3-step trajectory
        starts.add(start)
        assert batch["mask"][row].tolist() == [False] * (5 - n_real) + [True] * n_real  # padding on the left
        real = slice(5 - n_real, 5)
        np.testing.assert_array_equal(batch["timesteps"][row, real].numpy(), np.arange(start, 3))
        expected_states = (trajectory["observations"][start:] - mean) / std
        np.testing.assert_allclose(batch["states"][row, real].numpy(), expected_states, rtol=1e-6)
        # RTG of rewards [1, 2, 3] with scale 0.5: [3.0, 2.5, 1.5]
        np.testing.assert_allclose(batch["rtg"][row, real, 0].numpy(), [3.0, 2.5, 1.5][start:], rtol=1e-6)
        np.testing.assert_array_equal(batch["actions"][row, real].numpy(), trajectory["actions"][start:])
        np.testing.assert_array_equal(batch["terminals"][row, real].numpy(), trajectory["terminals"][start:])
        pad = slice(0, 5 - n_real)
        for key in ("states", "actions", "rtg", "rewards", "timesteps"):
            assert (batch[key][row, pad] == 0).all()
    assert starts == {0, 1, 2}


def test_segments_come_from_the_sampled_trajectory_with_uniform_start():
    trajectories = [make_trajectory(1, 3), make_trajectory(2, 30)]
    batcher = SegmentBatcher(trajectories, context_len=4, rtg_scale=1.0, state_mean=0.0, state_std=1.0)
    batch = batcher.sample(4096, np.random.default_rng(1))
    states, timesteps, mask = batch["states"].numpy(), batch["timesteps"].numpy(), batch["mask"].numpy()
    traj_id = states[:, -1, 0] // 1000  # the last position is always a real step
    assert set(np.unique(traj_id)) == {1.0, 2.0}
    np.testing.assert_allclose((traj_id == 2).mean(), 30 / 33, atol=0.02)  # p proportional to length
    # Every real step is the right row of its own trajectory.
    np.testing.assert_array_equal(states[..., 0][mask], (traj_id[:, None] * 1000 + timesteps)[mask])
    rtg_by_traj = {1: returns_to_go(trajectories[0]["rewards"], 1.0), 2: returns_to_go(trajectories[1]["rewards"], 1.0)}
    for row in range(0, 4096, 97):
        real = mask[row]
        np.testing.assert_allclose(
            batch["rtg"][row, real, 0].numpy(), rtg_by_traj[int(traj_id[row])][timesteps[row, real]]
        )
    # The start (the timestep of the first real position) is uniform over the 30 steps of the long trajectory.
    starts = np.array([timesteps[row][mask[row]][0] for row in np.flatnonzero(traj_id == 2)])
    counts = np.bincount(starts, minlength=30)
    assert len(counts) == 30 and counts.min() > 0.6 * counts.mean() and counts.max() < 1.4 * counts.mean()


def test_segment_batch_on_generated_hopper(tmp_path):
    """Shapes and masks of a paper-sized batch on generated data (its speed: benchmarks/bench_segment_batches.py)."""
    trajectories, _ = load_trajectories("hopper-random-v2", generated_steps=5000, cache_dir=str(tmp_path))
    mean, std = state_mean_std(trajectories)
    batcher = SegmentBatcher(trajectories, context_len=20, rtg_scale=0.001, state_mean=mean, state_std=std)
    batch = batcher.sample(256, np.random.default_rng(0))
    assert batch["states"].shape == (256, 20, 11) and batch["actions"].shape == (256, 20, 3)
    # random Hopper episodes are short (about 23 steps): many segments are left-padded
    assert 0 < (~batch["mask"]).sum() and batch["mask"][:, -1].all()


# ---------------------------------------------------------------------------------------------------------------------
# Validation: every source, before anything trains; the key and the first bad row named
# ---------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "key, row, value, message",
    [
        ("rewards", 5, np.nan, r"'rewards' is not finite at row 5 \(episode 1, step 1\) \(nan\)"),
        ("observations", 9, np.inf, r"'observations' is not finite at row 9 \(episode 3, step 0\), column 10 \(inf\)"),
        ("actions", 0, -np.inf, r"'actions' is not finite at row 0 \(episode 0, step 0\), column 2 \(-inf\)"),
        ("infos/qpos", 2, np.nan, r"'qpos' is not finite at row 2 \(episode 0, step 2\), column 5 \(nan\)"),
    ],
)
def test_non_finite_values_name_the_key_and_the_first_bad_row(tmp_path, key, row, value, message):
    arrays = hopper_arrays()
    arrays[key] = arrays[key].copy()
    if arrays[key].ndim == 1:
        arrays[key][row] = arrays[key][row + 1] = value
    else:  # the last column of the first bad row; the second bad row is bad in column 0 (not named)
        arrays[key][row, -1] = arrays[key][row + 1, 0] = value
    path = tmp_path / "bad.hdf5"
    write_d4rl(str(path), **arrays)
    with pytest.raises(DatasetError, match=message + r".*2 row\(s\) in all"):
        load_trajectories("hopper-medium-v2", dataset_path=str(path))


def test_actions_outside_the_action_space_beyond_the_clamp_tolerance(tmp_path):
    path = tmp_path / "actions.hdf5"
    arrays = hopper_arrays()
    arrays["actions"] = np.clip(arrays["actions"], -1.0, 1.0)
    arrays["actions"][4, 1] = np.float32(1.0) + np.float32(2e-7)  # within the clamp's 1e-6: float32 rounding
    write_d4rl(str(path), **arrays)
    assert len(load_trajectories("hopper-medium-v2", dataset_path=str(path))[0]) == 4
    arrays["actions"][7, 2] = -1.01  # another action space (e.g. unnormalised actions)
    write_d4rl(str(path), **arrays)
    with pytest.raises(
        DatasetError, match=r"'actions' outside the action space \[-1, 1\] at row 7 \(episode 2, step 0\)"
    ):
        load_trajectories("hopper-medium-v2", dataset_path=str(path))


def test_a_file_with_no_episode_end_is_an_error(tmp_path):
    """Without any terminal or time-out the file used to become one long episode, its RTG summed across episodes."""
    arrays = hopper_arrays()
    arrays["terminals"][:] = False
    arrays["timeouts"][:] = False
    path = tmp_path / "no_ends.hdf5"
    write_d4rl(str(path), **arrays)
    with pytest.raises(DatasetError, match=r"no_ends\.hdf5: no episode ends.*all 11 rows"):
        load_trajectories("hopper-medium-v2", dataset_path=str(path))
    arrays["timeouts"][-1] = True  # one complete episode is enough
    write_d4rl(str(path), **arrays)
    assert [len(t["rewards"]) for t in load_trajectories("hopper-medium-v2", dataset_path=str(path))[0]] == [11]


def test_a_directory_as_dataset_path_says_it_is_a_directory(tmp_path):
    with pytest.raises(DatasetError) as error:
        load_trajectories("hopper-medium-v2", dataset_path=str(tmp_path))
    assert str(error.value) == f"--dataset-path {tmp_path} is a directory, not a dataset file (a D4RL HDF5 file)"


def test_q_grpo_dt_says_a_directory_given_as_dataset_path_is_a_directory(tmp_path):
    """q_grpo_dt.py checks --dataset-path itself, before its pretraining; it called a directory missing. (The other
    scripts that take --dataset-path, pretrain_dt, odt_td3 and iql, read it through load_trajectories, above.)"""
    script = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "q_grpo_dt.py")
    out = subprocess.run([sys.executable, script, "--env-id", "hopper-medium-v2", "--dataset-path", str(tmp_path),
                          "--run-dir", str(tmp_path / "run"), "--no-cuda"], capture_output=True, text=True)  # fmt: skip
    assert out.returncode != 0
    assert (
        out.stderr.strip() == f"error: --dataset-path {tmp_path} is a directory, not a dataset file (a D4RL HDF5 file)"
    )


def test_minari_episodes_are_validated_too():
    rng = np.random.default_rng(0)
    episodes = []
    for length in (4, 3):
        episodes.append(
            {
                "observations": rng.normal(size=(length + 1, 39)),
                "actions": rng.uniform(-1, 1, size=(length, 28)).astype(np.float32),
                "rewards": rng.normal(size=length),
                "terminations": np.zeros(length, bool),
                "truncations": np.arange(length) == length - 1,
            }
        )
    episodes[1]["rewards"][2] = np.nan  # row 4 + 2 of the concatenated episodes
    make_minari_dataset("D4RL/door/human-v2", "AdroitHandDoor-v1", episodes)
    with pytest.raises(
        DatasetError, match=r"minari:D4RL/door/human-v2: 'rewards' is not finite at row 6 \(episode 1, step 2\)"
    ):
        load_trajectories("door-human-v1")


def test_minari_with_no_ended_episode_is_an_error():
    episode = {
        "observations": np.zeros((6, 39)),
        "actions": np.zeros((5, 28), np.float32),
        "rewards": np.zeros(5),
        "terminations": np.zeros(5, bool),
        "truncations": np.zeros(5, bool),
    }
    make_minari_dataset("D4RL/door/human-v2", "AdroitHandDoor-v1", [episode])
    with pytest.raises(DatasetError, match=r"minari:D4RL/door/human-v2: no episode ends"):
        load_trajectories("door-human-v1")


def test_generated_stand_ins_pass_the_same_validation(tmp_path, monkeypatch):
    """The generated source goes through the same check: a broken generator is caught before training."""
    calls = []
    real = datasets.validate_dataset
    monkeypatch.setattr(datasets, "validate_dataset", lambda *a, **k: calls.append(a[3]) or real(*a, **k))
    load_trajectories("antmaze-umaze-v2", dataset_path=generate_dataset("antmaze-umaze-v2", str(tmp_path / "a.hdf5"),
                                                                        50, 0, progress=False))  # fmt: skip
    assert calls == [str(tmp_path / "a.hdf5")]


def test_spec_widths_and_action_bounds_are_the_environments():
    """The widths the validation checks (the spec's) are those of the environment each dataset runs on."""
    for name, spec in DATASETS.items():
        if not name.endswith(("random-v2", "human-v1", "umaze-v2")):
            continue  # one name per environment
        env = datasets.make_env(name)
        assert env.observation_space.shape == (spec.obs_dim,) and env.action_space.shape == (spec.act_dim,), name
        low, high = datasets.action_bounds(name)
        np.testing.assert_array_equal(low, env.action_space.low)
        np.testing.assert_array_equal(high, env.action_space.high)
        env.close()
