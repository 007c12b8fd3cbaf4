"""BatchEnv's step equals gymnasium's own per-environment step, bitwise, for every family.

Hopper, Walker2d and Ant step through common/state.py's batched step (physics per env, then
observation, reward, terminated and truncated for the whole batch in numpy); Adroit and AntMaze
through gymnasium's ``env.step``. For each family a BatchEnv and one reference gymnasium env per
row get the same actions: uniform random ones, a PD controller that keeps Hopper / Walker2d up (long
episodes), and a seeded Decision Transformer through ContextWindow (closed loop, float32 actions).
The rows start from resets, from mid-episode snapshots and from snapshots a few steps before the
time limit; envs that end are restored again from the batch's own snapshots of live rows, so the
groups mix finished, restored and running envs. Every step compares obs (``np.array_equal``),
reward and flags (``==``), the physics state after the step (``mj_getState``, plus ``xpos`` that
Ant's next reward reads) and, at the end, the snapshots.
"""

import dataclasses
import warnings

import mujoco
import numpy as np
import pytest
import torch
from helpers import NAMES

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from common.envs import get_spec, make_env
    from common.model import ContextWindow, DecisionTransformer, DTConfig
    from common.state import INTEGRATION, BatchEnv, get_snapshot, restore, snapshot_to_array

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")  # AntMaze-v4 "out of date"
torch.set_num_threads(1)  # a tiny model: on a shared 2-core CPU extra threads only contend

BATCHED = ("hopper", "walker2d", "ant")
N_ENVS = 8
STEPS = {"hopper": 300, "walker2d": 300, "ant": 200, "door": 60, "hammer": 60, "pen": 60, "antmaze": 60}
"""Steps per rollout: long for the cheap batched families; Adroit / AntMaze cost ~1 ms a step."""
PRE_STEPS = 15  # history of the donor env whose snapshots start some rows mid-episode
LATE = 9  # rows restored this many steps before the time limit truncate inside the rollout
RESTORE_EVERY = 25  # steps between restores of ended rows from snapshots of live ones
PD_SLICES = {"hopper": (slice(2, 5), slice(8, 11)), "walker2d": (slice(2, 8), slice(11, 17))}
PD_KP, PD_KD, PD_NOISE = 1.0, 0.1, 0.1
NOISE_SCALE = {"ant": 0.3}  # the "pd" source for the others: scaled uniform noise (full-scale Ant falls at once)


class DTPolicy:
    """A seeded tiny Decision Transformer acting through ContextWindow, as the finetuning scripts do."""

    def __init__(self, n, obs_dim, act_dim, seed):
        torch.manual_seed(seed)
        self.model = DecisionTransformer(DTConfig(obs_dim, act_dim, hidden_size=16, n_layer=1, n_head=1, dropout=0.0))
        self.model.eval()
        self.window = ContextWindow(n, 5, obs_dim, act_dim)
        self.generator = torch.Generator().manual_seed(seed)
        self.obs_scale = 0.1

    def start(self, idx, obs):
        self.window.start(idx, obs[idx] * self.obs_scale, np.ones(len(idx)))

    def act(self, obs):
        action, *_ = self.window.act(self.model, deterministic=False, generator=self.generator)
        return action.numpy()  # float32, as a script passes it to BatchEnv.step

    def push(self, idx, action, obs):
        self.window.push_action(idx, action[idx])
        self.window.push_step(idx, obs[idx] * self.obs_scale, np.ones(len(idx)))


def actions_for(source, family, obs, rng, act_dim, dt):
    noise = rng.uniform(-1.0, 1.0, (len(obs), act_dim))
    if source == "uniform":
        return noise
    if source == "dt":
        return dt.act(obs)
    if family in PD_SLICES:
        q, qd = PD_SLICES[family]
        return np.clip(-PD_KP * obs[:, q] - PD_KD * obs[:, qd] + PD_NOISE * noise, -1.0, 1.0)
    return NOISE_SCALE.get(family, 1.0) * noise


