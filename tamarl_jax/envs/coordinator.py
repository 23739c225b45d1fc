"""High-level coordination: which free arm takes which ready process. Pure, fixed-shape, jit/vmap-able.

Task state (:class:`TaskState`, one environment): per task the index of its current process
(``process == num_processes`` means done), the control steps done in that process (``progress``) and
the arm working on it (``task_arm``, -1 none); per arm the task it works on (``arm_task``, -1 free).

- A process is **ready** when its task is not done, every predecessor task is done and it has no arm.
- An arm is **free** when ``arm_task == -1``. Once assigned, an arm stays with its process until the
  process completes (:func:`advance`); it then becomes free and the task's next process ready. With
  a stall limit (``EnvConfig.stall_release_steps``), :func:`release_stalled` also frees an arm whose
  process has not advanced for that many steps in a row: the process is ready again, its progress
  kept, and the released arm may not take that task again for as many steps (:func:`allowed_pairs`),
  so another arm can. Why: a learned coordinator's assignment of a process the arm cannot yet hold
  otherwise blocks that task, and every task after it in the DAG, for the rest of the episode
  (experiments/README.md).
- A **decision point** is a state with some free arm that can reach some ready process.

Coordinators return a new :class:`TaskState`; they never unassign and never touch a busy arm:

- :func:`greedy_assign`: tasks in critical-path priority order (higher first, ties by index); each
  ready task goes to the nearest (tip distance) free arm that can reach its target.
- :func:`topology_assign`: the same, restricted by the **angular-order rule** below.
- :func:`apply_learned_assignment`: a learner's per-arm choice ``choices [N]`` in [-1, T-1] (-1: none);
  choices of busy arms, of non-ready or unreachable tasks are ignored; when several arms choose one
  task, the first in a fixed ``arm_order`` gets it, or (given ``dist``) the nearest (tip distance to
  its target); with ``continuity`` the arm that completed the task's previous process comes first.
  Why several (``EnvConfig.learned_conflicts``): with the arm index deciding, on ``simple`` arm 0
  took the last process of T8 from arm 3, which had done T8's first two and held its tip at the
  target, and could not reach it from where it was (scripted IK policy: 3 of 4 tasks in every
  episode; 4 of 4 with the nearest arm deciding, as with the greedy coordinator); but the fixed
  pairing learned faster in a short CPU training (experiments/README.md). :func:`choice_mask` says which
  choices a learner may make: a free arm with a ready process in reach takes one of them; "none" is
  left only where nothing is available (unless the learner is allowed to decline, an ablation).

**Angular-order rule.** Arms sit on a ring around the casing axis (ring order = order of their base
azimuths). Arm i's *angular position* is the azimuth of its assigned target when busy, else of its
tip. Arm i may take a target only if the target's azimuth lies strictly inside the counter-clockwise
arc from the angular position of its ring predecessor to that of its ring successor (with two arms or
fewer: anywhere but on the other arm's position). Positions are updated after every assignment. If the
positions are in ring order before, they stay in ring order after: the targets that arms reach for
never invert the cyclic order of the arms, so two arms are never sent past each other around the
casing (the motion that braids them). A ready task that no arm may take under the rule waits.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from flax import struct
from jax import lax

from tamarl_jax.envs.tasks import TaskArrays, ready_tasks

TWO_PI = 2.0 * np.pi


@struct.dataclass
class TaskState:
    process: jnp.ndarray  # [T] int32: current process index; num_processes = task done
    progress: jnp.ndarray  # [T] int32: control steps done in the current process
    task_arm: jnp.ndarray  # [T] int32: arm working on the task's current process, -1 none
    arm_task: jnp.ndarray  # [N] int32: task the arm works on, -1 free
    last_arm: jnp.ndarray  # [T] int32: arm that completed the task's previous process, -1 none yet
    stalled: jnp.ndarray  # [N] int32: steps in a row the arm's process has not advanced (0 when free)
    barred: jnp.ndarray  # [N] int32: task the arm was released from and may not retake yet, -1 none
    barred_left: jnp.ndarray  # [N] int32: steps the bar still lasts


def init_task_state(num_tasks: int, num_arms: int) -> TaskState:
    return TaskState(
        process=jnp.zeros((num_tasks,), jnp.int32),
        progress=jnp.zeros((num_tasks,), jnp.int32),
        task_arm=jnp.full((num_tasks,), -1, jnp.int32),
        arm_task=jnp.full((num_arms,), -1, jnp.int32),
        last_arm=jnp.full((num_tasks,), -1, jnp.int32),
        stalled=jnp.zeros((num_arms,), jnp.int32),
        barred=jnp.full((num_arms,), -1, jnp.int32),
        barred_left=jnp.zeros((num_arms,), jnp.int32),
    )


def task_done(ts: TaskState, tasks: TaskArrays) -> jnp.ndarray:
    """[T] bool: every process of the task is complete."""
    return ts.process >= tasks.num_processes


def ready_processes(ts: TaskState, tasks: TaskArrays) -> jnp.ndarray:
    """[T] bool: the task's current process may be taken (not done, predecessors done, no arm)."""
    return ready_tasks(task_done(ts, tasks), tasks) & (ts.task_arm < 0)


