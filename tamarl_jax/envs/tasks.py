"""The maintenance task DAG: host-side validated config and its fixed-shape device form.

The study's eight tasks (processes in time units; the processes of a task run in order, one arm at a
time):

    T1 [6, 6, 1] (13)   T2 [3, 2, 4, 13, 6] (28)   T3 [5, 3] (8)        T4 [2, 7, 5, 4] (18)
    T5 [1, 10, 8, 3] (22)   T6 [6, 5, 6, 6, 7, 5] (35)   T7 [2, 5, 4] (11)   T8 [7, 3, 4] (14)

Total work 149 units. The study says that task priority is a DAG but does not give its edges (its
Gantt chart starts all eight tasks at once). Our default DAG is chosen so that it never raises the
study's makespan lower bound: the two shortest tasks, T3 (8) and T7 (11), are *preparation* tasks
(open an access panel, isolate a subsystem) that must finish before the work behind them starts:

    T3 -> T1, T3 -> T5, T7 -> T8, T7 -> T4;   T2 and T6 are independent.

Its longest chain is T3 -> T5 (30 units), below T6 alone (35), so with all eight tasks the makespan
lower bound stays 35 with 8 arms and ceil(149 / 4) = 38 with 4, exactly as for the edgeless graph of
the study's Gantt chart. The smaller scenarios use subsets and the edges of this DAG among them
(:meth:`TaskGraph.subgraph`), so every scenario is a restriction of the same plant:

- ``simple``  = T1, T3, T7, T8 (46 units; two prepare -> work chains, T3 -> T1 and T7 -> T8; critical
  path 25 = T7 -> T8): short tasks, one precedence edge per chain, one task per arm for 4 arms.
- ``medium``  = T1, T3, T4, T5, T7, T8 (86 units): adds the two mid-length tasks behind the preparation
  tasks (T3 -> T5, T7 -> T4), so each preparation task now gates two tasks (critical path 30).
- ``complex`` = all eight (149 units): adds the long independent tasks T2 (28) and T6 (35).

Critical-path priority of a task is the longest remaining work from it to the end of the DAG,
including its own work; arms working on tasks of higher priority go first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np
from flax import struct

STUDY_DURATIONS: dict[str, tuple[int, ...]] = {
    "T1": (6, 6, 1),
    "T2": (3, 2, 4, 13, 6),
    "T3": (5, 3),
    "T4": (2, 7, 5, 4),
    "T5": (1, 10, 8, 3),
    "T6": (6, 5, 6, 6, 7, 5),
    "T7": (2, 5, 4),
    "T8": (7, 3, 4),
}
DEFAULT_EDGES: tuple[tuple[str, str], ...] = (("T3", "T1"), ("T3", "T5"), ("T7", "T8"), ("T7", "T4"))
SCENARIO_TASKS: dict[str, tuple[str, ...]] = {
    "simple": ("T1", "T3", "T7", "T8"),
    "simple_arc": ("T1", "T3", "T7", "T8"),  # simple's tasks in the overlapping-reach layout
    "medium": ("T1", "T3", "T4", "T5", "T7", "T8"),
    "complex": ("T1", "T2", "T3", "T4", "T5", "T6", "T7", "T8"),
    "tiny": ("T3", "T7"),  # the two-arm test world: the two short independent tasks
}


@dataclass(frozen=True)
class TaskGraph:
    """Tasks (names), their process durations (positive ints, in order) and precedence edges.

    An edge ``(a, b)`` means task ``a`` must be finished before task ``b`` may start. Validated on
    construction; every error is a ``ValueError`` that names the offending task, edge or cycle.
    """

    names: tuple[str, ...]
    durations: tuple[tuple[int, ...], ...]
    edges: tuple[tuple[str, str], ...] = ()

    def __post_init__(self):
        names = tuple(self.names)
        durations = tuple(tuple(d) for d in self.durations)
        edges = tuple((a, b) for a, b in self.edges)
        if not names:
            raise ValueError("TaskGraph needs at least one task")
        if len(durations) != len(names):
            raise ValueError(f"{len(names)} task names but {len(durations)} duration lists")
        seen: set[str] = set()
        for name in names:
            if name in seen:
                raise ValueError(f"duplicate task name {name!r}")
            seen.add(name)
        for name, procs in zip(names, durations, strict=True):
            if not procs:
                raise ValueError(f"task {name!r} has an empty process list")
            for p in procs:
                if isinstance(p, bool) or not isinstance(p, int | np.integer):
                    raise ValueError(f"task {name!r}: process duration {p!r} is not an integer")
                if p <= 0:
                    raise ValueError(f"task {name!r}: process duration {p} is not positive")
        durations = tuple(tuple(int(p) for p in procs) for procs in durations)
        for a, b in edges:
            for t in (a, b):
                if t not in seen:
                    raise ValueError(f"edge ({a!r}, {b!r}) names unknown task {t!r}; tasks: {list(names)}")
            if a == b:
                raise ValueError(f"self-loop edge ({a!r}, {b!r})")
        edges = tuple(dict.fromkeys(edges))  # drop duplicate edges, keep order
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "durations", durations)
        object.__setattr__(self, "edges", edges)
        cycle = _find_cycle(names, edges)
        if cycle:
            raise ValueError("task graph has a cycle: " + " -> ".join(cycle))

    # ----------------------------------------------------------------- basic facts
    @property
    def num_tasks(self) -> int:
        return len(self.names)

    @property
    def max_processes(self) -> int:
        return max(len(d) for d in self.durations)

    @property
    def work(self) -> tuple[int, ...]:
        """Total work (sum of process durations) of every task, in ``names`` order."""
        return tuple(sum(d) for d in self.durations)

    @property
    def total_work(self) -> int:
        return sum(self.work)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise ValueError(f"unknown task {name!r}; tasks: {list(self.names)}") from None

    def predecessors(self, name: str) -> tuple[str, ...]:
        return tuple(a for a, b in self.edges if b == name)

    def successors(self, name: str) -> tuple[str, ...]:
        return tuple(b for a, b in self.edges if a == name)

    # ----------------------------------------------------------------- derived
    def topological_order(self) -> tuple[str, ...]:
        """Kahn's algorithm; ties broken by ``names`` order, so the result is deterministic."""
        indeg = {n: len(self.predecessors(n)) for n in self.names}
        order: list[str] = []
        ready = [n for n in self.names if indeg[n] == 0]
        while ready:
            n = ready.pop(0)
            order.append(n)
            for s in self.successors(n):
                indeg[s] -= 1
                if indeg[s] == 0:
                    ready.append(s)
            ready.sort(key=self.names.index)
        return tuple(order)

    def critical_path(self) -> tuple[int, ...]:
        """Per task (``names`` order): its own work plus the longest work chain after it."""
        cp: dict[str, int] = {}
        work = dict(zip(self.names, self.work, strict=True))
        for n in reversed(self.topological_order()):
            cp[n] = work[n] + max((cp[s] for s in self.successors(n)), default=0)
        return tuple(cp[n] for n in self.names)

    def makespan_lower_bound(self, num_arms: int) -> int:
        """max(longest chain, ceil(total work / arms)): one arm per task at a time, any arm any task."""
        if num_arms < 1:
            raise ValueError(f"num_arms must be >= 1, got {num_arms}")
        return max(max(self.critical_path()), math.ceil(self.total_work / num_arms))

    def subgraph(self, names: tuple[str, ...] | list[str]) -> TaskGraph:
        """The tasks ``names`` (in that order) and the edges of this graph among them."""
        keep = tuple(names)
        for n in keep:
            self.index(n)
        durations = tuple(self.durations[self.index(n)] for n in keep)
        edges = tuple((a, b) for a, b in self.edges if a in keep and b in keep)
        return TaskGraph(keep, durations, edges)

    def to_arrays(self) -> TaskArrays:
        """Fixed-shape device form for use inside ``jit``."""
        t, p = self.num_tasks, self.max_processes
        dur = np.zeros((t, p), np.int32)
        for i, procs in enumerate(self.durations):
            dur[i, : len(procs)] = procs
        pred = np.zeros((t, t), bool)
        for a, b in self.edges:
            pred[self.index(b), self.index(a)] = True
        return TaskArrays(
            durations=jnp.asarray(dur),
            num_processes=jnp.asarray([len(d) for d in self.durations], jnp.int32),
            predecessors=jnp.asarray(pred),
            priority=jnp.asarray(self.critical_path(), jnp.int32),
            work=jnp.asarray(self.work, jnp.int32),
        )


