"""Bitwise snapshot / restore of an environment's state, and a batch of environments built on it.

Why bitwise. GRPO-DT (paper Algorithm 1, line 6) restores every member of a group to the same
state and rolls each out with its own sampled actions; the group-normalised advantage then
credits the differences between returns to the actions alone. The paper calls this state
consistency. If a restored copy drifts from the original, even by one ulp, the drift grows
through contacts and becomes return variance that the advantage wrongly assigns to the actions.
We therefore require exact equality: after ``restore(env2, snap)`` into another instance (other
seed, other history) the same actions give identical observations, rewards and flags, checked
with ``np.array_equal`` and ``==`` in ``tests/test_state.py``.

What a snapshot holds (measured in ``tests/test_state.py``, which also shows what a qpos/qvel-only restore loses):

- ``mj_getState(mjSTATE_INTEGRATION)``: time, qpos, qvel, act, ``qacc_warmstart``, ctrl, applied
  forces, mocap, ... qpos/qvel alone are not enough: the constraint solver starts from the
  previous step's accelerations (warmstart), so a qpos/qvel restore drifts, depending on the
  state, by up to 1e-15 (Hopper) .. 6e-6 (Pen) within 100 steps, and the drift grows.
- The TimeLimit counter ``_elapsed_steps`` (every family), so truncation comes at the same step.
- Ant, AntMaze: the torso row of ``data.xpos``. The step reads it *before* integrating for the
  forward reward, and after an ``mj_step`` it still holds the position at the start of the last
  substep; ``mj_forward`` would recompute it at the current qpos (first reward off by ~2e-3).
- Door: ``model.body_pos`` of the door frame; Hammer: ``model.body_pos`` of the nail board; Pen:
  ``model.body_quat`` of the target, plus the Python floats ``pen_length`` and ``tar_length``; all
  three are drawn at reset and read by the step.
- AntMaze: the Python attribute ``goal`` (reward, termination) and the target site position
  (drawing only, copied so that the restored model is the original's).
- The observation itself. Adroit observations read ``site_xpos`` / ``xpos``, which after a step
  are a substep behind qpos, like the torso above; after ``mj_forward`` they are current, so
  recomputing the observation on a restored env gives other numbers than the original step did.

Not needed: the env's ``np_random`` (only reset draws from it; the tests restore across seeds).

Restoring calls ``mj_forward`` after ``mj_setState`` so that the derived quantities (contacts,
site positions) are consistent for any reader; the next ``mj_step`` recomputes them anyway.
Cost per restore, measured: 5 us (Hopper) .. 63 us (Pen), mostly ``mj_forward``. Size: the flat
``snapshot_to_array`` row is 75 (Hopper), 186 (Ant) .. 407 (Hammer) float64 numbers, so one per
step of 32 trajectories x 1000 steps is 19-104 MB.
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import os
import signal
import traceback
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import gymnasium as gym
import mujoco
import numpy as np

from common.envs import DATASETS, get_spec, make_env

INTEGRATION = mujoco.mjtState.mjSTATE_INTEGRATION
SNAPSHOT_HEADER = 6
"""Leading numbers of ``snapshot_to_array``: elapsed_steps and the five field lengths."""
_EMPTY = np.empty(0)


@dataclass(slots=True)
class Snapshot:
    """The complete state of one environment; plain numpy arrays, picklable."""

    physics: np.ndarray
    """``mj_getState(mjSTATE_INTEGRATION)``, float64."""
    model: np.ndarray
    """Model rows the env randomises at reset (door frame, nail board, pen target, maze target site), flat."""
    attrs: np.ndarray
    """Python attributes the step reads (Pen: pen_length, tar_length; AntMaze: goal), flat."""
    xpos: np.ndarray
    """The ``data.xpos`` row the step reads before integrating (Ant, AntMaze: torso), else empty."""
    obs: np.ndarray
    """The observation the env returned in this state."""
    elapsed_steps: int
    """TimeLimit counter."""


@dataclass(frozen=True)
class _FamilyState:
    """What a family needs beyond the integration state and the TimeLimit counter."""

    model_rows: tuple[tuple[str, str], ...] = ()
    """(mjModel array, attribute of the unwrapped env holding the row index)."""
    attrs: tuple[tuple[str, tuple[int, ...]], ...] = ()
    """Python attributes of the unwrapped env, with their shapes (``()``: a float).

    The shapes are declared, not read from the env: AntMaze creates ``goal`` only in its first
    ``reset``, and a ``BatchEnv`` builds its access objects on environments that were never reset."""
    xpos_body: str | None = None
    """Body whose ``data.xpos`` row the step reads before integrating."""


_FAMILY_STATE = {
    "hopper": _FamilyState(),
    "walker2d": _FamilyState(),
    "ant": _FamilyState(xpos_body="torso"),
    "door": _FamilyState(model_rows=(("body_pos", "door_body_id"),)),
    "hammer": _FamilyState(model_rows=(("body_pos", "target_body_id"),)),
    "pen": _FamilyState(
        model_rows=(("body_quat", "target_obj_body_id"),), attrs=(("pen_length", ()), ("tar_length", ()))
    ),
    "antmaze": _FamilyState(model_rows=(("site_pos", "target_site_id"),), attrs=(("goal", (2,)),), xpos_body="torso"),
}
_FAMILY_OF_ENV_ID = {spec.env_id: spec.family for spec in DATASETS.values()}


class _EnvAccess:
    """Everything ``get`` / ``restore`` touch in one env, looked up once (wrappers, views, sizes)."""

    def __init__(self, env: gym.Env):
        u = self.unwrapped = env.unwrapped
        self.family = _FAMILY_OF_ENV_ID[u.spec.id]
        fam = _FAMILY_STATE[self.family]
        # AntMaze's model / data are those of its inner Ant env (whose model includes the maze walls).
        self.mj_model, self.mj_data = u.model, u.data
        self.physics_size = mujoco.mj_stateSize(self.mj_model, INTEGRATION)

        self.time_limit, self.order_enforcing, obs_wrappers = None, [], []
        e = env
        while e is not u:
            if isinstance(e, gym.wrappers.TimeLimit):
                self.time_limit = e
            elif isinstance(e, gym.wrappers.OrderEnforcing):
                self.order_enforcing.append(e)
            elif isinstance(e, gym.ObservationWrapper):
                obs_wrappers.append(e)
            e = e.env
        assert self.time_limit is not None, "make_env always adds a TimeLimit"
        self.obs_wrappers = obs_wrappers[::-1]  # applied inner to outer

        # Views into mjModel arrays stay valid for the model's lifetime.
        self.model_views = [(getattr(self.mj_model, field)[getattr(u, idx)]) for field, idx in fam.model_rows]
        self.attr_names = tuple(name for name, _ in fam.attrs)
        self.attr_shapes = [shape for _, shape in fam.attrs]
        self.xpos_row = None
        if fam.xpos_body is not None:
            self.xpos_row = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, fam.xpos_body)
        self._restored: Snapshot | None = None

    def current_obs(self) -> np.ndarray:
        """The observation of the current data, as ``step`` returns it (unwrapped obs + wrapper transforms)."""
        u = self.unwrapped
        obs = u._get_obs(u.ant_env._get_obs()) if self.family == "antmaze" else u._get_obs()
        for w in self.obs_wrappers:
            obs = w.observation(obs)
        return obs

    def get(self, obs: np.ndarray | None = None) -> Snapshot:
        """Snapshot of the current state; ``obs`` is the env's last observation where the caller knows it."""
        physics = np.empty(self.physics_size)
        mujoco.mj_getState(self.mj_model, self.mj_data, physics, INTEGRATION)
        model = np.concatenate([v.ravel() for v in self.model_views]) if self.model_views else _EMPTY
        if self.attr_names:
            attrs = np.concatenate([np.ravel(getattr(self.unwrapped, a)) for a in self.attr_names]).astype(np.float64)
        else:
            attrs = _EMPTY
        xpos = self.mj_data.xpos[self.xpos_row].copy() if self.xpos_row is not None else _EMPTY
        elapsed = int(self.time_limit._elapsed_steps)
        if obs is None:
            r = self._restored
            # Unchanged since the last restore: its data went through mj_forward, so recomputing the
            # observation would give the current-qpos numbers, not the ones the original step returned.
            unchanged = (
                r is not None
                and r.elapsed_steps == elapsed
                and np.array_equal(r.physics, physics)
                and np.array_equal(r.model, model)
                and np.array_equal(r.attrs, attrs)
            )
            obs = r.obs if unchanged else self.current_obs()
        return Snapshot(physics, model, attrs, xpos, np.array(obs, dtype=np.float64), elapsed)

    def restore(self, snap: Snapshot) -> np.ndarray:
        """Put the env into ``snap``; returns the observation there."""
        lo = 0
        for v in self.model_views:
            v[...] = snap.model[lo : lo + v.size].reshape(v.shape)
            lo += v.size
        lo = 0
        for name, shape in zip(self.attr_names, self.attr_shapes):
            size = int(np.prod(shape))
            value = snap.attrs[lo : lo + size]
            setattr(self.unwrapped, name, value.reshape(shape).copy() if shape else value[0])
            lo += size
        # Model rows first: mj_forward computes the kinematics with them.
        mujoco.mj_setState(self.mj_model, self.mj_data, snap.physics, INTEGRATION)
        mujoco.mj_forward(self.mj_model, self.mj_data)
        if self.xpos_row is not None:
            self.mj_data.xpos[self.xpos_row] = snap.xpos
        self.time_limit._elapsed_steps = snap.elapsed_steps
        for w in self.order_enforcing:
            w._has_reset = True  # a fresh env may be restored without a reset
        self._restored = snap
        return snap.obs.copy()


