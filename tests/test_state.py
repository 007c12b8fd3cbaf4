"""Bitwise state restore on every environment family, and the batch of environments built on it.

"Bitwise": after a restore into another instance (other seed, other history) the same actions
give ``np.array_equal`` observations and ``==`` rewards / flags at every step (common/state.py).
"""

import pickle
import warnings

import mujoco
import numpy as np
import pytest
from helpers import NAMES

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from common.envs import get_spec, make_env
    from common.state import BatchEnv, _access, get_snapshot, restore, snapshot_from_array, snapshot_to_array

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")  # AntMaze-v4 "out of date"

COMPARE_STEPS = 100
PRE_STEPS_A = 20  # history of the env that is snapshotted
PRE_STEPS_B = 7  # a different history for the env restored into
SEED_A, SEED_B = 0, 2  # Pen's tar_length differs by an ulp between these two seeds (0 and 1 give equal ones)
# Hopper / Walker2d fall within ~60 steps under random actions; a PD controller that holds the joints
# at zero (plus noise) keeps them healthy, so the comparison covers healthy, contact-rich states.
# Observation slices of the joint angles and joint velocities.
PD_SLICES = {"hopper": (slice(2, 5), slice(8, 11)), "walker2d": (slice(2, 8), slice(11, 17))}
PD_KP, PD_KD, PD_NOISE = 1.0, 0.1, 0.1
ACTION_SCALE = {"ant": 0.3}  # full-scale random actions end an Ant episode within ~75 steps


def policy(family, obs, rng):
    """Actions [..., act_dim] for obs [..., obs_dim]: PD + noise for Hopper/Walker2d, else uniform noise."""
    act_dim = get_spec(NAMES[family]).act_dim
    noise = rng.uniform(-1.0, 1.0, obs.shape[:-1] + (act_dim,))
    if family in PD_SLICES:
        q, qd = PD_SLICES[family]
        return np.clip(-PD_KP * obs[..., q] - PD_KD * obs[..., qd] + PD_NOISE * noise, -1.0, 1.0)
    return ACTION_SCALE.get(family, 1.0) * noise


def stepped_env(family, seed, n_steps, rng, random_actions=False):
    """A fresh env reset with ``seed`` and stepped ``n_steps``; returns (env, last obs)."""
    env = make_env(NAMES[family])
    obs, _ = env.reset(seed=seed)
    for _ in range(n_steps):
        a = rng.uniform(-1.0, 1.0, env.action_space.shape) if random_actions else policy(family, obs, rng)
        obs, *_ = env.step(a)
    return env, obs


@pytest.mark.parametrize("family", list(NAMES))
def test_restore_is_bitwise(family):
    rng = np.random.default_rng(0)
    env_a, obs_a = stepped_env(family, SEED_A, PRE_STEPS_A, rng)
    snap = get_snapshot(env_a)
    assert np.array_equal(snap.obs, obs_a), "snapshot obs = what step returned"
    env_b, _ = stepped_env(family, SEED_B, PRE_STEPS_B, rng, random_actions=True)
    before = get_snapshot(env_b)
    for field in ("model", "attrs"):  # what reset randomised differs, so the test exercises its restore
        assert getattr(snap, field).size == 0 or not np.array_equal(getattr(before, field), getattr(snap, field))

    obs_b = restore(env_b, snap)
    assert np.array_equal(obs_b, obs_a)
    again = get_snapshot(env_b)
    for field in ("physics", "model", "attrs", "xpos", "obs"):
        assert np.array_equal(getattr(again, field), getattr(snap, field)), field
    assert again.elapsed_steps == snap.elapsed_steps == PRE_STEPS_A
    # Different generators: the equality below also shows that stepping never draws from np_random.
    assert env_a.unwrapped.np_random.bit_generator.state != env_b.unwrapped.np_random.bit_generator.state

    end = None
    for t in range(COMPARE_STEPS):
        a = policy(family, obs_a, rng)
        out_a, out_b = env_a.step(a), env_b.step(a)
        obs_a = out_a[0]
        assert np.array_equal(out_a[0], out_b[0]), f"obs differ at step {t}"
        assert out_a[1] == out_b[1], f"reward differs at step {t}: {out_a[1]} vs {out_b[1]}"
        assert (out_a[2], out_a[3]) == (out_b[2], out_b[3]), f"flags differ at step {t}"
        if end is None and (out_a[2] or out_a[3]):
            end = t
    limit = get_spec(NAMES[family]).max_episode_steps
    if PRE_STEPS_A + COMPARE_STEPS >= limit:  # Pen's 100-step limit falls inside the window: same step in both
        assert end == limit - PRE_STEPS_A - 1 and out_a[3] and out_b[3]
    else:  # all 100 compared steps were inside a live episode
        assert end is None