def physics_state(model, data):
    state = np.empty(mujoco.mj_stateSize(model, INTEGRATION))
    mujoco.mj_getState(model, data, state, INTEGRATION)
    return state


def assert_same_env(family, batch, i, ref, where):
    """The batch's env i and the reference env hold the same physics (and what the next step reads)."""
    g = batch._group
    ru = ref.unwrapped
    assert np.array_equal(physics_state(g.models[i], g.datas[i]), physics_state(ru.model, ru.data)), where
    if family in ("ant", "antmaze"):  # the torso xpos before the step enters the forward reward
        assert np.array_equal(g.datas[i].xpos, ru.data.xpos), where


def run_and_compare(family, source, num_threads=1, seed=0):
    name = NAMES[family]
    spec = get_spec(name)
    rng = np.random.default_rng(seed)
    batch = BatchEnv(name, N_ENVS, num_threads=num_threads)
    assert (batch._group.rule is not None) == (family in BATCHED), "dispatch: batched step or gymnasium's"
    refs = [make_env(name) for _ in range(N_ENVS)]
    dt = DTPolicy(N_ENVS, batch.obs_dim, batch.act_dim, seed) if source == "dt" else None

    # Starts: rows 0-3 from resets, 4-5 mid-episode, 6-7 a few steps before the time limit.
    obs = batch.reset(seed=seed)
    for i, env in enumerate(refs):
        assert np.array_equal(obs[i], env.reset(seed=seed + i)[0])
    donor = make_env(name)
    donor_obs, _ = donor.reset(seed=seed + 100)
    for _ in range(PRE_STEPS):
        donor_obs, *_ = donor.step(actions_for("pd", family, donor_obs[None], rng, batch.act_dim, None)[0])
    mid = get_snapshot(donor)
    late = dataclasses.replace(mid, elapsed_steps=spec.max_episode_steps - LATE)
    rows, snaps = [4, 5, 6, 7], [mid, mid, late, dataclasses.replace(late, elapsed_steps=late.elapsed_steps + 3)]
    obs[rows] = batch.restore(rows, snaps)
    for i, snap in zip(rows, snaps):
        assert np.array_equal(obs[i], restore(refs[i], snap))
    if dt is not None:
        dt.start(np.arange(N_ENVS), obs)

    ended = truncated_seen = terminated_seen = restored = 0
    for t in range(STEPS[family]):
        a = actions_for(source, family, obs, rng, batch.act_dim, dt)  # [N, act_dim]
        alive = batch.alive.copy()
        step_obs, reward, terminated, truncated = batch.step(a)
        a64 = np.asarray(a, dtype=np.float64)  # BatchEnv casts; gymnasium gets the same float64 row
        for i in range(N_ENVS):
            where = f"{family} {source} step {t} env {i}"
            if not alive[i]:
                assert not step_obs[i].any() and reward[i] == 0.0 and not terminated[i] and not truncated[i], where
                continue
            ref_obs, ref_reward, ref_term, ref_trunc, _ = refs[i].step(a64[i])
            assert np.array_equal(step_obs[i], ref_obs), where
            assert reward[i] == ref_reward, f"{where}: {reward[i]!r} vs {ref_reward!r}"
            assert (terminated[i], truncated[i]) == (ref_term, ref_trunc), where
            assert_same_env(family, batch, i, refs[i], where)
        done = alive & (terminated | truncated)
        assert not (batch.alive & done).any()
        ended += int(done.sum())
        terminated_seen += int((alive & terminated).sum())
        truncated_seen += int((alive & truncated).sum())
        obs = np.where(alive[:, None], step_obs, obs)
        live = np.flatnonzero(batch.alive)
        if dt is not None and live.size:
            dt.push(live, np.asarray(a, dtype=np.float32), obs)
        dead = np.flatnonzero(~batch.alive)
        if t % RESTORE_EVERY == RESTORE_EVERY - 1 and dead.size and live.size:
            # ended rows continue from live rows' current states, taken from the batch itself
            donors = live[np.arange(dead.size) % live.size]
            snaps = batch.snapshots(donors)
            obs[dead] = batch.restore(dead, snaps)
            for i, snap in zip(dead, snaps):
                assert np.array_equal(obs[i], restore(refs[i], snap))
            if dt is not None:
                dt.start(dead, obs)
            restored += dead.size

    for i, snap in enumerate(batch.snapshots()):
        assert np.array_equal(snapshot_to_array(snap), snapshot_to_array(get_snapshot(refs[i]))), f"snapshot {i}"
    batch.close()
    return dict(ended=ended, terminated=terminated_seen, truncated=truncated_seen, restored=restored)


