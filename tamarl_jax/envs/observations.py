"""Observation and global-state layouts of :class:`~tamarl_jax.envs.env.MultiArmEnv` and their builders.

Every agent's observation has the same layout (blocks below, in order), so one array ``obs [N, O]``
holds all agents; entries that do not exist for an agent's arm type (links and section commands of
shorter arms) are zero and marked False in ``MultiArmEnv.obs_mask [N, O]``. N arms, S = most links,
C = 2 x most sections, T tasks, ``P = N (N - 1) / 2`` arm pairs. Units: metres, radians, rad/s.

Observation of agent i (:data:`OBS_BLOCKS`):

==================  =========  ============================================================
tip                 3          tip position (world; EnvConfig.obs_frame="mount": from the base, mount frame)
base                3          base position (world)
qpos                2S         joint angles, (x, y) per link from the base, zero padding
qvel                2S         joint velocities, same layout
commands            C          previous applied section commands / bend limit, in [-1, 1]
assigned            1          1 if the arm works on a process
target_rel          3          assigned target - tip (0 if free; in the mount frame with obs_frame="mount")
target_dist         1          |target_rel|
at_target           1          1 if within tip_tolerance of the assigned target
progress            1          fraction of the current process done
remaining           1          time units left in the current process
task_remaining      1          time units left in the whole task
available           T          1 where task t is ready, the arm free and the target within reach
available_dist      T          tip distance to every task's target
linking             N-1        Lk with arm (i + k) mod N, k = 1..N-1
writhe              1          own writhe
clearance           N-1        surface clearance to arm (i + k) mod N (clipped at 1 m)
self_clearance      1          own surface self-clearance (non-adjacent links, clipped at 1 m)
time                1          step / max_steps
agent_id            N          one-hot
arm_type            A          one-hot over the scenario's arm types
==================  =========  ============================================================

Global state (:data:`GLOBAL_BLOCKS`, the same for every agent), then the agent's own observation
(without observation noise: the critic sees the true state): ``global_state [N, G + O]``.

==================  =========  ============================================================
tips                3N         every tip
bends               N C        every section's measured bend (sum of its joint angles) / limit
targets             3T         every task's target (after per-episode jitter)
task_done           T          1 if done
task_ready          T          1 if its current process is ready (unassigned, predecessors done)
task_assigned       T          1 if an arm works on it
task_process        T          processes done / processes
task_progress       T          fraction of the current process done
assignment          N (T+1)    one-hot of every arm's task (last column: free)
linking             P          upper triangle (i < j, row-major) of the linking matrix
clearance           P          upper triangle of the surface clearances (clipped at 1 m)
writhe              N          every writhe
braid               2          reduced braid length / capacity, overflow flag
time                1          step / max_steps
==================  =========  ============================================================
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

OBS_BLOCKS = ("tip", "base", "qpos", "qvel", "commands", "assigned", "target_rel", "target_dist", "at_target",
              "progress", "remaining", "task_remaining", "available", "available_dist", "linking", "writhe",
              "clearance", "self_clearance", "time", "agent_id", "arm_type")  # fmt: skip
GLOBAL_BLOCKS = ("tips", "bends", "targets", "task_done", "task_ready", "task_assigned", "task_process",
                 "task_progress", "assignment", "linking", "clearance", "writhe", "braid",
                 "time")  # fmt: skip
# Sensor-like entries that observation noise perturbs (not flags, one-hots, task bookkeeping or time).
NOISY_BLOCKS = ("tip", "qpos", "qvel", "target_rel", "target_dist", "available_dist", "linking", "writhe",
                "clearance", "self_clearance")  # fmt: skip
CLEARANCE_CLIP = 1.0


@dataclass(frozen=True)
class Layout:
    """Named consecutive blocks of a flat vector."""

    blocks: tuple[tuple[str, int], ...]

    @property
    def size(self) -> int:
        return sum(n for _, n in self.blocks)

    def slices(self) -> dict[str, slice]:
        out, start = {}, 0
        for name, n in self.blocks:
            out[name] = slice(start, start + n)
            start += n
        return out

    def mask(self, names) -> np.ndarray:
        m = np.zeros(self.size, bool)
        for name, sl in self.slices().items():
            if name in names:
                m[sl] = True
        return m


def obs_layout(n: int, s: int, c: int, t: int, a: int) -> Layout:
    sizes = dict(tip=3, base=3, qpos=2 * s, qvel=2 * s, commands=c, target_rel=3, available=t,
                 available_dist=t, linking=n - 1, clearance=n - 1, agent_id=n, arm_type=a)  # fmt: skip
    return Layout(tuple((b, sizes.get(b, 1)) for b in OBS_BLOCKS))


def global_layout(n: int, c: int, t: int) -> Layout:
    p = n * (n - 1) // 2
    sizes = dict(tips=3 * n, bends=n * c, targets=3 * t, task_done=t, task_ready=t, task_assigned=t,
                 task_process=t, task_progress=t, assignment=n * (t + 1), linking=p, clearance=p,
                 writhe=n, braid=2)  # fmt: skip
    return Layout(tuple((b, sizes.get(b, 1)) for b in GLOBAL_BLOCKS))


def obs_mask(layout: Layout, n_links: np.ndarray, n_commands: np.ndarray, s: int, c: int) -> np.ndarray:
    """[N, O] bool: entries that exist for each agent's arm (padding of shorter arms is False)."""
    n = len(n_links)
    m = np.ones((n, layout.size), bool)
    sl = layout.slices()
    for i in range(n):
        for b in ("qpos", "qvel"):
            m[i, sl[b].start + 2 * int(n_links[i]) : sl[b].stop] = False
        m[i, sl["commands"].start + int(n_commands[i]) : sl["commands"].stop] = False
    return m