def test_time_limit_counter_is_restored():
    """A snapshot 5 steps before Hopper's 1000-step limit truncates at exactly that step after restore."""
    rng = np.random.default_rng(0)
    limit = get_spec(NAMES["hopper"]).max_episode_steps
    env_a, obs_a = stepped_env("hopper", 0, limit - 5, rng)
    snap = get_snapshot(env_a)
    assert snap.elapsed_steps == limit - 5
    env_b, _ = stepped_env("hopper", 1, 3, rng)
    restore(env_b, snap)
    for t in range(5):
        a = policy("hopper", obs_a, rng)
        out_a, out_b = env_a.step(a), env_b.step(a)
        obs_a = out_a[0]
        assert np.array_equal(out_a[0], out_b[0]) and out_a[1] == out_b[1]
        assert not out_a[2] and not out_b[2], "the PD controller keeps Hopper healthy"
        assert out_a[3] == out_b[3] == (t == 4)


def test_qpos_qvel_restore_is_not_bitwise():
    """Negative control (measured): qpos/qvel alone miss the solver warmstart; Hopper drifts from step 0."""
    rng = np.random.default_rng(0)
    env_a, obs_a = stepped_env("hopper", 0, PRE_STEPS_A, rng)
    env_b, _ = stepped_env("hopper", 1, PRE_STEPS_B, rng, random_actions=True)
    env_b.unwrapped.set_state(env_a.unwrapped.data.qpos.copy(), env_a.unwrapped.data.qvel.copy())
    _access(env_b).time_limit._elapsed_steps = PRE_STEPS_A
    max_diff = 0.0
    for _ in range(COMPARE_STEPS):
        a = policy("hopper", obs_a, rng)
        obs_a, *_ = env_a.step(a)
        obs_b, *_ = env_b.step(a)
        max_diff = max(max_diff, np.abs(obs_a - obs_b).max())
    assert 0.0 < max_diff < 1e-6  # tiny, but not zero; it grows with the horizon


def test_ant_needs_the_torso_xpos():
    """Negative control (measured): mj_forward alone recomputes the torso xpos at the current qpos,
    while the original still holds the start of its last substep; the first forward reward differs."""
    rng = np.random.default_rng(0)
    env_a, obs_a = stepped_env("ant", 0, PRE_STEPS_A, rng)
    snap = get_snapshot(env_a)
    env_b, _ = stepped_env("ant", 1, PRE_STEPS_B, rng, random_actions=True)
    restore(env_b, snap)
    mujoco.mj_forward(env_b.unwrapped.model, env_b.unwrapped.data)  # drop the restored torso row
    a = policy("ant", obs_a, rng)
    out_a, out_b = env_a.step(a), env_b.step(a)
    assert np.array_equal(out_a[0], out_b[0])
    assert out_a[1] != out_b[1]