def free_arms(ts: TaskState) -> jnp.ndarray:
    return ts.arm_task < 0


def decision_point(ts: TaskState, tasks: TaskArrays, reachable: jnp.ndarray | None = None) -> jnp.ndarray:
    """Scalar bool: some free arm can reach some ready process (``reachable [N, T]``, default all)."""
    pair = free_arms(ts)[:, None] & ready_processes(ts, tasks)[None, :]
    if reachable is not None:
        pair = pair & reachable
    return jnp.any(pair)


def remaining_steps(ts: TaskState, tasks: TaskArrays, steps_per_unit: int) -> jnp.ndarray:
    """[T] int32 control steps left in the current process (0 for done tasks)."""
    p = jnp.minimum(ts.process, tasks.durations.shape[1] - 1)
    dur = jnp.take_along_axis(tasks.durations, p[:, None], axis=1)[:, 0] * steps_per_unit
    return jnp.where(task_done(ts, tasks), 0, dur - ts.progress).astype(jnp.int32)


def remaining_work(ts: TaskState, tasks: TaskArrays, steps_per_unit: int) -> jnp.ndarray:
    """[T] int32 control steps left in the whole task (current process and the later ones)."""
    later = jnp.arange(tasks.durations.shape[1])[None, :] > ts.process[:, None]
    rest = jnp.sum(jnp.where(later, tasks.durations, 0), axis=1) * steps_per_unit
    return remaining_steps(ts, tasks, steps_per_unit) + rest.astype(jnp.int32)


def _assign(ts: TaskState, arm, task, ok) -> TaskState:
    """Give ``task`` to ``arm`` where ``ok`` (scalars)."""
    return ts.replace(
        arm_task=ts.arm_task.at[arm].set(jnp.where(ok, task, ts.arm_task[arm])),
        task_arm=ts.task_arm.at[task].set(jnp.where(ok, arm, ts.task_arm[task])),
    )


def _priority_order(tasks: TaskArrays) -> jnp.ndarray:
    return jnp.argsort(-tasks.priority, stable=True)  # higher critical path first, ties by index


def greedy_assign(ts: TaskState, tasks: TaskArrays, dist: jnp.ndarray, reachable: jnp.ndarray) -> TaskState:
    """Tasks by priority; each ready one goes to the nearest free arm that can reach it.

    ``dist [N, T]``: tip-to-target distance of every arm and task; ``reachable [N, T]`` bool.
    """
    order = _priority_order(tasks)
    ready = ready_processes(ts, tasks)
    dist, reachable = jnp.asarray(dist), jnp.asarray(reachable)

    def body(k, ts):
        t = order[k]
        cand = free_arms(ts) & reachable[:, t] & ready[t]
        i = jnp.argmin(jnp.where(cand, dist[:, t], jnp.inf))
        return _assign(ts, i, t, cand[i])

    return lax.fori_loop(0, order.shape[0], body, ts, unroll=True)


