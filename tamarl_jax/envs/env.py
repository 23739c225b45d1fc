"""The MJX multi-arm maintenance environment, Brax / MuJoCo Playground style (pure functions).

    env = make_env("simple")                  # or make_env(cfg), make_env("complex", coordinator="topology")
    state = jax.jit(env.reset)(key)           # one environment; jax.vmap over many, inside jit
    state = jax.jit(env.step)(state, action)  # action = Action(commands [N, C], assign [N])

One control step (``scene.control_dt``, 50 ms by default):

1. ``coordinator == "learned"``: apply ``action.assign`` (:func:`~.coordinator.apply_learned_assignment`)
   to the task state the agents observed.
2. Commands (:func:`~.scene.applied_commands`, padding ignored): ``command_mode="rate"`` (default)
   ``previous + clip(action.commands, -1, 1) * max_bend_rate * control_dt``, clipped to the bend
   limit; ``"absolute"`` ``clip(action.commands, -1, 1) * bend limit``, rate-limited to that change per
   step from the previous applied commands. Faulty arms (actuator fault hook, drawn per episode) are
   scaled by ``fault_gain`` (in ``"rate"`` mode their per-step change); then the safety layer
   (:func:`~.safety.safety_filter`, skipped when its mode is ``off``) with the current topology.
3. ``ctrl`` from the section commands; ``scene.substeps`` physics steps (:func:`~.physics.step`:
   ``mjx.step`` with the contact problem solved as ``scene.solver_loop`` says, exactly by default,
   and the M routines of ``scene.mass_ops``) in a ``lax.fori_loop``, which also counts the substeps
   whose exact solve did not settle (``metrics["unsettled"]``).
4. Positions: after ``mjx.step`` the kinematics (``xpos``, ``site_xpos``) and contacts belong to the
   qpos *before* the last integration, i.e. they lag ``qpos`` by one physics step (10 ms of a 50 ms
   control step). We use them as they are (consistent with each other and with ``data.contact``) and
   do not pay for another kinematics pass; ``refresh_kinematics=True`` runs ``mjx.kinematics`` after
   the substeps instead (contacts then still lag).
5. One topology pass (:func:`~tamarl_jax.topology.topology_features`) on the centerlines; collisions
   (:mod:`.rewards`); braid letters of the tips' (x, y) motion since the previous control step,
   appended to the episode's braid word and reduced.
6. Task progress (:func:`~.coordinator.advance`): a process advances by one step while its arm's
   tip is within ``tip_tolerance`` of the task's target; then the built-in coordinator (``greedy`` or
   ``topology``) assigns free arms, so the observation already shows the new assignment.
7. Rewards and metrics (:mod:`.rewards`), observations (:mod:`.observations`).
8. Auto-reset (see below).

**Reset cache.** :class:`MultiArmEnv` builds ``num_initial_states`` initial states once, on the host:
random section commands ``U(-init_bend, init_bend) * limit``, settled for ``init_settle_steps``
physics steps by MuJoCo's C engine, ``mj_forward``, ``mjx.put_data``, stacked; their topology is
computed once. ``reset(key)`` draws one of them (a gather), draws the episode's target jitter, obstacle
offsets (mocap poses in ``data``) and actuator faults, and runs the built-in coordinator. No ``mjx``
reset ever runs inside ``step``.

**Auto-reset semantics (Brax convention).** When a step ends an episode (``done``: every task
complete, a termination; or ``truncated``: ``max_steps`` reached without that, a time limit) the
returned state holds the *reset* episode's ``data``, ``obs``, ``global_state`` and ``info`` (cached
initial physics, zero task state, step counter 0, empty braid word), chosen by a ``jnp.where``
tree-select; but ``reward``, ``team_reward``, ``done``, ``truncated`` and ``metrics`` are those of the
finished step and episode, and ``info["final_obs"]`` / ``info["final_global_state"]`` hold the
observation the episode ended in (bootstrap from it on truncation), and ``info["executed_action"]``
the step's executed action (the agents' commands where the safety layer replaced nothing, else
:func:`~.scene.executed_action` of what it applied). The next ``step`` restarts the
episode accumulators of ``metrics`` from zero.

Metrics (definitions in :mod:`.rewards`), the ``info`` dict and the observation layout: see
``docs/environment.md``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from jax import lax
from mujoco import mjx

from tamarl_jax.batching import as_batched
from tamarl_jax.envs import contact_solver, observations, physics
from tamarl_jax.envs import coordinator as co
from tamarl_jax.envs.config import EnvConfig, make_env_config
from tamarl_jax.envs.observations import NonFiniteError, check_finite, report_nonfinite
from tamarl_jax.envs.rewards import (
    AGENT_TERMS,
    EPISODE_METRICS,
    METRICS,
    SHARED_TERMS,
    STEP_METRICS,
    approach_shaping,
    collisions,
    compute_rewards,
    entanglement,
    max_pair_linking,
    update_metrics,
)
from tamarl_jax.envs.safety import safety_filter
from tamarl_jax.envs.scene import (
    applied_commands,
    build_model,
    centerline_mask,
    centerlines,
    executed_action,
    section_commands_to_ctrl,
    tip_positions,
)
from tamarl_jax.topology import append_reduced, braid_letters, empty_word, topology_features

MAX_STEP_LETTERS = 8  # braid letters inserted per control step (a step swaps 0-1 tip pairs almost always)


@struct.dataclass
class Action:
    commands: jax.Array  # [N, C] float in [-1, 1]: section bends / bend limit (padded entries ignored)
    assign: jax.Array  # [N] int32 in [-1, T-1]: learned coordinator choice (-1 none; else ignored)


@struct.dataclass
class EnvState:
    data: mjx.Data
    obs: jax.Array  # [N, O] float32, layout in .observations, mask MultiArmEnv.obs_mask
    global_state: jax.Array  # [N, G + O] float32
    reward: jax.Array  # [N] float32
    team_reward: jax.Array  # () float32
    done: jax.Array  # () bool: every task complete (termination)
    truncated: jax.Array  # () bool: time limit without completion
    metrics: dict
    info: dict


def make_env(scenario: str | EnvConfig = "simple", **overrides) -> MultiArmEnv:
    """Build the environment of a named scenario or an :class:`EnvConfig`, with config ``overrides``."""
    return MultiArmEnv(make_env_config(scenario, **overrides))


class _Static:
    """Constant arrays closed over by reset / step (device arrays, embedded as jit constants)."""


class MultiArmEnv:
    """One unbatched environment; ``reset`` / ``step`` are pure and jit / vmap-able."""

    def __init__(self, cfg: EnvConfig):
        self.cfg = cfg
        self.mj_model, self.index = build_model(cfg.scene)
        self.mjx_model = mjx.put_model(self.mj_model)
        self.task_arrays = cfg.tasks.to_arrays()
        idx, sc = self.index, cfg.scene
        n, t, s, c = idx.num_arms, cfg.num_tasks, idx.max_links, idx.max_commands
        self.type_names = tuple(dict.fromkeys(a.name for a in sc.arm_types))
        st = _Static()
        st.num_agents, st.num_tasks, st.braid_capacity = n, t, cfg.braid_capacity
        st.base_pos = idx.base_pos
        st.mount_rot = idx.base_rot if cfg.obs_frame == "mount" else None  # see observations.build
        st.joint_adr, st.joint_valid = np.maximum(idx.qpos_adr, 0), idx.qpos_adr >= 0
        lim = idx.command_limit
        st.limit = lim
        st.inv_limit = np.where(lim > 0, 1.0 / np.where(lim > 0, lim, 1.0), 0.0).astype(np.float32)
        st.rate = (idx.max_bend_rate * sc.control_dt).astype(np.float32)[:, None]
        bend = np.where(
            idx.command_actuators >= 0, idx.actuator_qpos_adr[np.maximum(idx.command_actuators, 0)], -1
        )
        st.bend_adr, st.bend_valid = np.maximum(bend, 0), bend >= 0
        st.link_radius = np.array([a.link_radius for a in sc.arm_types], np.float32)
        st.others = observations.ring_offsets(n)
        st.agent_onehot = np.eye(n, dtype=np.float32)
        st.type_onehot = np.eye(len(self.type_names), dtype=np.float32)[
            [self.type_names.index(a.name) for a in sc.arm_types]
        ]
        st.triu = np.triu_indices(n, 1)
        st.num_processes = np.array([len(d) for d in cfg.tasks.durations], np.float32)
        st.task_targets = np.array(cfg.task_targets, np.int32)
        tgt = idx.target_pos[st.task_targets]
        reach = np.array([a.reach for a in sc.arm_types])
        st.reachable = (
            np.linalg.norm(tgt[None] - idx.base_pos[:, None], axis=-1) <= cfg.reach_margin * reach[:, None]
        )
        st.target_azimuth = np.arctan2(tgt[:, 1], tgt[:, 0]).astype(np.float32)
        st.prev, st.next = co.ring_neighbours([m.azimuth for m in sc.mounts])
        st.arm_order = np.array(cfg.arm_priority if cfg.arm_priority is not None else range(n), np.int32)
        geom_arm = np.full(self.mj_model.ngeom, -1, np.int32)
        for i in range(n):
            geom_arm[idx.geom_ids[i, idx.segment_mask[i]]] = i
        st.geom_arm = geom_arm
        st.obstacle_body, st.obstacle_geom = idx.obstacle_body_ids, idx.obstacle_geom_ids
        st.obstacle_mocap = idx.obstacle_mocap_ids
        if cfg.obstacle_jitter > 0 and (st.obstacle_mocap < 0).any():
            raise AssertionError("obstacle_jitter needs movable (mocap) obstacles: scene.obstacle_shift > 0")
        self._reachable = st.reachable.copy()
        self._st = st
        self.obs_layout = observations.obs_layout(n, s, c, t, len(self.type_names))
        self.global_layout = observations.global_layout(n, c, t)
        self.obs_mask = observations.obs_mask(self.obs_layout, idx.n_links, 2 * idx.n_sections, s, c)
        st.noise_mask = self.obs_layout.mask(observations.NOISY_BLOCKS)[None, :] & self.obs_mask
        for k, v in vars(st).items():  # device constants (numpy arrays cannot be indexed by tracers)
            if isinstance(v, np.ndarray):
                setattr(st, k, jnp.asarray(v))
        self._build_cache()

    # ------------------------------------------------------------------ sizes
    @property
    def num_agents(self) -> int:
        return self.index.num_arms

    @property
    def num_tasks(self) -> int:
        return self.cfg.num_tasks

    @property
    def agent_types(self) -> tuple[str, ...]:
        return self.index.arm_type_names

    @property
    def obs_size(self) -> dict[str, int]:
        """Meaningful observation entries per arm type (the rest of ``obs_size_padded`` is padding)."""
        return {a: int(self.obs_mask[self.agent_types.index(a)].sum()) for a in self.type_names}

    @property
    def obs_size_padded(self) -> int:
        return self.obs_layout.size

    @property
    def global_state_size(self) -> dict[str, int]:
        return {a: self.global_layout.size + k for a, k in self.obs_size.items()}

    @property
    def global_state_size_padded(self) -> int:
        return self.global_layout.size + self.obs_layout.size

    @property
    def action_size(self) -> dict[str, int]:
        """Section commands per arm type (``action_size_padded`` with padding)."""
        return {a.name: 2 * a.n_sections for a in self.cfg.scene.arm_types}

    @property
    def action_size_padded(self) -> int:
        return self.index.max_commands

    @property
    def action_mask(self) -> np.ndarray:
        return self.index.command_mask

    @property
    def reachable(self) -> np.ndarray:
        """[N, T] bool: arm i may take task t (base-to-target distance within reach_margin * reach)."""
        return self._reachable

    # ------------------------------------------------------------------ reset cache
    def _build_cache(self):
        cfg, m, idx = self.cfg, self.mj_model, self.index
        rng = np.random.default_rng(cfg.seed)
        d = mujoco.MjData(m)
        datas, cmds = [], []
        for _ in range(cfg.num_initial_states):
            mujoco.mj_resetData(m, d)
            u = rng.uniform(-cfg.init_bend, cfg.init_bend, idx.command_limit.shape) * idx.command_limit
            u = u.astype(np.float32)
            d.ctrl[:] = u[idx.actuator_arm, idx.actuator_command] * idx.actuator_scale
            for _ in range(cfg.init_settle_steps):
                mujoco.mj_step(m, d)
            d.time = 0.0
            mujoco.mj_forward(m, d)
            datas.append(mjx.put_data(m, d))
            cmds.append(u)
        # Fetched in one transfer, stacked on the host and put on the device once: jnp.stack per leaf
        # would compile one XLA program per leaf shape (about 40, 3.6 s of a 12 s make_env on a 2-core
        # CPU), and np.stack on device arrays would fetch them one by one.
        host = jax.device_get(datas)
        self.cache_data = jax.device_put(jax.tree.map(lambda *x: np.stack(x), *host))
        self.cache_commands = jnp.asarray(np.stack(cmds))
        mask = centerline_mask(idx)
        topo = jax.jit(
            jax.vmap(lambda dd: topology_features(centerlines(dd, idx), mask, impl=cfg.topology_impl))
        )
        self.cache_topology = topo(self.cache_data)

    # ------------------------------------------------------------------ helpers
    def _targets(self, info):
        return info["target_pos"][self._st.task_targets]

    def _distances(self, tips, targets):
        return jnp.linalg.norm(tips[:, None, :] - targets[None, :, :], axis=-1)

    def _allowed(self, ts):
        """[N, T] bool: the (arm, task) pairs an assignment may make now (reach, minus release bars)."""
        if self.cfg.stall_release_steps == 0:
            return self._st.reachable
        return co.allowed_pairs(ts, self._st.reachable)

    def _coordinate(self, ts, tips, targets):
        st, kind = self._st, self.cfg.coordinator
        dist = self._distances(tips, targets)
        allowed = self._allowed(ts)
        if kind == "greedy":
            return co.greedy_assign(ts, self.task_arrays, dist, allowed)
        if kind == "topology":
            tip_az = jnp.arctan2(tips[:, 1], tips[:, 0])
            target_az = jnp.arctan2(targets[:, 1], targets[:, 0])
            return co.topology_assign(
                ts, self.task_arrays, dist, allowed, tip_az, target_az, st.prev, st.next
            )
        return ts  # learned: assignments come with the actions

    def _observe(self, data, info, key):
        """(obs with observation noise, global state without) of ``data`` and ``info``."""
        cfg, st, tk, spu = self.cfg, self._st, self.task_arrays, self.cfg.steps_per_time_unit
        ts, topo, word = info["task"], info["topology"], info["word"]
        tips = tip_positions(data, self.index)
        targets = self._targets(info)
        dist = self._distances(tips, targets)
        a_t = jnp.maximum(ts.arm_task, 0)
        own = jnp.take_along_axis(dist, a_t[:, None], axis=1)[:, 0]
        rem = co.remaining_steps(ts, tk, spu)
        dur = jnp.take_along_axis(
            tk.durations, jnp.minimum(ts.process, tk.durations.shape[1] - 1)[:, None], 1
        )
        q = dict(
            tips=tips,
            qpos=data.qpos,
            qvel=data.qvel,
            commands=info["prev_commands"],
            ts=ts,
            done=co.task_done(ts, tk),
            ready=co.ready_processes(ts, tk),
            progress_frac=ts.progress / jnp.maximum(dur[:, 0] * spu, 1),
            remaining=rem / spu,
            task_remaining=co.remaining_work(ts, tk, spu) / spu,
            targets=targets,
            dist=dist,
            at_target=(ts.arm_task >= 0) & (own < cfg.tip_tolerance),
            allowed=self._allowed(ts),
            linking=topo.linking,
            writhe=topo.writhe,
            gaps=topo.clearance - st.link_radius[:, None] - st.link_radius[None, :],
            braid_length=word.length,
            braid_overflow=word.overflow,
            time=info["step"] / cfg.max_steps,
        )
        obs, gs = observations.build(st, q)
        if cfg.obs_noise > 0:
            obs = obs + cfg.obs_noise * jax.random.normal(key, obs.shape) * st.noise_mask
        return obs, gs

    # ------------------------------------------------------------------ reset
    def reset(self, key: jax.Array) -> EnvState:
        """A fresh episode from a cached initial state drawn with ``key``."""
        return self._fresh(key)

    def _fresh(self, key):
        cfg, st = self.cfg, self._st
        k_pick, k_jit, k_fault, k_obs, k_next = jax.random.split(key, 5)
        i = jax.random.randint(k_pick, (), 0, cfg.num_initial_states)
        data = jax.tree.map(lambda x: x[i], self.cache_data)
        topo = jax.tree.map(lambda x: x[i], self.cache_topology)
        target_pos = jnp.asarray(self.index.target_pos)
        if cfg.target_jitter > 0:
            target_pos = target_pos + cfg.target_jitter * jax.random.normal(k_jit, target_pos.shape)
        obstacle_pos = jnp.asarray(self.index.obstacle_pos)
        if cfg.obstacle_jitter > 0 and obstacle_pos.shape[0]:  # own stream: other draws stay as they were
            data, obstacle_pos = self._jitter_obstacles(jax.random.fold_in(k_jit, 1), data, obstacle_pos)
        fault = jnp.zeros((st.num_agents,), bool)
        if cfg.fault_prob > 0:
            fault = jax.random.bernoulli(k_fault, cfg.fault_prob, (st.num_agents,))
        info = dict(
            rng=k_next,
            step=jnp.zeros((), jnp.int32),
            task=co.init_task_state(st.num_tasks, st.num_agents),
            task_start=jnp.full((st.num_tasks,), -1, jnp.int32),
            task_end=jnp.full((st.num_tasks,), -1, jnp.int32),
            topology=topo,
            word=empty_word(cfg.braid_capacity),
            letters=jnp.zeros((st.num_agents * (st.num_agents - 1) // 2,), jnp.int32),
            non_generic=jnp.zeros((), bool),
            prev_commands=self.cache_commands[i],
            executed_action=jnp.zeros(self.cache_commands[i].shape, jnp.float32),
            assign_shaping=jnp.zeros((st.num_agents,), jnp.float32),
            target_pos=target_pos,
            obstacle_pos=obstacle_pos,
            fault=fault,
            cache_index=i,
            collision=jnp.zeros((st.num_agents,), bool),
            collision_kind=jnp.zeros((st.num_agents, 3), bool),
            progressing=jnp.zeros((st.num_agents,), bool),
            idle=jnp.zeros((st.num_agents,), bool),
            would_intervene=jnp.zeros((st.num_agents,), bool),
            suppressed=jnp.zeros((st.num_agents,), bool),
            waiting=jnp.zeros((st.num_agents,), bool),
            decision_point=jnp.zeros((), bool),
            released=jnp.zeros((st.num_agents,), bool),
            reward_terms={k: jnp.zeros((st.num_agents,), jnp.float32) for k in AGENT_TERMS}
            | {k: jnp.zeros((), jnp.float32) for k in SHARED_TERMS},
        )
        tips = tip_positions(data, self.index)
        info["task"] = self._coordinate(info["task"], tips, self._targets(info))
        ts = info["task"]
        info["decision_point"] = co.decision_point(ts, self.task_arrays, self._allowed(ts))
        obs, gs = self._observe(data, info, k_obs)
        info["final_obs"], info["final_global_state"] = obs, gs
        zero = jnp.zeros((), jnp.float32)
        return EnvState(
            data=data,
            obs=obs,
            global_state=gs,
            reward=jnp.zeros((st.num_agents,), jnp.float32),
            team_reward=zero,
            done=jnp.zeros((), bool),
            truncated=jnp.zeros((), bool),
            metrics={k: zero for k in METRICS},
            info=info,
        )

    def _jitter_obstacles(self, key, data, obstacle_pos):
        """Move every obstacle of the cached ``data`` by a Gaussian offset (length <= obstacle_shift).

        The physics reads the mocap pose; ``xpos``, ``xipos`` and ``geom_xpos`` are moved too (a rigid
        translation) so that the reset state shows the obstacles where the first ``mjx.step`` puts them.
        The cached contacts stay those of the nominal scene until then (the env reads contacts only after
        a step).
        """
        st, cap = self._st, self.cfg.scene.obstacle_shift
        off = self.cfg.obstacle_jitter * jax.random.normal(key, obstacle_pos.shape)
        norm = jnp.linalg.norm(off, axis=-1, keepdims=True)
        off = off * jnp.minimum(1.0, cap / jnp.maximum(norm, 1e-12))
        data = data.replace(
            mocap_pos=data.mocap_pos.at[st.obstacle_mocap].add(off),
            xpos=data.xpos.at[st.obstacle_body].add(off),
            xipos=data.xipos.at[st.obstacle_body].add(off),
            geom_xpos=data.geom_xpos.at[st.obstacle_geom].add(off),
        )
        return data, obstacle_pos + off

    # ------------------------------------------------------------------ step
    def step(self, state: EnvState, action: Action) -> EnvState:
        """One control step with auto-reset (module doc)."""
        cfg, st, idx, tk = self.cfg, self._st, self.index, self.task_arrays
        info = dict(state.info)
        restart = state.done | state.truncated  # this state is a fresh episode: restart the accumulators
        acc = {k: jnp.where(restart, 0.0, v) for k, v in state.metrics.items()}
        rng, k_reset, k_obs = jax.random.split(info["rng"], 3)
        ts = info["task"]
        prev_tips = tip_positions(state.data, idx)  # where the agents saw the tips
        if cfg.coordinator == "learned":  # conflicts: EnvConfig.learned_conflicts
            if cfg.learned_conflicts == "nearest":
                seen = self._distances(prev_tips, self._targets(info))
                ts = co.apply_learned_assignment(ts, tk, action.assign, self._allowed(ts), None, seen)
            else:  # "index", or "continuity" (the previous process's arm first, then index)
                ts = co.apply_learned_assignment(
                    ts, tk, action.assign, self._allowed(ts), st.arm_order,
                    continuity=cfg.learned_conflicts == "continuity",
                )  # fmt: skip

        # ---- commands: clip, rate limit, faults, safety
        prev = info["prev_commands"]
        gain = jnp.where(info["fault"][:, None], cfg.fault_gain, 1.0) if cfg.fault_prob > 0 else None
        cmd = applied_commands(cfg.command_mode, action.commands, prev, st.limit, st.rate, gain)
        busy = ts.arm_task >= 0
        arm_prio = jnp.where(busy, tk.priority[jnp.maximum(ts.arm_task, 0)] + 1, 0)
        if cfg.safety.mode != "off":
            out = safety_filter(cfg.safety, idx, state.data, cmd, prev, arm_prio,
                                st.link_radius, info["word"], info["topology"],
                                cfg.topology_impl)  # fmt: skip
            cmd, would, suppressed, waiting = out.commands, out.would_intervene, out.suppressed, out.waiting
        else:
            would = suppressed = waiting = jnp.zeros((st.num_agents,), bool)
        executed = jnp.clip(action.commands, -1.0, 1.0)
        if cfg.safety.mode == "active":  # only the active layer replaces commands
            undo = executed_action(cfg.command_mode, cmd, prev, st.limit, st.rate, gain)
            executed = jnp.where((suppressed | waiting)[:, None], undo, executed)

        # ---- physics
        data = state.data.replace(ctrl=section_commands_to_ctrl(cmd, idx))
        loop, mx = cfg.scene.solver_loop, self.mjx_model

        def substep(_, carry):
            d, n = physics.scene_step(mx, carry[0], cfg.scene), carry[1]
            return d, (n + contact_solver.unsettled(mx, d)) if loop == "exact" else n

        carry = as_batched((data, jnp.zeros((), jnp.int32)))  # the body batched once (tamarl_jax.batching)
        data, unsettled = lax.fori_loop(0, cfg.scene.substeps, substep, carry)
        if cfg.refresh_kinematics:
            data = mjx.kinematics(self.mjx_model, data)

        # ---- topology, collisions, braid
        topo = topology_features(centerlines(data, idx), centerline_mask(idx), impl=cfg.topology_impl)
        contact = data._impl.contact
        if contact.dist.shape[0]:
            g1, g2 = contact.geom1, contact.geom2
            arm1 = jnp.where(g1 >= 0, st.geom_arm[jnp.maximum(g1, 0)], -1)
            arm2 = jnp.where(g2 >= 0, st.geom_arm[jnp.maximum(g2, 0)], -1)
            collided, arm_arm, self_hit, static = collisions(
                cfg, topo.clearance, st.link_radius, contact.dist, jnp.maximum(arm1, arm2)
            )
        else:
            collided, arm_arm, self_hit, static = collisions(cfg, topo.clearance, st.link_radius)
        tips = tip_positions(data, idx)
        letters, non_generic = braid_letters(prev_tips[:, :2], tips[:, :2], cfg.braid_axis_angle)
        # Insert this step's few letters into the reduced word (O(C) each; reduce_word would rescan
        # the whole word twice per step). More than MAX_STEP_LETTERS swaps in one step sets overflow.
        word = append_reduced(info["word"], letters, max_letters=MAX_STEP_LETTERS)
        growth = word.length - info["word"].length

        # ---- task progress, then the built-in coordinator
        targets = self._targets(info)
        a_t = jnp.maximum(ts.arm_task, 0)
        d_prev = jnp.linalg.norm(prev_tips - targets[a_t], axis=-1)
        d_now = jnp.linalg.norm(tips - targets[a_t], axis=-1)
        pending = ~jnp.all(co.task_done(ts, tk))
        ts_new, adv = co.advance(ts, tk, busy & (d_now < cfg.tip_tolerance), cfg.steps_per_time_unit)
        released = jnp.zeros_like(busy)
        if cfg.stall_release_steps > 0:
            ts_new, released = co.release_stalled(ts_new, cfg.stall_release_steps)
        progress_delta, precision_delta, earned = approach_shaping(
            cfg, busy, d_prev, d_now, info["assign_shaping"]
        )
        step_no = info["step"] + 1
        all_done = jnp.all(co.task_done(ts_new, tk))
        ts_new = self._coordinate(ts_new, tips, targets)

        # ---- rewards and metrics
        idle = pending & ~adv.progressing
        charged = cfg.safety.mode == "active" or cfg.penalize_monitor_interventions
        intervened = would if charged else jnp.zeros_like(would)
        max_linking = max_pair_linking(topo.linking)
        entangled = entanglement(cfg, max_linking, topo.writhe, word.length)
        reward, team, terms = compute_rewards(
            cfg,
            progress_delta=progress_delta,
            precision_delta=precision_delta,
            release_payback=jnp.where(released, earned, 0.0),
            process_completed=adv.process_completed,
            task_completed=adv.task_completed,
            success_now=all_done & pending,
            linking=topo.linking,
            writhe=topo.writhe,
            braid_growth=growth,
            collided=collided,
            idle=idle,
            intervened=intervened,
        )
        done = all_done
        truncated = (step_no >= cfg.max_steps) & ~done
        info.update(
            rng=rng,
            step=step_no,
            task=ts_new,
            task_start=jnp.where(
                (info["task_start"] < 0) & adv.task_progressing, info["step"], info["task_start"]
            ),
            task_end=jnp.where((info["task_end"] < 0) & co.task_done(ts_new, tk), step_no, info["task_end"]),
            topology=topo,
            word=word,
            letters=letters,
            non_generic=non_generic,
            prev_commands=cmd,
            executed_action=executed,
            # kept while the same assignment goes on (not completed, released or replaced)
            assign_shaping=jnp.where(
                (ts_new.arm_task == ts.arm_task) & ~adv.process_completed & ~released, earned, 0.0
            ).astype(jnp.float32),
            collision=collided,
            collision_kind=jnp.stack([jnp.any(arm_arm, axis=1), self_hit, static], axis=1),
            progressing=adv.progressing,
            idle=idle,
            would_intervene=would,
            suppressed=suppressed,
            waiting=waiting,
            decision_point=co.decision_point(ts_new, tk, self._allowed(ts_new)),
            released=released,
            reward_terms=terms,
        )
        obs, gs = self._observe(data, info, k_obs)
        nonfinite = sum(jnp.sum(~jnp.isfinite(x)) for x in (obs, gs, reward))
        metrics = update_metrics(
            acc,
            entangled=entangled,
            collided=collided,
            would=would,
            idle=idle,
            busy=busy,
            pending=pending,
            non_generic=non_generic,
            adv=adv,
            done=done,
            step_no=step_no,
            team=team,
            braid_length=word.length,
            nonfinite=nonfinite,
            max_linking=max_linking,
            waiting=waiting,
            unsettled=unsettled,
        )
        if cfg.debug:
            jax.debug.callback(report_nonfinite, nonfinite, step_no)
        info["final_obs"], info["final_global_state"] = obs, gs
        stepped = EnvState(data, obs, gs, reward, team, done, truncated, metrics, info)

        # ---- auto-reset: tree-select a fresh episode where this one ended
        fresh = self._fresh(k_reset)
        finished = done | truncated
        sel = lambda a, b: jnp.where(finished, a, b)
        new_info = jax.tree.map(sel, {**fresh.info, "reward_terms": terms}, info)
        new_info["final_obs"], new_info["final_global_state"] = obs, gs
        new_info["executed_action"] = executed  # the finished step's, like final_obs
        return stepped.replace(
            data=jax.tree.map(sel, fresh.data, data),
            obs=sel(fresh.obs, obs),
            global_state=sel(fresh.global_state, gs),
            info=new_info,
        )

    # ------------------------------------------------------------------ actions, checks
    def sample_action(self, key: jax.Array) -> Action:
        """Uniform commands in [-1, 1] (0 on padding) and uniform assign choices in [-1, T-1]."""
        k1, k2 = jax.random.split(key)
        cmd = jax.random.uniform(k1, (self.num_agents, self.action_size_padded), jnp.float32, -1.0, 1.0)
        assign = jax.random.randint(k2, (self.num_agents,), -1, self.num_tasks, jnp.int32)
        return Action(commands=jnp.where(self.action_mask, cmd, 0.0), assign=assign)

    def zero_action(self) -> Action:
        return Action(
            commands=jnp.zeros((self.num_agents, self.action_size_padded), jnp.float32),
            assign=jnp.full((self.num_agents,), -1, jnp.int32),
        )

    def check_finite(self, state: EnvState) -> None:
        """See :func:`~.observations.check_finite`."""
        check_finite(state)


__all__ = [
    "EPISODE_METRICS",
    "METRICS",
    "STEP_METRICS",
    "Action",
    "EnvState",
    "MultiArmEnv",
    "NonFiniteError",
    "check_finite",
    "make_env",
]