def _access(env: gym.Env) -> _EnvAccess:
    """The env's cached ``_EnvAccess`` (kept in the outer wrapper's own ``__dict__``)."""
    acc = env.__dict__.get("_puredt_state_access")
    if acc is None:
        acc = env.__dict__["_puredt_state_access"] = _EnvAccess(env)
    return acc


def get_snapshot(env: gym.Env) -> Snapshot:
    """The complete state of an env made by ``common.envs.make_env`` (after a reset); does not change it."""
    return _access(env).get()


def restore(env: gym.Env, snap: Snapshot) -> np.ndarray:
    """Put ``env`` (same dataset family, any seed or history) into ``snap``; returns the observation there."""
    return _access(env).restore(snap)


def snapshot_to_array(snap: Snapshot) -> np.ndarray:
    """One flat float64 row: [elapsed_steps, 5 lengths, physics, model, attrs, xpos, obs].

    Rows of one dataset have equal length, so a replay buffer can keep them as one [T, D] array.
    """
    parts = (snap.physics, snap.model, snap.attrs, snap.xpos, snap.obs)
    header = [snap.elapsed_steps] + [p.size for p in parts]
    return np.concatenate([np.asarray(header, dtype=np.float64), *parts])


def snapshot_from_array(row: np.ndarray) -> Snapshot:
    """Inverse of ``snapshot_to_array`` (float64 holds the integer header exactly)."""
    sizes = row[1:SNAPSHOT_HEADER].astype(np.int64)
    bounds = np.cumsum(np.concatenate([[SNAPSHOT_HEADER], sizes]))
    parts = [np.array(row[lo:hi], dtype=np.float64) for lo, hi in itertools.pairwise(bounds)]
    return Snapshot(*parts, elapsed_steps=int(row[0]))