def ring_offsets(n: int) -> np.ndarray:
    """[N, N-1]: the other arms of each arm, (i + k) mod N for k = 1..N-1."""
    return (np.arange(n)[:, None] + np.arange(1, n)[None, :]) % n


def build(st, q) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Observations [N, O] and global states [N, G + O] of one environment (noise-free).

    ``st``: the env's static arrays (attributes used below); ``q``: a dict of this step's quantities:
    tips [N,3], qpos [nq], qvel [nv], commands [N,C] (rad), ts (TaskState), done [T], ready [T],
    progress_frac [T], remaining [T] and task_remaining [T] (time units), targets [T,3], dist [N,T],
    at_target [N], allowed [N,T] (pairs an assignment may make: reach minus release bars), linking
    [N,N], writhe [N], gaps [N,N] (surface clearance), braid_length, braid_overflow, time (scalar fraction).
    """
    f = jnp.float32
    n, t = st.num_agents, st.num_tasks
    tips, ts = q["tips"], q["ts"]
    busy = ts.arm_task >= 0
    a_t = jnp.maximum(ts.arm_task, 0)
    col = lambda x: jnp.asarray(x, f)[:, None]
    own_target = q["targets"][a_t]
    rel = jnp.where(busy[:, None], own_target - tips, 0.0)
    tips_obs, rel_obs = tips, rel
    if st.mount_rot is not None:  # columns of mount_rot: the mount axes in world
        to_mount = lambda v: jnp.einsum("nji,nj->ni", st.mount_rot, v)
        tips_obs, rel_obs = to_mount(tips - st.base_pos), to_mount(rel)
    joint = lambda v: jnp.where(st.joint_valid, v[st.joint_adr], 0.0).reshape(n, -1)
    gaps = jnp.minimum(q["gaps"], CLEARANCE_CLIP)
    per_task = lambda v: jnp.where(busy, jnp.asarray(v, f)[a_t], 0.0)
    available = (~busy)[:, None] & q["ready"][None, :] & q["allowed"]
    time = jnp.full((n, 1), q["time"], f)
    obs = jnp.concatenate(
        [
            tips_obs,
            st.base_pos,
            joint(q["qpos"]),
            joint(q["qvel"]),
            q["commands"] * st.inv_limit,
            col(busy),
            rel_obs,
            col(jnp.linalg.norm(rel, axis=-1)),
            col(q["at_target"]),
            col(per_task(q["progress_frac"])),
            col(per_task(q["remaining"])),
            col(per_task(q["task_remaining"])),
            available.astype(f),
            q["dist"],
            jnp.take_along_axis(q["linking"], st.others, axis=1),
            col(q["writhe"]),
            jnp.take_along_axis(gaps, st.others, axis=1),
            col(jnp.diagonal(gaps)),
            time,
            st.agent_onehot,
            st.type_onehot,
        ],
        axis=1,
    ).astype(f)

    bends = jnp.where(st.bend_valid, q["qpos"][st.bend_adr], 0.0).sum(-1) * st.inv_limit
    assign = jnp.where(busy, ts.arm_task, t)
    iu, ju = st.triu
    shared = jnp.concatenate(
        [
            tips.reshape(-1),
            bends.reshape(-1),
            q["targets"].reshape(-1),
            q["done"].astype(f),
            q["ready"].astype(f),
            (ts.task_arm >= 0).astype(f),
            ts.process.astype(f) / st.num_processes,
            jnp.asarray(q["progress_frac"], f),
            (assign[:, None] == jnp.arange(t + 1)[None, :]).astype(f).reshape(-1),
            q["linking"][iu, ju],
            gaps[iu, ju],
            q["writhe"],
            jnp.stack(
                [jnp.asarray(q["braid_length"], f) / st.braid_capacity, jnp.asarray(q["braid_overflow"], f)]
            ),
            jnp.asarray(q["time"], f)[None],
        ]
    ).astype(f)
    global_state = jnp.concatenate([jnp.broadcast_to(shared, (n, shared.shape[0])), obs], axis=1)
    return obs, global_state


# --------------------------------------------------------------------------- non-finite checks
class NonFiniteError(FloatingPointError):
    """Raised by :func:`check_finite` when a state holds NaN or inf."""


def check_finite(state) -> None:
    """Raise :class:`NonFiniteError` naming every non-finite field of a (batched) ``EnvState``.

    Host side, outside jit only. Inside jit, read ``metrics["nonfinite"]`` (or set ``debug=True``).
    """
    fields = dict(obs=state.obs, global_state=state.global_state, reward=state.reward,
                  team_reward=state.team_reward, qpos=state.data.qpos, qvel=state.data.qvel,
                  final_obs=state.info["final_obs"])  # fmt: skip
    bad = []
    for name, x in fields.items():
        if isinstance(x, jax.core.Tracer):
            raise TypeError("check_finite runs outside jit; inside, read metrics['nonfinite'] (or set debug)")
        x = np.asarray(x)
        nf = ~np.isfinite(x)
        if nf.any():
            first = np.argwhere(nf)[0].tolist()
            bad.append(f"{name}: {int(nf.sum())} of {x.size} entries, first at index {first}")
    if bad:
        raise NonFiniteError("non-finite values in the environment state: " + "; ".join(bad))


def report_nonfinite(count, step):
    """Host callback of ``debug=True``: a RuntimeWarning for every environment with non-finite values.

    Under ``vmap`` JAX calls it once per environment (so it cannot name the batch position).
    """
    count, step = np.atleast_1d(np.asarray(count)).ravel(), np.atleast_1d(np.asarray(step)).ravel()
    for c, s in zip(count, np.broadcast_to(step, count.shape), strict=True):
        if c > 0:
            warnings.warn(
                f"[tamarl_jax.envs] {int(c)} non-finite entries (obs, global_state, reward) at step {int(s)}",
                RuntimeWarning,
                stacklevel=1,
            )


__all__ = [
    "GLOBAL_BLOCKS",
    "NOISY_BLOCKS",
    "OBS_BLOCKS",
    "Layout",
    "NonFiniteError",
    "build",
    "check_finite",
    "global_layout",
    "obs_layout",
    "report_nonfinite",
]