@pytest.mark.parametrize("source", ["uniform", "pd", "dt"])
@pytest.mark.parametrize("family", list(NAMES))
def test_batch_step_equals_gymnasium(family, source):
    stats = run_and_compare(family, source)
    assert stats["truncated"] >= 2, "the rows started near the time limit truncate inside the rollout"
    if family in ("hopper", "walker2d") and source == "uniform":
        assert stats["terminated"] > 0 and stats["restored"] > 0, "falls, then restores into ended rows"


@pytest.mark.parametrize("family", ["hopper", "ant", "door", "antmaze"])
def test_batch_step_threads_equal_gymnasium(family):
    """Two threads (batched physics; Door, AntMaze: gymnasium's steps): each env is still stepped alone, in order."""
    stats = run_and_compare(family, "uniform", num_threads=2, seed=1)
    assert stats["ended"] > 0


UNHEALTHY_CASES = [  # (family, MjData field, index, value, gymnasium terminates after one step)
    ("hopper", "qpos", 1, 0.6, True),  # z below healthy_z_range
    ("hopper", "qpos", 1, 0.72, False),  # z just inside it
    ("hopper", "qpos", 2, 0.5, True),  # angle outside healthy_angle_range
    ("hopper", "qvel", 5, 150.0, True),  # a velocity outside healthy_state_range (z and angle stay in theirs)
    ("walker2d", "qpos", 1, 0.6, True),  # z below
    ("walker2d", "qpos", 1, 2.3, True),  # z above
    ("walker2d", "qpos", 2, 1.5, True),  # angle
    ("ant", "qpos", 2, 1.5, True),  # z above
    ("ant", "qpos", 2, 0.95, False),  # z just inside (below 0.2 the contacts push it back within a step)
    ("ant", "qvel", 3, np.nan, None),  # non-finite: MuJoCo resets the data (and warns); only equality checked
]


@pytest.mark.parametrize("family,field_,index,value,expect", UNHEALTHY_CASES)
def test_batch_step_health_bounds(family, field_, index, value, expect, tmp_path, monkeypatch):
    """Each of gymnasium's healthy checks, from states on either side of its bound, batched as gymnasium."""
    monkeypatch.chdir(tmp_path)  # MuJoCo appends its instability warning to ./MUJOCO_LOG.TXT
    name = NAMES[family]
    env = make_env(name)
    env.reset(seed=0)
    getattr(env.unwrapped.data, field_)[index] = value
    snap = get_snapshot(env)
    batch = BatchEnv(name, 2)
    batch.restore([0, 1], [snap, snap])
    ref = make_env(name)
    restore(ref, snap)
    a = np.full((2, batch.act_dim), 0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        step_obs, reward, terminated, truncated = batch.step(a)
        ref_obs, ref_reward, ref_term, ref_trunc, _ = ref.step(a[0])
    for i in range(2):
        assert np.array_equal(step_obs[i], ref_obs) and reward[i] == ref_reward
        assert (terminated[i], truncated[i]) == (ref_term, ref_trunc)
    if expect is not None:
        assert ref_term == expect, "the case exercises the bound it names"
    batch.close()
