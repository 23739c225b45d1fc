"""Coordinators on hand-made cases: precedence, nearest free arm, the angular-order rule, learned choices."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tamarl_jax.envs import coordinator as co
from tamarl_jax.envs.tasks import TaskGraph

DEG = np.pi / 180


@pytest.fixture(scope="module")
def abc():
    """Tasks A [2], B [1, 1], C [3], edge A -> B: priorities A 4, C 3, B 2."""
    tasks = TaskGraph(("A", "B", "C"), ((2,), (1, 1), (3,)), (("A", "B"),)).to_arrays()
    assert np.asarray(tasks.priority).tolist() == [4, 2, 3]
    dist = jnp.asarray([[0.5, 0.1, 0.2], [0.3, 0.2, 0.1], [0.4, 0.3, 0.6]])  # arms x tasks
    return tasks, dist


def _state(n_arms=3, n_tasks=3, busy=(), process=None):
    ts = co.init_task_state(n_tasks, n_arms)
    for arm, task in busy:
        ts = ts.replace(arm_task=ts.arm_task.at[arm].set(task), task_arm=ts.task_arm.at[task].set(arm))
    if process is not None:
        ts = ts.replace(process=jnp.asarray(process, jnp.int32))
    return ts


def test_ready_and_decision_point(abc):
    tasks, _ = abc
    ts = _state()
    assert np.asarray(co.ready_processes(ts, tasks)).tolist() == [True, False, True]  # B waits for A
    assert co.decision_point(ts, tasks)
    busy = _state(busy=((0, 0), (1, 2), (2, 1)), process=[0, 0, 0])
    assert not co.decision_point(busy, tasks)  # no free arm
    done_a = _state(process=[1, 0, 0])
    assert np.asarray(co.ready_processes(done_a, tasks)).tolist() == [False, True, True]
    assert not co.decision_point(_state(process=[1, 2, 1]), tasks)  # all done
    assert not co.decision_point(ts, tasks, jnp.zeros((3, 3), bool))  # nothing reachable


def test_greedy_priority_order_and_nearest_free_arm(abc):
    tasks, dist = abc
    reach = jnp.ones((3, 3), bool)
    ts = jax.jit(co.greedy_assign)(_state(), tasks, dist, reach)
    # A (priority 4) first: nearest arm 1 (0.3); then C: arm 1 is taken, nearest free arm 0 (0.2); B not ready
    assert np.asarray(ts.arm_task).tolist() == [2, 0, -1]
    assert np.asarray(ts.task_arm).tolist() == [1, -1, 0]
    # an unreachable pair is skipped: A -> arm 2 (0.4 beats arm 0's 0.5), then C -> arm 1
    ts = co.greedy_assign(_state(), tasks, dist, reach.at[1, 0].set(False))
    assert np.asarray(ts.arm_task).tolist() == [-1, 2, 0]
    # busy arms and assigned tasks are left alone
    ts = co.greedy_assign(_state(busy=((1, 2),)), tasks, dist, reach)
    assert np.asarray(ts.arm_task).tolist() == [-1, 2, 0] and np.asarray(ts.task_arm).tolist() == [2, -1, 1]
    # precedence: once A is done, B becomes ready and takes its nearest free arm
    ts = co.greedy_assign(_state(process=[1, 0, 0], busy=((1, 2),)), tasks, dist, reach)
    assert np.asarray(ts.arm_task).tolist() == [1, 2, -1]


def test_greedy_under_vmap_matches_one_by_one(abc):
    tasks, dist = abc
    reach = jnp.ones((3, 3), bool)
    states = [_state(), _state(busy=((1, 2),)), _state(process=[1, 0, 0])]
    batched = jax.tree.map(lambda *x: jnp.stack(x), *states)
    dists = jnp.stack([dist, dist[::-1], dist * 2])
    out = jax.jit(jax.vmap(co.greedy_assign, in_axes=(0, None, 0, None)))(batched, tasks, dists, reach)
    for b, s in enumerate(states):
        one = co.greedy_assign(s, tasks, dists[b], reach)
        np.testing.assert_array_equal(out.arm_task[b], one.arm_task)


# --------------------------------------------------------------------------- angular-order rule
def _ring(target_deg, priorities):
    """Four arms at 0, 90, 180, 270 deg (tips on the unit circle); one-process tasks at target_deg."""
    n = len(target_deg)
    tasks = TaskGraph(tuple(f"T{i}" for i in range(n)), tuple((p,) for p in priorities)).to_arrays()
    arm_az = np.array([0, 90, 180, 270]) * DEG
    tgt_az = np.asarray(target_deg) * DEG
    tips = np.stack([np.cos(arm_az), np.sin(arm_az)], 1)
    tgts = np.stack([np.cos(tgt_az), np.sin(tgt_az)], 1)
    dist = jnp.asarray(np.linalg.norm(tips[:, None] - tgts[None], axis=-1), jnp.float32)
    prev, nxt = co.ring_neighbours(arm_az)
    return tasks, dist, jnp.asarray(arm_az, jnp.float32), jnp.asarray(tgt_az, jnp.float32), prev, nxt


def test_ring_neighbours():
    prev, nxt = co.ring_neighbours(np.array([270, 0, 180, 90]) * DEG)
    assert prev.tolist() == [2, 0, 3, 1] and nxt.tolist() == [1, 3, 0, 2]


def test_order_feasible_arcs_wrap_and_small_rings():
    pos = jnp.asarray([0, 90, 180, 270], jnp.float32) * DEG
    prev, nxt = co.ring_neighbours(np.asarray(pos))
    ok = lambda deg: np.asarray(co.order_feasible(pos, prev, nxt, deg * DEG)).tolist()
    assert ok(45) == [True, True, False, False]  # between arms 0 and 1: either of them, nobody else
    assert ok(315) == [True, False, False, True]  # wraps through 0
    assert ok(90) == [False, True, False, False]  # on arm 1's own position: only arm 1 (arcs are open)
    two = jnp.asarray([0.0, np.pi])
    p2, n2 = co.ring_neighbours(np.asarray(two))
    assert np.asarray(co.order_feasible(two, p2, n2, 0.3)).tolist() == [True, True]
    assert np.asarray(co.order_feasible(two, p2, n2, np.pi)).tolist() == [False, True]


def test_topology_refuses_the_crossing_that_greedy_makes():
    # Arm 1 (90 deg) works on T1 at 135 deg; T0 at 100 deg is ready. Greedy sends the nearest free arm,
    # arm 2 (180 deg), past arm 1; the rule gives T0 to arm 0, whose arc (270 -> 135 deg) contains it.
    tasks, dist, tip_az, tgt_az, prev, nxt = _ring([100, 135], [1, 1])
    reach = jnp.ones((4, 2), bool)
    ts = _state(4, 2, busy=((1, 1),))
    assert np.asarray(co.greedy_assign(ts, tasks, dist, reach).arm_task).tolist() == [-1, 1, 0, -1]
    topo = jax.jit(co.topology_assign)(ts, tasks, dist, reach, tip_az, tgt_az, prev, nxt)
    assert np.asarray(topo.arm_task).tolist() == [0, 1, -1, -1]
    # with arm 0 unable to reach it, T0 waits rather than braid
    topo = co.topology_assign(ts, tasks, dist, reach.at[0, 0].set(False), tip_az, tgt_az, prev, nxt)
    assert np.asarray(topo.arm_task).tolist() == [-1, 1, -1, -1]


def test_topology_updates_positions_after_each_assignment():
    # T0 (100 deg, higher priority) goes to arm 1; arm 1's angular position becomes 100 deg, so T1 at
    # 97 deg may no longer go to arm 2 (arc 100 -> 270 deg; it would with arm 1 still at 90) but arm 0.
    tasks, dist, tip_az, tgt_az, prev, nxt = _ring([100, 97], [5, 1])
    reach = jnp.ones((4, 2), bool)
    greedy = co.greedy_assign(_state(4, 2), tasks, dist, reach)
    assert np.asarray(greedy.arm_task).tolist() == [-1, 0, 1, -1]
    topo = co.topology_assign(_state(4, 2), tasks, dist, reach, tip_az, tgt_az, prev, nxt)
    assert np.asarray(topo.arm_task).tolist() == [1, 0, -1, -1]


def test_topology_keeps_ring_order_on_random_cases():
    rng = np.random.default_rng(0)
    arm_az = np.array([0, 90, 180, 270]) * DEG
    prev, nxt = co.ring_neighbours(arm_az)
    assign = jax.jit(co.topology_assign)
    for _ in range(30):
        tgt_deg = rng.uniform(0, 360, 4)
        tasks, dist, tip_az, tgt_az, _, _ = _ring(tgt_deg, rng.integers(1, 5, 4).tolist())
        ts = assign(_state(4, 4), tasks, dist, jnp.ones((4, 4), bool), tip_az, tgt_az, prev, nxt)
        at = np.asarray(ts.arm_task)
        pos = np.where(at >= 0, np.asarray(tgt_az)[np.maximum(at, 0)], arm_az)
        # cyclic order of positions follows the ring: the ccw gaps from each arm to the next sum to 2 pi
        gaps = np.mod(pos[nxt] - pos, 2 * np.pi)
        assert np.isclose(gaps.sum(), 2 * np.pi, atol=1e-4), (tgt_deg, at)


# --------------------------------------------------------------------------- learned
def test_learned_assignment_conflicts_and_ignored_choices(abc):
    tasks, _ = abc
    f = jax.jit(co.apply_learned_assignment)
    ts = f(_state(), tasks, jnp.asarray([0, 0, 1]))  # arms 0 and 1 both want A; B is not ready
    assert np.asarray(ts.arm_task).tolist() == [0, -1, -1] and np.asarray(ts.task_arm).tolist() == [0, -1, -1]
    ts = f(_state(), tasks, jnp.asarray([0, 0, 1]), None, jnp.asarray([1, 0, 2]))  # arm 1 goes first
    assert np.asarray(ts.arm_task).tolist() == [-1, 0, -1]
    ts = f(_state(busy=((0, 2),)), tasks, jnp.asarray([0, 0, -1]))  # busy arm 0's choice is ignored
    assert np.asarray(ts.arm_task).tolist() == [2, 0, -1]
    ts = f(_state(), tasks, jnp.asarray([-1, 5, -7]))  # none / out of range
    assert np.asarray(ts.arm_task).tolist() == [-1, -1, -1]
    ts = f(_state(), tasks, jnp.asarray([2, 0, -1]), jnp.asarray([[1, 1, 0]] * 3, bool))  # C unreachable
    assert np.asarray(ts.arm_task).tolist() == [-1, 0, -1]
    ts = f(_state(process=[1, 0, 0]), tasks, jnp.asarray([1, 2, 0]))  # A done: B ready, A not
    assert np.asarray(ts.arm_task).tolist() == [1, 2, -1]
    # With tip-target distances, a conflict goes to the arm nearest to the chosen target; the
    # distances to tasks nobody chose, and of arms choosing nothing, do not matter.
    dist = jnp.asarray([[0.30, 0.0, 0.0], [0.10, 0.0, 0.0], [0.0, 0.0, 0.0]])
    ts = f(_state(), tasks, jnp.asarray([0, 0, -1]), None, None, dist)
    assert np.asarray(ts.arm_task).tolist() == [-1, 0, -1]
    ts = f(_state(), tasks, jnp.asarray([0, 0, 0]), None, None, dist)  # arm 2 is at A's target
    assert np.asarray(ts.arm_task).tolist() == [-1, -1, 0]
    ts = f(_state(), tasks, jnp.asarray([0, 0, -1]), None, None, jnp.zeros((3, 3)))  # a tie: index
    assert np.asarray(ts.arm_task).tolist() == [0, -1, -1]
    ts = f(_state(), tasks, jnp.asarray([0, 0, -1]), None, jnp.asarray([0, 1, 2]), dist)  # fixed order wins
    assert np.asarray(ts.arm_task).tolist() == [0, -1, -1]
    # Continuity: the arm that completed the task's previous process comes before every other order
    # (index, fixed, nearest); without a previous arm for the chosen task the base order decides.
    after_b = _state(process=[1, 1, 0]).replace(last_arm=jnp.asarray([0, 2, -1], jnp.int32))  # B's 2nd
    g = jax.jit(co.apply_learned_assignment, static_argnames="continuity")
    for order, d in ((None, None), (jnp.asarray([0, 1, 2]), None), (None, jnp.zeros((3, 3)))):
        ts = g(after_b, tasks, jnp.asarray([1, 1, 1]), None, order, d, continuity=True)
        assert np.asarray(ts.arm_task).tolist() == [-1, -1, 1], (order, d)
        ts = g(after_b, tasks, jnp.asarray([1, 1, 1]), None, order, d, continuity=False)
        assert np.asarray(ts.arm_task).tolist() == [1, -1, -1], (order, d)
    ts = g(after_b, tasks, jnp.asarray([2, 2, -1]), None, None, None, continuity=True)  # C: no previous arm
    assert np.asarray(ts.arm_task).tolist() == [2, -1, -1]
    ts = g(after_b, tasks, jnp.asarray([2, 2, 1]), None, None, None, continuity=True)  # both groups at once
    assert np.asarray(ts.arm_task).tolist() == [2, -1, 1]


# --------------------------------------------------------------------------- progress
def test_advance_holds_completes_frees_and_readies_the_next_process(abc):
    tasks, _ = abc
    ts = _state(busy=((0, 0), (1, 2)))
    at = jnp.asarray([True, False, False])
    step = jax.jit(co.advance, static_argnums=3)
    for k in range(3):  # A lasts 2 units x 2 steps = 4 steps; arm 1 is away from C's target
        ts, adv = step(ts, tasks, at, 2)
        assert int(ts.progress[0]) == k + 1 and int(ts.progress[2]) == 0
        assert (
            np.asarray(adv.progressing).tolist() == [True, False, False] and not adv.process_completed.any()
        )
    assert int(co.remaining_steps(ts, tasks, 2)[0]) == 1 and int(co.remaining_work(ts, tasks, 2)[2]) == 6
    ts, adv = step(ts, tasks, at, 2)
    assert bool(adv.process_completed[0]) and bool(adv.task_completed[0])
    assert np.asarray(ts.arm_task).tolist() == [-1, 2, -1] and int(ts.task_arm[0]) == -1
    assert np.asarray(co.task_done(ts, tasks)).tolist() == [True, False, False]
    assert np.asarray(co.ready_processes(ts, tasks)).tolist() == [False, True, False]  # B now; C is busy
    # B's first process (1 unit) completes: the arm is freed and B's second process is ready at once
    ts = ts.replace(arm_task=ts.arm_task.at[2].set(1), task_arm=ts.task_arm.at[1].set(2))
    ts, adv = step(ts, tasks, jnp.asarray([False, False, True]), 1)
    assert bool(adv.process_completed[2]) and not adv.task_completed[2]
    assert np.asarray(ts.last_arm).tolist() == [0, 2, -1]  # who completed each task's previous process
    assert int(ts.process[1]) == 1 and int(ts.arm_task[2]) == -1 and bool(co.ready_processes(ts, tasks)[1])
    assert int(co.remaining_steps(ts, tasks, 1)[1]) == 1 and int(co.remaining_work(ts, tasks, 1)[1]) == 1


def test_stalled_arms_are_released_and_barred_from_their_task_for_a_while(abc):
    """advance counts the steps a busy arm's process did not advance; release_stalled frees the arm at
    the limit (progress kept, process ready again) and bars that one (arm, task) pair for as long."""
    tasks, _ = abc
    ts = _state(busy=((0, 0), (1, 2)))
    step = jax.jit(co.advance, static_argnums=3)
    release = jax.jit(co.release_stalled, static_argnums=1)
    at = jnp.asarray([True, False, False])  # arm 0 holds A's target, arm 1 never reaches C's
    for k in range(2):
        ts, _ = step(ts, tasks, at, 4)
        ts, rel = release(ts, 3)
        assert np.asarray(ts.stalled).tolist() == [0, k + 1, 0] and not rel.any()
    ts, _ = step(ts, tasks, jnp.asarray([False, False, False]), 4)  # arm 0 misses one step: 1, not 3
    ts, rel = release(ts, 3)
    assert np.asarray(rel).tolist() == [False, True, False]
    assert np.asarray(ts.arm_task).tolist() == [0, -1, -1] and np.asarray(ts.task_arm).tolist() == [0, -1, -1]
    assert np.asarray(ts.stalled).tolist() == [1, 0, 0] and int(ts.progress[0]) == 2
    assert np.asarray(co.ready_processes(ts, tasks)).tolist() == [False, False, True]  # C is ready again
    allowed = np.asarray(co.allowed_pairs(ts, jnp.ones((3, 3), bool)))
    assert (~allowed).sum() == 1 and not allowed[1, 2]  # only arm 1 may not retake C
    # the learned and greedy coordinators respect the bar: C goes to arm 2, never back to arm 1
    allowed = co.allowed_pairs(ts, jnp.ones((3, 3), bool))
    learned = co.apply_learned_assignment(ts, tasks, jnp.asarray([-1, 2, 2]), allowed)
    assert np.asarray(learned.arm_task).tolist() == [0, -1, 2]
    greedy = co.greedy_assign(ts, tasks, jnp.asarray([[9, 9, 9], [9, 9, 0.0], [9, 9, 5.0]]), allowed)
    assert np.asarray(greedy.arm_task).tolist() == [0, -1, 2]
    # the bar counts down and lifts after `limit` further steps
    for k in range(3):
        ts, rel = release(ts, 3)
        assert int(ts.barred_left[1]) == 2 - k and not rel.any()
    assert int(ts.barred[1]) == -1 and np.asarray(co.allowed_pairs(ts, jnp.ones((3, 3), bool))).all()


def test_choice_mask_lets_an_arm_decline_only_where_nothing_is_available():
    available = jnp.asarray([[True, False, True], [False, False, False]])
    forced = np.asarray(co.choice_mask(available))
    assert forced.tolist() == [[False, True, False, True], [True, False, False, False]]
    free = np.asarray(co.choice_mask(available, may_decline=True))
    assert free.tolist() == [[True, True, False, True], [True, False, False, False]]
    # Every row keeps at least one choice, so a masked categorical is always well defined.
    batch = jax.random.bernoulli(jax.random.key(0), 0.3, (64, 5, 8))
    assert np.asarray(co.choice_mask(batch)).any(-1).all()
    # Exactly one of "none" and "some task" per row when declining is not allowed.
    m = np.asarray(co.choice_mask(batch))
    assert (m[..., 0] != m[..., 1:].any(-1)).all()