def test_adroit_obs_is_stored_not_recomputed():
    """Negative control (measured): Door's observation reads site_xpos, a substep behind qpos after a
    step; recomputed on the restored (mj_forward-ed) data it differs from what the step returned."""
    rng = np.random.default_rng(0)
    env_a, obs_a = stepped_env("door", 0, PRE_STEPS_A, rng)
    env_b, _ = stepped_env("door", 1, PRE_STEPS_B, rng)
    assert np.array_equal(restore(env_b, get_snapshot(env_a)), obs_a)
    assert not np.array_equal(_access(env_b).current_obs(), obs_a)


@pytest.mark.parametrize("family", ["pen", "antmaze"])
def test_snapshot_pickle_and_flat_array_round_trip(family):
    rng = np.random.default_rng(0)
    env_a, _ = stepped_env(family, 0, 5, rng)
    snap = get_snapshot(env_a)
    row = snapshot_to_array(snap)
    assert row.ndim == 1 and row.dtype == np.float64
    for other in (pickle.loads(pickle.dumps(snap)), snapshot_from_array(row)):
        for field in ("physics", "model", "attrs", "xpos", "obs"):
            assert np.array_equal(getattr(other, field), getattr(snap, field)), field
        assert other.elapsed_steps == snap.elapsed_steps


# --- BatchEnv ---------------------------------------------------------------------------------


def test_batch_restore_subset_matches_single_env():
    family, rng = "door", np.random.default_rng(0)
    env_a, _ = stepped_env(family, 0, 3, rng)
    snaps = [get_snapshot(env_a)]
    for _ in range(4):
        env_a.step(rng.uniform(-1.0, 1.0, env_a.action_space.shape))
    snaps.append(get_snapshot(env_a))

    batch = BatchEnv(NAMES[family], 4)
    assert not batch.alive.any()
    obs = batch.restore([3, 1], snaps)
    assert np.array_equal(obs, np.stack([s.obs for s in snaps]))
    assert batch.alive.tolist() == [False, True, False, True]
    actions = rng.uniform(-1, 1, (10, 4, batch.act_dim))  # [T, N, act_dim]
    out = [batch.step(a) for a in actions]
    for i, snap in ((3, snaps[0]), (1, snaps[1])):
        env = make_env(NAMES[family])
        env.reset(seed=123)
        restore(env, snap)
        for t, (o, r, te, tr) in enumerate(out):
            ref = env.step(actions[t, i])
            assert np.array_equal(o[i], ref[0]) and r[i] == ref[1] and (te[i], tr[i]) == ref[2:4]
        # The batch's snapshot equals the single env's after the same steps.
        assert np.array_equal(snapshot_to_array(batch.snapshots([i])[0]), snapshot_to_array(get_snapshot(env)))
    for o, r, te, tr in out:  # rows of envs that were never alive
        assert not o[[0, 2]].any() and not r[[0, 2]].any() and not te[[0, 2]].any() and not tr[[0, 2]].any()
    batch.close()


def test_batch_alive_mask():
    """Hopper under full-scale random actions: finished envs are not stepped and keep zero rows."""
    n, seed, rng = 8, 0, np.random.default_rng(0)
    batch = BatchEnv(NAMES["hopper"], n)
    batch.reset(seed)
    actions = rng.uniform(-1, 1, (200, n, 3))  # [T, N, act_dim]
    out = [batch.step(a) for a in actions]
    ended_at = np.full(n, -1)
    for t, (o, r, te, tr) in enumerate(out):
        ended_at[(te | tr) & (ended_at < 0)] = t
    assert (ended_at >= 0).all() and len(set(ended_at.tolist())) > 1, "all end, at different steps"
    assert not batch.alive.any()
    for i in range(n):
        env = make_env(NAMES["hopper"])
        env.reset(seed=seed + i)
        for t, (o, r, te, tr) in enumerate(out):
            if t <= ended_at[i]:
                ref = env.step(actions[t, i])
                assert np.array_equal(o[i], ref[0]) and r[i] == ref[1] and (te[i], tr[i]) == ref[2:4]
            else:
                assert not o[i].any() and r[i] == 0.0 and not te[i] and not tr[i]
    batch.close()