def ring_neighbours(base_azimuth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Host side: (predecessor, successor) [N] of every arm in counter-clockwise base-azimuth order."""
    az = np.mod(np.asarray(base_azimuth, float), TWO_PI)
    ring = np.argsort(az, kind="stable")
    n = len(ring)
    prev, nxt = np.empty(n, np.int32), np.empty(n, np.int32)
    prev[ring] = np.roll(ring, 1)
    nxt[ring] = np.roll(ring, -1)
    return prev, nxt


def order_feasible(position: jnp.ndarray, prev: jnp.ndarray, nxt: jnp.ndarray, azimuth) -> jnp.ndarray:
    """[N] bool: the angular-order rule (module doc) for a target at ``azimuth`` and every arm.

    ``position [N]``: angular positions of the arms (rad); ``prev``, ``nxt`` [N]: ring neighbours.
    """
    a, b = position[prev], position[nxt]
    span = jnp.where(prev == nxt, TWO_PI, jnp.mod(b - a, TWO_PI))
    rel = jnp.mod(azimuth - a, TWO_PI)
    return (rel > 0) & (rel < span)


def topology_assign(
    ts: TaskState,
    tasks: TaskArrays,
    dist: jnp.ndarray,
    reachable: jnp.ndarray,
    tip_azimuth: jnp.ndarray,
    target_azimuth: jnp.ndarray,
    prev: jnp.ndarray,
    nxt: jnp.ndarray,
) -> TaskState:
    """:func:`greedy_assign` restricted by the angular-order rule (module doc).

    ``tip_azimuth [N]``: current tip azimuths; ``target_azimuth [T]``: of every task's target;
    ``prev``, ``nxt`` [N]: ring neighbours (:func:`ring_neighbours`).
    """
    order = _priority_order(tasks)
    ready = ready_processes(ts, tasks)
    dist, reachable, target_azimuth = jnp.asarray(dist), jnp.asarray(reachable), jnp.asarray(target_azimuth)
    prev, nxt = jnp.asarray(prev), jnp.asarray(nxt)
    busy = ts.arm_task >= 0
    position = jnp.where(busy, target_azimuth[jnp.maximum(ts.arm_task, 0)], tip_azimuth)

    def body(k, carry):
        ts, position = carry
        t = order[k]
        ok_order = order_feasible(position, prev, nxt, target_azimuth[t])
        cand = free_arms(ts) & reachable[:, t] & ready[t] & ok_order
        i = jnp.argmin(jnp.where(cand, dist[:, t], jnp.inf))
        ok = cand[i]
        position = position.at[i].set(jnp.where(ok, target_azimuth[t], position[i]))
        return _assign(ts, i, t, ok), position

    ts, _ = lax.fori_loop(0, order.shape[0], body, (ts, position), unroll=True)
    return ts


def choice_mask(available: jnp.ndarray, may_decline: bool = False) -> jnp.ndarray:
    """[..., T] bool ``available`` (the observation block: task ready, arm free, target in reach) ->
    [..., 1 + T] bool, the coordinator choices an arm may make: column 0 is "take none" (``choices =
    -1``), column 1 + t task t.

    "None" is allowed only where no task is available, unless ``may_decline``. Why: with declining
    always allowed, a learned coordinator can settle on never taking a task (one of three TA-MAPPO
    seeds did on ``simple``, 6.55M steps, benchmarks/RESULTS.md), and a deterministic policy's argmax
    over near-uniform initial logits declines from the start. The built-in coordinators never decline.
    """
    available = jnp.asarray(available, bool)
    none = jnp.ones(available.shape[:-1] + (1,), bool)
    if not may_decline:
        none = ~jnp.any(available, axis=-1, keepdims=True)
    return jnp.concatenate([none, available], axis=-1)


def apply_learned_assignment(
    ts: TaskState,
    tasks: TaskArrays,
    choices: jnp.ndarray,
    reachable: jnp.ndarray | None = None,
    arm_order: jnp.ndarray | None = None,
    dist: jnp.ndarray | None = None,
    continuity: bool = False,
) -> TaskState:
    """Apply per-arm choices ``[N]`` int in [-1, T-1] (-1: take nothing); see the module doc.

    Ignored: choices of busy arms, out-of-range choices, non-ready tasks and (with ``reachable``)
    unreachable ones. Conflicts go to the arm that comes first in ``arm_order`` if given, else to the
    arm nearest to the chosen task's target by ``dist [N, T]`` (tip-target distances), else to the
    lowest arm index; equal distances go to the lower index. ``continuity``: before all of these,
    the arm that completed the chosen task's previous process (``ts.last_arm``) comes first.
    """
    n, t_count = ts.arm_task.shape[0], ts.task_arm.shape[0]
    choices = jnp.asarray(choices, jnp.int32)
    valid = (choices >= 0) & (choices < t_count)
    cc_all = jnp.clip(choices, 0, t_count - 1)
    if arm_order is not None:
        order = jnp.asarray(arm_order, jnp.int32)
    elif dist is not None:
        chosen = jnp.asarray(dist)[jnp.arange(n), cc_all]
        order = jnp.argsort(jnp.where(valid, chosen, jnp.inf), stable=True)
    else:
        order = jnp.arange(n)
    if continuity:  # a stable sort keeps the base order within both groups
        kept = valid & (ts.last_arm[cc_all] == jnp.arange(n))
        order = order[jnp.argsort(~kept[order], stable=True)]
    reach = jnp.ones((n, t_count), bool) if reachable is None else jnp.asarray(reachable)

    def body(k, carry):
        ts, ready = carry
        i = order[k]
        c = choices[i]
        cc = jnp.clip(c, 0, t_count - 1)
        ok = (ts.arm_task[i] < 0) & (c >= 0) & (c < t_count) & ready[cc] & reach[i, cc]
        return _assign(ts, i, cc, ok), ready.at[cc].set(ready[cc] & ~ok)

    ts, _ = lax.fori_loop(0, n, body, (ts, ready_processes(ts, tasks)), unroll=True)
    return ts


@struct.dataclass
class Advance:
    """What :func:`advance` did this control step (per arm unless noted)."""

    progressing: jnp.ndarray  # [N] bool: busy and the tip within tolerance: its process advanced
    process_completed: jnp.ndarray  # [N] bool: the arm completed a process
    task_completed: jnp.ndarray  # [N] bool: ... and it was the task's last
    task_progressing: jnp.ndarray  # [T] bool


def advance(ts: TaskState, tasks: TaskArrays, at_target: jnp.ndarray, steps_per_unit: int):
    """Advance every process whose arm holds its tip at the target (``at_target [N]``) by one step.

    A process lasts ``duration * steps_per_unit`` control steps; on completion the arm becomes free and
    the task moves to its next process (ready at once if its predecessors are done, which they are).
    Returns the new :class:`TaskState` and an :class:`Advance`.
    """
    arm = ts.task_arm
    task_prog = (arm >= 0) & at_target[jnp.maximum(arm, 0)]
    progress = ts.progress + task_prog.astype(jnp.int32)
    p = jnp.minimum(ts.process, tasks.durations.shape[1] - 1)
    duration = jnp.take_along_axis(tasks.durations, p[:, None], axis=1)[:, 0] * steps_per_unit
    completed = task_prog & (progress >= duration)
    process = ts.process + completed.astype(jnp.int32)
    finished = completed & (process >= tasks.num_processes)

    t_of = jnp.maximum(ts.arm_task, 0)
    busy = ts.arm_task >= 0
    arm_completed = busy & completed[t_of]
    arm_prog = busy & task_prog[t_of]
    new = ts.replace(
        process=process,
        progress=jnp.where(completed, 0, progress),
        task_arm=jnp.where(completed, -1, arm),
        arm_task=jnp.where(arm_completed, -1, ts.arm_task),
        last_arm=jnp.where(completed, arm, ts.last_arm),
        stalled=jnp.where(busy & ~arm_prog & ~arm_completed, ts.stalled + 1, 0).astype(jnp.int32),
    )
    out = Advance(
        progressing=arm_prog,
        process_completed=arm_completed,
        task_completed=busy & finished[t_of],
        task_progressing=task_prog,
    )
    return new, out


def release_stalled(ts: TaskState, limit: int) -> tuple[TaskState, jnp.ndarray]:
    """Free every arm whose process has not advanced for ``limit`` steps in a row (module doc).

    Returns the new state and ``released [N]`` bool. The released process keeps its progress and is
    ready again; the arm is barred from that task for ``limit`` steps. Older bars count down by one.
    """
    busy = ts.arm_task >= 0
    released = busy & (ts.stalled >= limit)
    t_of = jnp.maximum(ts.arm_task, 0)
    t_count = ts.task_arm.shape[0]
    task_released = jnp.zeros((t_count,), bool).at[t_of].max(released)
    left = jnp.maximum(ts.barred_left - 1, 0)
    new = ts.replace(
        arm_task=jnp.where(released, -1, ts.arm_task),
        task_arm=jnp.where(task_released, -1, ts.task_arm),
        stalled=jnp.where(released, 0, ts.stalled),
        barred=jnp.where(released, ts.arm_task, jnp.where(left > 0, ts.barred, -1)),
        barred_left=jnp.where(released, limit, left).astype(jnp.int32),
    )
    return new, released


def allowed_pairs(ts: TaskState, reachable: jnp.ndarray) -> jnp.ndarray:
    """[N, T] bool: ``reachable`` without the (arm, task) pairs barred after a release."""
    t_count = ts.task_arm.shape[0]
    bar = (ts.barred[:, None] == jnp.arange(t_count)[None, :]) & (ts.barred_left[:, None] > 0)
    return jnp.asarray(reachable) & ~bar


__all__ = [
    "Advance",
    "TaskState",
    "advance",
    "allowed_pairs",
    "apply_learned_assignment",
    "decision_point",
    "free_arms",
    "greedy_assign",
    "init_task_state",
    "order_feasible",
    "ready_processes",
    "release_stalled",
    "remaining_steps",
    "remaining_work",
    "ring_neighbours",
    "task_done",
    "topology_assign",
]