# --- One batched step for Hopper, Walker2d and Ant --------------------------------------------
# gymnasium steps one environment at a time in Python: Hopper-v5.step with its is_healthy,
# state_vector, _get_obs and the TimeLimit wrapper cost about as much as the physics itself (a
# profile of GRPO-DT's sub-trajectories: 29% each). For these three families ``_EnvGroup`` steps
# the physics of all alive environments on their own MjData (on threads where asked: mj_step
# releases the GIL), then computes observation, reward, terminated and truncated for the whole
# batch with numpy, repeating gymnasium 1.4.0's arithmetic operation by operation, so that every
# row is bitwise what the environment's own ``step`` returns (tests/test_batch_step.py compares
# them step by step). Adroit and AntMaze keep gymnasium's per-environment step.

_ENVS_PER_THREAD = 2
"""A step uses at most count // 2 threads: one env alone on a thread would cost its hand-off (tens of
microseconds) for no overlap."""


def default_physics_threads(num_workers: int = 0) -> int:
    """The CPUs this process may run on, shared among ``num_workers`` worker processes (at least 1 each).

    Which thread steps an env never changes its result (each env is stepped by one thread, alone and in
    order), so the default follows the machine."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cpus // max(1, num_workers))


_QVEL_CLIP = 10
"""Hopper-v5 / Walker2d-v5 ``_get_obs``: ``np.clip(qvel, -10, 10)``."""


@dataclass(frozen=True)
class _LocomotionStep:
    """The constants of one environment's gymnasium step, read from the instance (so its kwargs count)."""

    family: str
    frame_skip: int
    dt: float
    forward_reward_weight: float
    ctrl_cost_weight: float
    healthy_reward: float
    terminate_when_unhealthy: bool
    healthy_z_range: tuple[float, float]
    skipped_qpos: int
    """Leading qpos entries left out of the observation (the x or xy position)."""
    healthy_angle_range: tuple[float, float] | None = None
    """Hopper, Walker2d."""
    healthy_state_range: tuple[float, float] | None = None
    """Hopper: bounds on qpos[2:] and qvel."""
    contact_cost_weight: float = 0.0
    """Ant."""
    contact_force_range: tuple[float, float] = (0.0, 0.0)
    """Ant: clip of ``data.cfrc_ext`` before its squared sum."""
    main_body: int = -1
    """Ant: the body whose ``data.xpos`` gives the forward velocity."""

    @staticmethod
    def of(family: str, u) -> _LocomotionStep | None:
        """The step of unwrapped env ``u``, or None where it has no batched form here."""
        if family not in ("hopper", "walker2d", "ant"):
            return None
        common = dict(
            family=family,
            frame_skip=u.frame_skip,
            dt=u.dt,
            forward_reward_weight=u._forward_reward_weight,
            ctrl_cost_weight=u._ctrl_cost_weight,
            healthy_reward=u._healthy_reward,
            terminate_when_unhealthy=u._terminate_when_unhealthy,
            healthy_z_range=u._healthy_z_range,
        )
        exclude = u._exclude_current_positions_from_observation
        if family == "ant":
            if u._include_cfrc_ext_in_observation:  # make_env leaves the contact forces out (D4RL's 27)
                return None
            return _LocomotionStep(
                **common,
                skipped_qpos=2 * exclude,
                contact_cost_weight=u._contact_cost_weight,
                contact_force_range=u._contact_force_range,
                main_body=u.model.body(u._main_body).id,
            )
        return _LocomotionStep(
            **common,
            skipped_qpos=1 * exclude,
            healthy_angle_range=u._healthy_angle_range,
            healthy_state_range=u._healthy_state_range if family == "hopper" else None,
        )