@struct.dataclass
class TaskArrays:
    """Device-side task DAG. T tasks, P = most processes of any task.

    durations: [T, P] int32, process durations in order, 0 padding after a task's last process.
    num_processes: [T] int32.
    predecessors: [T, T] bool, ``predecessors[i, j]``: task j must be done before task i starts.
    priority: [T] int32 critical-path priority (own work + longest chain after it).
    work: [T] int32 total work per task.
    """

    durations: jnp.ndarray
    num_processes: jnp.ndarray
    predecessors: jnp.ndarray
    priority: jnp.ndarray
    work: jnp.ndarray


def ready_tasks(done_tasks_mask: jnp.ndarray, tasks: TaskArrays | jnp.ndarray) -> jnp.ndarray:
    """bool [..., T]: tasks not done whose predecessors are all done. Pure, jit- and vmap-able.

    ``tasks`` is a :class:`TaskArrays` or its ``predecessors`` matrix [T, T]; leading batch dims of
    ``done_tasks_mask`` broadcast.
    """
    pred = tasks.predecessors if isinstance(tasks, TaskArrays) else tasks
    done = jnp.asarray(done_tasks_mask, bool)
    preds_done = jnp.all(~pred | done[..., None, :], axis=-1)
    return preds_done & ~done


def make_task_graph(name: str = "complex", edges: tuple[tuple[str, str], ...] | None = None) -> TaskGraph:
    """The study's tasks of scenario ``name``, with the default DAG restricted to them (or ``edges``)."""
    if name not in SCENARIO_TASKS:
        raise ValueError(f"unknown task scenario {name!r}; valid names: {sorted(SCENARIO_TASKS)}")
    full = TaskGraph(tuple(STUDY_DURATIONS), tuple(STUDY_DURATIONS.values()), DEFAULT_EDGES)
    sub = full.subgraph(SCENARIO_TASKS[name])
    if edges is not None:
        sub = TaskGraph(sub.names, sub.durations, edges)
    return sub


def _find_cycle(names: tuple[str, ...], edges: tuple[tuple[str, str], ...]) -> list[str] | None:
    """A cycle as a closed list of names (first == last), or None. Iterative DFS with colours."""
    succ: dict[str, list[str]] = {n: [] for n in names}
    for a, b in edges:
        succ[a].append(b)
    colour = dict.fromkeys(names, 0)  # 0 new, 1 on stack, 2 finished
    for root in names:
        if colour[root]:
            continue
        stack: list[tuple[str, int]] = [(root, 0)]
        path: list[str] = [root]
        colour[root] = 1
        while stack:
            node, i = stack[-1]
            if i < len(succ[node]):
                stack[-1] = (node, i + 1)
                nxt = succ[node][i]
                if colour[nxt] == 1:
                    return path[path.index(nxt) :] + [nxt]
                if colour[nxt] == 0:
                    colour[nxt] = 1
                    stack.append((nxt, 0))
                    path.append(nxt)
            else:
                colour[node] = 2
                stack.pop()
                path.pop()
    return None