def test_batch_group_from_one_snapshot():
    """8 envs restored to one state: equal actions give equal trajectories, different actions different ones."""
    family, n, rng = "ant", 8, np.random.default_rng(0)
    env_a, _ = stepped_env(family, 0, PRE_STEPS_A, rng)
    snap = get_snapshot(env_a)
    batch = BatchEnv(NAMES[family], n)
    for same in (True, False):
        batch.restore(np.arange(n), [snap] * n)
        for t in range(30):
            a = policy(family, np.zeros((1 if same else n, batch.obs_dim)), rng)  # [1 or N, act_dim]
            obs, reward, _, _ = batch.step(np.broadcast_to(a, (n, batch.act_dim)))
            if same:
                assert (obs == obs[0]).all() and (reward == reward[0]).all(), f"group members differ at step {t}"
        assert batch.alive.all()
        if not same:
            assert len({row.tobytes() for row in obs}) == n and len(set(reward.tolist())) == n
    batch.close()


def test_batch_workers_match_in_process():
    n, rng = 6, np.random.default_rng(0)
    env_a, _ = stepped_env("hopper", 0, PRE_STEPS_A, rng)
    snap = get_snapshot(env_a)
    actions = rng.uniform(-1, 1, (60, n, 3))  # big actions: envs end at different steps
    results = []
    for workers in (0, 2):
        batch = BatchEnv(NAMES["hopper"], n, num_workers=workers)
        run = [batch.reset(seed=3)]
        run += [x for a in actions[:30] for x in batch.step(a)]
        run.append(batch.alive.copy())
        assert 0 < run[-1].sum() < n, "some envs ended, some not: the alive mask is exercised"
        run.append(batch.restore([4, 1, 2], [snap] * 3))  # across the worker boundary (0-2 | 3-5)
        run += [x for a in actions[30:] for x in batch.step(a)]
        run += [snapshot_to_array(s) for s in batch.snapshots()]
        results.append(run)
        batch.close()
    assert len(results[0]) == len(results[1])
    for x, y in zip(*results):
        assert x.dtype == y.dtype and np.array_equal(x, y)


@pytest.mark.parametrize("family", list(NAMES))
def test_batch_env_on_never_reset_envs_restores_and_resets(family):
    """A BatchEnv is built on environments that were never reset (AntMaze creates ``goal`` only in
    reset): restoring into it, before any reset, continues the original bitwise; a reset works too."""
    rng = np.random.default_rng(0)
    env_a, obs_a = stepped_env(family, SEED_A, PRE_STEPS_A, rng)
    snap = get_snapshot(env_a)
    batch = BatchEnv(NAMES[family], 2)
    assert np.array_equal(batch.restore([1], [snap])[0], obs_a)
    for t in range(10):
        a = policy(family, obs_a, rng)
        obs_a, reward_a, term_a, trunc_a, _ = env_a.step(a)
        obs, reward, term, trunc = batch.step(np.stack([np.zeros_like(a), a]))
        assert np.array_equal(obs[1], obs_a) and reward[1] == reward_a and (term[1], trunc[1]) == (term_a, trunc_a)
        if term_a or trunc_a:
            break
    obs = batch.reset(seed=SEED_A)
    assert obs.shape == (2, batch.obs_dim) and np.isfinite(obs).all() and batch.alive.all()
    batch.close()


def test_a_worker_ignores_ctrl_c_and_keeps_stepping():
    """Ctrl-C reaches every process of a terminal's group: the workers leave it to the parent (one line, no
    traceback per worker) and stay usable until the parent closes them."""
    import os
    import signal

    with BatchEnv(NAMES["hopper"], 2, num_workers=1) as batch:
        batch.reset(seed=3)
        os.kill(batch._procs[0].pid, signal.SIGINT)
        obs, reward, terminated, truncated = batch.step(np.zeros((2, batch.act_dim)))
        assert batch._procs[0].is_alive() and np.isfinite(obs).all() and reward.shape == (2,)