def _locomotion_outputs(
    rule: _LocomotionStep,
    qpos: np.ndarray,
    qvel: np.ndarray,
    x_before: np.ndarray,
    x_after: np.ndarray,
    actions: np.ndarray,
    cfrc_ext: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """gymnasium's step after the physics for n envs at once: obs [n, obs_dim], reward [n], terminated [n].

    qpos [n, nq], qvel [n, nv] after the step; x_before / x_after [n]: the forward position the
    step differentiates (qpos[0]; Ant: the main body's xpos x); actions [n, act_dim] as given to
    the step; cfrc_ext [n, nbody, 6] (Ant). Each line repeats the gymnasium line named beside
    it, elementwise or as a per-row sum, so every row is bitwise the single environment's value
    (numpy sums each contiguous row in the order it sums the env's own 1-D array; the tests check
    it on every family's rows).
    """
    x_velocity = (x_after - x_before) / rule.dt  # step: (x_position_after - x_position_before) / self.dt
    if rule.family == "ant":
        obs = np.concatenate((qpos[:, rule.skipped_qpos :], qvel), axis=1)  # _get_obs
        state = np.concatenate((qpos, qvel), axis=1)  # is_healthy: state_vector()
        min_z, max_z = rule.healthy_z_range
        healthy = np.isfinite(state).all(axis=1) & (min_z <= state[:, 2]) & (state[:, 2] <= max_z)
        forward_reward = x_velocity * rule.forward_reward_weight  # _get_rew
    else:
        obs = np.concatenate((qpos[:, rule.skipped_qpos :], np.clip(qvel, -_QVEL_CLIP, _QVEL_CLIP)), axis=1)
        z, angle = qpos[:, 1], qpos[:, 2]  # is_healthy
        (min_z, max_z), (min_angle, max_angle) = rule.healthy_z_range, rule.healthy_angle_range
        healthy = (min_z < z) & (z < max_z) & (min_angle < angle) & (angle < max_angle)
        if rule.healthy_state_range is not None:  # Hopper: all of state_vector()[2:] in range
            min_state, max_state = rule.healthy_state_range
            state = np.concatenate((qpos, qvel), axis=1)[:, 2:]
            healthy &= np.all((min_state < state) & (state < max_state), axis=1)
        forward_reward = rule.forward_reward_weight * x_velocity
    rewards = forward_reward + healthy * rule.healthy_reward  # healthy_reward: is_healthy * _healthy_reward
    costs = rule.ctrl_cost_weight * np.sum(np.square(actions), axis=1)  # control_cost
    if rule.family == "ant":  # costs = ctrl_cost + contact_cost
        min_value, max_value = rule.contact_force_range
        contact_forces = np.clip(cfrc_ext, min_value, max_value)  # contact_forces
        costs = costs + rule.contact_cost_weight * np.sum(np.square(contact_forces), axis=(1, 2))  # contact_cost
    reward = rewards - costs
    terminated = ~healthy & rule.terminate_when_unhealthy
    return obs, reward, terminated


class _EnvGroup:
    """Environments of one process; the same code runs in-process and inside each worker."""

    def __init__(self, name: str, n: int, num_threads: int = 1):
        self.envs = [make_env(name) for _ in range(n)]
        self.access = [_access(e) for e in self.envs]
        spec = get_spec(name)
        self.obs_dim, self.act_dim = spec.obs_dim, spec.act_dim
        self.last_obs = np.zeros((n, self.obs_dim))
        """The observation each env last returned (also after it finished); goes into its snapshot."""
        self.rule = _LocomotionStep.of(spec.family, self.envs[0].unwrapped) if n else None
        """Hopper, Walker2d, Ant: the batched step's constants; None: gymnasium's own step per env."""
        self.models = [a.mj_model for a in self.access]
        self.datas = [a.mj_data for a in self.access]
        self.elapsed = np.zeros(n, dtype=np.int64)
        """The batched step's TimeLimit counters (written into the wrappers when a snapshot is taken)."""
        self.max_episode_steps = self.access[0].time_limit._max_episode_steps if n else 0
        self.num_threads = num_threads
        self._pool = ThreadPoolExecutor(num_threads - 1) if num_threads > 1 else None

    def reset(self, seeds: Sequence[int | None]) -> np.ndarray:
        for i, (env, seed) in enumerate(zip(self.envs, seeds)):
            self.last_obs[i] = env.reset(seed=seed)[0]
            self.access[i]._restored = None
            self.elapsed[i] = self.access[i].time_limit._elapsed_steps
        return self.last_obs.copy()

    def restore(self, indices: np.ndarray, snaps: Sequence[Snapshot]) -> np.ndarray:
        obs = np.zeros((len(indices), self.obs_dim))
        for k, (i, snap) in enumerate(zip(indices, snaps)):
            obs[k] = self.last_obs[i] = self.access[i].restore(snap)
            self.elapsed[i] = snap.elapsed_steps
        return obs

    def step(self, actions: np.ndarray, alive: np.ndarray):
        n = len(self.envs)
        obs = np.zeros((n, self.obs_dim))
        reward = np.zeros(n)
        terminated = np.zeros(n, dtype=bool)
        truncated = np.zeros(n, dtype=bool)
        ids = np.flatnonzero(alive)
        if self.rule is not None:
            if ids.size:
                obs[ids], reward[ids], terminated[ids], truncated[ids] = self._batched_step(ids, actions[ids])
                self.last_obs[ids] = obs[ids]
            return obs, reward, terminated, truncated

        # Adroit, AntMaze: gymnasium's own step, one env at a time (on the threads: the physics overlaps).
        def run(lo: int, hi: int):
            for i in ids[lo:hi]:
                obs[i], reward[i], terminated[i], truncated[i], _ = self.envs[i].step(actions[i])

        self._on_threads(run, len(ids))
        self.last_obs[alive] = obs[alive]
        return obs, reward, terminated, truncated

    def _on_threads(self, run, count: int):
        """``run(lo, hi)`` over contiguous slices of range(count), one per thread, this thread taking the first.

        Each env is stepped by one thread, alone and in order, so the results do not depend on the threads."""
        threads = min(self.num_threads, count // _ENVS_PER_THREAD)
        if self._pool is None or threads < 2:
            run(0, count)
            return
        bounds = np.linspace(0, count, threads + 1).round().astype(int)
        futures = [self._pool.submit(run, lo, hi) for lo, hi in itertools.pairwise(bounds[1:])]
        run(bounds[0], bounds[1])
        for f in futures:
            f.result()

    def _batched_step(self, ids: np.ndarray, actions: np.ndarray):
        """gymnasium's ``TimeLimit(Hopper/Walker2d/Ant).step`` for envs ``ids`` with actions [len(ids), act_dim]."""
        rule = self.rule
        datas = [self.datas[i] for i in ids]
        x_before = self._forward_position(datas)
        self._physics(ids, actions)
        x_after = self._forward_position(datas)
        qpos = np.stack([d.qpos for d in datas])
        qvel = np.stack([d.qvel for d in datas])
        cfrc_ext = np.stack([d.cfrc_ext for d in datas]) if rule.family == "ant" else None
        obs, reward, terminated = _locomotion_outputs(rule, qpos, qvel, x_before, x_after, actions, cfrc_ext)
        self.elapsed[ids] += 1
        truncated = self.elapsed[ids] >= self.max_episode_steps  # TimeLimit.step
        return obs, reward, terminated, truncated

    def _forward_position(self, datas: list) -> np.ndarray:
        """What the step differentiates for the forward reward: qpos[0]; Ant: the main body's xpos x.

        Ant's xpos is the one MuJoCo left in the data (a substep behind qpos after a step), as in
        gymnasium's ``data.body(main_body).xpos[:2]``; of that xy only x enters the reward."""
        if self.rule.family == "ant":
            body = self.rule.main_body
            return np.array([d.xpos[body, 0] for d in datas])
        return np.array([d.qpos[0] for d in datas])

    def _physics(self, ids: np.ndarray, actions: np.ndarray):
        """MujocoEnv.do_simulation for envs ``ids``: ctrl = action, frame_skip mj_steps, on the threads.

        gymnasium then calls mj_rnePostConstraint, which fills cacc, cfrc_int and cfrc_ext; of these
        only Ant's contact cost reads cfrc_ext, and no mj_step reads any, so it runs for Ant only."""
        rne = self.rule.family == "ant"
        nstep = self.rule.frame_skip

        def run(lo: int, hi: int):
            for k in range(lo, hi):
                model, data = self.models[ids[k]], self.datas[ids[k]]
                data.ctrl[:] = actions[k]
                mujoco.mj_step(model, data, nstep=nstep)
                if rne:
                    mujoco.mj_rnePostConstraint(model, data)

        self._on_threads(run, len(ids))

    def snapshots(self, indices: np.ndarray) -> list[Snapshot]:
        if self.rule is not None:  # the batched step counts in self.elapsed, not in the wrappers
            for i in indices:
                self.access[i].time_limit._elapsed_steps = int(self.elapsed[i])
        return [self.access[i].get(obs=self.last_obs[i]) for i in indices]

    def close(self):
        if self._pool is not None:
            self._pool.shutdown()
        for env in self.envs:
            env.close()
            # The cached _EnvAccess refers back to the env (its TimeLimit is the outer wrapper): a
            # reference cycle, so without this a closed env, with its MjModel and MjData (~1 MiB
            # resident for Hopper), lives until Python's next full collection, which a run holding
            # a large replay makes rare; evaluations that build environments every iteration then
            # grow the heap. Dropping the cache lets reference counting free the env at once.
            env.__dict__.pop("_puredt_state_access", None)


def _worker(conn, name: str, n: int, num_threads: int = 1):
    """Worker process: owns an ``_EnvGroup`` and runs the parent's (method, args) requests."""
    # Ctrl-C in a terminal reaches the whole process group: the parent reports it in one line and closes
    # the workers, so a worker ignores it rather than print a KeyboardInterrupt traceback of its own.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    group = None
    try:
        group = _EnvGroup(name, n, num_threads)
        conn.send((True, None))
        while True:
            method, args = conn.recv()
            if method == "close":
                break
            try:
                conn.send((True, getattr(group, method)(*args)))
            except Exception:  # noqa: BLE001 -- sent to the parent, which raises it
                conn.send((False, traceback.format_exc()))
    except Exception:  # noqa: BLE001 -- a failed start, likewise
        conn.send((False, traceback.format_exc()))
    finally:
        if group is not None:
            group.close()
        conn.close()


class BatchEnv:
    """N environments of one dataset with an alive mask, in this process or split across workers.

    ``step`` steps only the alive environments. Rows of environments that were not alive hold
    obs 0, reward 0, terminated False, truncated False; an environment that terminates or
    truncates in a step returns its real last row and is not alive afterwards. ``reset`` and
    ``restore`` make environments alive. Callers may also clear ``alive`` entries themselves.

    ``num_workers > 0`` splits the environments into that many contiguous slices, each owned by a
    worker process ("spawn": safe next to torch; the main script then needs the usual
    ``if __name__ == "__main__":`` guard). Both modes run the same ``_EnvGroup`` code, so their
    results are identical. Actions are cast to float64 first, the same in both modes.

    Hopper, Walker2d and Ant take one batched step (their physics per env, then observation,
    reward and flags for the whole batch in numpy, bitwise gymnasium's); Adroit and AntMaze take
    gymnasium's ``env.step`` per env. ``num_threads > 1`` steps the envs' physics on that many
    threads of this process (in each worker, with workers): MuJoCo releases the GIL in mj_step,
    and each env is stepped by one thread, alone and in order, so results do not depend on it.
    By default it is the CPUs this process may use, shared among the workers. The threads take
    turns with torch's on the same cores: a script that steps them between policy forwards sets
    ``OMP_WAIT_POLICY=PASSIVE`` before importing torch, else a libgomp thread spins on a core
    after each torch operation while a physics thread waits for it (grpo_dt.py's header).
    """

    def __init__(self, name: str, n: int, num_workers: int = 0, num_threads: int | None = None):
        spec = get_spec(name)
        self.name, self.n, self.obs_dim, self.act_dim = name, n, spec.obs_dim, spec.act_dim
        self.alive = np.zeros(n, dtype=bool)
        self.num_workers = num_workers
        num_threads = default_physics_threads(num_workers) if num_threads is None else num_threads
        self.num_threads = num_threads
        assert num_threads >= 1, f"num_threads={num_threads} must be at least 1"
        if num_workers == 0:
            self._group = _EnvGroup(name, n, num_threads)
            return
        assert 0 < num_workers <= n, f"num_workers={num_workers} must be in 1..n={n}"
        bounds = np.linspace(0, n, num_workers + 1).round().astype(int)
        self._slices = [slice(lo, hi) for lo, hi in itertools.pairwise(bounds)]
        ctx = mp.get_context("spawn")
        self._conns, self._procs = [], []
        for s in self._slices:
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(child, name, s.stop - s.start, num_threads), daemon=True)
            proc.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(proc)
        self._receive_all()  # the workers built their environments

    def _receive_all(self) -> list:
        """One reply per worker, all read before raising so that no reply is left in a pipe."""
        replies = []
        for conn in self._conns:
            try:
                replies.append(conn.recv())
            except EOFError:
                replies.append((False, "exited; with 'spawn' the main script must run under if __name__ == '__main__'"))
        for ok, result in replies:
            if not ok:
                raise RuntimeError(f"BatchEnv worker failed:\n{result}")
        return [result for _, result in replies]

    def _call_all(self, method: str, args_per_worker: list[tuple]) -> list:
        for conn, args in zip(self._conns, args_per_worker):
            conn.send((method, args))
        return self._receive_all()  # the workers run concurrently

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Reset all environments, env i with seed ``seed + i``; returns obs [N, obs_dim]."""
        seeds = [None if seed is None else seed + i for i in range(self.n)]
        self.alive[:] = True
        if self.num_workers == 0:
            return self._group.reset(seeds)
        return np.concatenate(self._call_all("reset", [(seeds[s],) for s in self._slices]))

    def restore(self, indices, snapshots: Sequence[Snapshot]) -> np.ndarray:
        """Restore environments ``indices`` to ``snapshots``, mark them alive; returns obs [len(indices), obs_dim]."""
        indices = np.asarray(indices, dtype=np.int64).reshape(-1)
        assert len(indices) == len(snapshots), "one snapshot per index"
        self.alive[indices] = True
        if self.num_workers == 0:
            return self._group.restore(indices, snapshots)
        obs = np.zeros((len(indices), self.obs_dim))
        rows = [np.flatnonzero((indices >= s.start) & (indices < s.stop)) for s in self._slices]
        args = [(indices[r] - s.start, [snapshots[k] for k in r]) for r, s in zip(rows, self._slices)]
        for r, worker_obs in zip(rows, self._call_all("restore", args)):
            obs[r] = worker_obs
        return obs

    def step(self, actions: np.ndarray):
        """Step the alive environments; returns obs [N, obs_dim], reward [N], terminated [N], truncated [N]."""
        actions = np.asarray(actions, dtype=np.float64).reshape(self.n, self.act_dim)
        alive = self.alive.copy()
        if self.num_workers == 0:
            obs, reward, terminated, truncated = self._group.step(actions, alive)
        else:
            parts = self._call_all("step", [(actions[s], alive[s]) for s in self._slices])
            obs, reward, terminated, truncated = (np.concatenate(p) for p in zip(*parts))
        self.alive &= ~(terminated | truncated)
        return obs, reward, terminated, truncated

    def snapshots(self, indices=None) -> list[Snapshot]:
        """Snapshots of the current states of ``indices`` (default: all), in that order."""
        indices = np.arange(self.n) if indices is None else np.asarray(indices, dtype=np.int64).reshape(-1)
        if self.num_workers == 0:
            return self._group.snapshots(indices)
        rows = [np.flatnonzero((indices >= s.start) & (indices < s.stop)) for s in self._slices]
        parts = self._call_all("snapshots", [(indices[r] - s.start,) for r, s in zip(rows, self._slices)])
        out = [None] * len(indices)
        for r, snaps in zip(rows, parts):
            for k, snap in zip(r, snaps):
                out[k] = snap
        return out

    def close(self):
        """Close the environments and stop the workers."""
        if self.num_workers == 0:
            self._group.close()
            return
        for conn in self._conns:
            try:
                conn.send(("close", ()))
            except (BrokenPipeError, OSError):
                pass
        for proc in self._procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.terminate()
        for conn in self._conns:
            conn.close()
        self._conns, self._procs = [], []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
