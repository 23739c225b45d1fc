"""Scene configuration: arm types, mounts, obstacles, physics options and the named scenarios.

Layout (world z up, floor at z = 0): a *casing* (a vertical capsule: a cylinder with domed ends, like a
pressure vessel or an engine nacelle) stands on the origin; K *target* sites sit on its cylindrical
side, ``target_offset`` outside the surface. Arms stand on fixed mounts (:class:`Mount`: azimuth,
radius, height, inward tilt) around it; mounts above the floor stand on pedestals. Static *obstacles*
(posts and a pipe by default) crowd the ring between the arms and the casing; with ``obstacle_shift >
0`` they are mocap bodies, so that every environment of a batch can hold them elsewhere (the env's
``obstacle_jitter``).

Two arm types (heterogeneous agents): ``reacher``, 8 links x 8.5 cm (0.68 m reach), 2 sections, slow
(servo time constant ~0.13 s, command rate 1.5 rad/s), mounted low and far out; ``nimble``, 7 links x
6.2 cm (0.43 m), 3 sections, quick (~0.05 s, 3 rad/s), mounted on pedestals closer in. Every target of
the named scenarios is reachable (tip within 1 cm, unloaded commanded shape, no static geom cut) by at
least two arms (simple, medium: the two beside it; complex: 2 to 4; simple_arc: 2 to 3);
``benchmarks/env_physics_probe.py --reach`` prints the table (a local search: rerun with more
``--starts`` before calling a target unreachable).

Gravity is off by default: the arms are taken as gravity-compensated (soft arms are usually light or
buoyant; with 9.81 m/s^2 the bent reacher sags ~0.1 rad per joint at these gains, so the commanded
shape, which the safety layer predicts from, would be off by centimetres). Set ``gravity`` to study it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

SOLVER_LOOPS = ("unrolled", "unrolled_all", "while", "exact")  # how .physics.step runs the constraint solver
MASS_OPS = ("auto", "mjx", "unrolled", "unrolled_barrier")  # MJX's sparse M routines (.mass_matrix)
SCATTERS = ("mjx", "gather")  # MJX's static-index scatters, or gathers (.static_scatters)
TREE_SCANS = ("mjx", "barrier")  # MJX's body-tree scans as they are, or with a barrier after each level
# the point Jacobians of contact rows and applied body forces: MJX's tree scans, or a static table
POINT_JACOBIANS = ("mjx", "table")


@dataclass(frozen=True)
class ArmType:
    """One kind of continuum arm. Reach = n_links * link_length; speed from gains and ``max_bend_rate``."""

    name: str
    n_links: int
    link_length: float  # m
    link_radius: float  # m
    n_sections: int
    max_bend: float  # rad: limit of |total bend| of one section about each axis
    max_bend_rate: float  # rad/s: limit the env puts on the change of a section command (speed)
    kp: float = 8.0  # servo stiffness per joint, N m / rad
    joint_stiffness: float = 2.0  # passive backbone stiffness per joint, N m / rad
    joint_damping: float = 1.0  # N m s / rad
    armature: float = 0.01  # kg m^2 per joint
    density: float = 500.0  # kg / m^3 (hollow soft links)
    rgba: tuple[float, float, float, float] = (0.9, 0.5, 0.2, 1.0)

    def __post_init__(self):
        if self.n_links < 1 or not 1 <= self.n_sections <= self.n_links:
            raise ValueError(f"arm type {self.name!r}: need 1 <= n_sections <= n_links")
        for k in ("link_length", "link_radius", "max_bend", "max_bend_rate", "kp", "armature", "density"):
            if getattr(self, k) <= 0:
                raise ValueError(f"arm type {self.name!r}: {k} must be positive")
        if self.joint_stiffness < 0 or self.joint_damping < 0:
            raise ValueError(f"arm type {self.name!r}: joint stiffness and damping must be >= 0")

    @property
    def reach(self) -> float:
        return self.n_links * self.link_length

    def section_links(self) -> tuple[tuple[int, ...], ...]:
        """Link indices of every section (consecutive, sizes differ by at most one)."""
        parts = np.array_split(np.arange(self.n_links), self.n_sections)
        return tuple(tuple(int(i) for i in p) for p in parts)


# Long, slow, two sections; short, quick, three sections (heterogeneous agents).
REACHER = ArmType("reacher", n_links=8, link_length=0.085, link_radius=0.018, n_sections=2, max_bend=2.0,
                  max_bend_rate=1.5, kp=10.0, joint_stiffness=2.0, joint_damping=1.5, armature=0.01,
                  rgba=(0.90, 0.45, 0.15, 1.0))  # fmt: skip
NIMBLE = ArmType("nimble", n_links=7, link_length=0.062, link_radius=0.014, n_sections=3, max_bend=1.8,
                 max_bend_rate=3.0, kp=6.0, joint_stiffness=1.0, joint_damping=0.35, armature=0.003,
                 rgba=(0.15, 0.55, 0.90, 1.0))  # fmt: skip
ARM_TYPES = {a.name: a for a in (REACHER, NIMBLE)}


@dataclass(frozen=True)
class Mount:
    """Where an arm stands: azimuth (rad) and radius (m) around the casing axis, base height, inward tilt."""

    azimuth: float
    radius: float
    height: float
    tilt: float = 0.3


@dataclass(frozen=True)
class Obstacle:
    """A static collision geom: ``kind`` in capsule | sphere | box | cylinder, MJCF ``size``, pose.

    ``axis`` is the direction of the geom's local z (a capsule's or cylinder's axis; MJCF ``zaxis``).
    """

    kind: str
    pos: tuple[float, float, float]
    size: tuple[float, ...]
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)

    def __post_init__(self):
        if self.kind not in ("capsule", "sphere", "box", "cylinder"):
            raise ValueError(f"obstacle kind {self.kind!r} not in capsule | sphere | box | cylinder")


@dataclass(frozen=True)
class SceneConfig:
    arm_types: tuple[ArmType, ...]
    mounts: tuple[Mount, ...]
    targets: tuple[tuple[float, float], ...]  # (azimuth rad, height m) on the casing's cylindrical side
    obstacles: tuple[Obstacle, ...] = ()
    casing_radius: float = 0.2
    casing_half_height: float = 0.2  # of the cylindrical part
    casing_center_z: float = 0.4
    target_offset: float = 0.02  # targets sit this far outside the casing surface
    # physics
    timestep: float = 0.01
    substeps: int = 5  # physics steps per control step
    integrator: str = "Euler"
    solver: str = "CG"  # see the module doc of .scene for the measurements behind CG-3
    iterations: int = 3
    ls_iterations: int = 4
    # "exact" (default): the frictionless contact problem solved exactly in contact space, no iterations
    # (.contact_solver); "unrolled": MJX's CG with its iterations traced in straight-line code instead of
    # MJX's while loop, the same computation, 1.6x stock on an H100 (.physics module doc); "unrolled_all":
    # the line search's trips too; "while": stock mjx.step. iterations bounds CG's iterations or, with
    # "exact", the active-set passes.
    solver_loop: str = "exact"
    # MJX's sparse factor / solve / multiply by M: "unrolled" writes them out per environment (the same
    # arithmetic; 1.4x the physics steps/s on an H100 with "exact", slower to compile and, on a CPU, to
    # run), "mjx" keeps MJX's scatters, "auto" (default): "unrolled_barrier" on a GPU, "mjx" otherwise;
    # "unrolled_barrier": "unrolled" with each routine's per-tree results materialised before they are
    # put back in MJX's order (.mass_matrix; 1.2x "unrolled" on an H200, simple and complex, session 32)
    mass_ops: str = "auto"
    # MJX's scatters with indices fixed by the model (tree scans' child-to-parent sums, hinge quaternions,
    # M's armature): "mjx" (default) keeps MJX's scatters; "gather" writes them as gathers (.static_scatters;
    # the same terms), measured slower on an H200 (2.84M against 3.02M physics steps/s, simple) and on a
    # CPU (benchmarks/RESULTS.md, sessions 28-29), kept for the record and for other GPUs
    scatters: str = "mjx"
    # MJX's body-tree scans (kinematics, com_pos, crb, com_vel, rne): "mjx" (default) as they are;
    # "barrier" fences their inputs and each tree level with an optimization_barrier (.physics; the same
    # arithmetic), so that no fusion recomputes a body's ancestors (session 31's profile: a
    # 1,048-instruction com_vel fusion writing the reassembled [60, B] output); levels only: 1.03x on
    # one H100 (session 33), not the default
    tree_scans: str = "mjx"
    # the point Jacobians of MJX's frictionless contact rows and applied body forces: "table" (default)
    # from a static moving-DoF table, the contacts' normal row alone (.point_jacobians; the same values
    # to float rounding; simple: 1.19x on one H200, and on the 2-core CPU 1.14x and 1.75x in two noisy
    # runs with 12-19% less compile time, session 33); "mjx" as MJX has them (a tree scan per point for
    # the DoFs that move its body, full [nv, 3] Jacobians, the whole contact frame applied)
    point_jacobians: str = "table"
    jacobian: str = "auto"  # dense | sparse | auto (MJX: sparse when nv >= 60)
    eulerdamp: bool = True  # implicit joint damping in Euler (one more factorization of M per step)
    gravity: float = 0.0  # m/s^2; arms are taken as gravity-compensated (see module doc)
    arm_obstacle_contacts: bool = True
    floor_contacts: bool = False  # plane pairs skip MJX's broadphase: N * S extra pairs when on
    contact_condim: int = 1
    max_contact_points: int | None = None  # None: 2 per arm (deepest kept)
    max_geom_pairs: int | None = None  # None: no broadphase cull (see scene module doc)
    # m: the farthest any obstacle may be moved from its nominal position at run time (the env's
    # obstacle_jitter). > 0 makes every obstacle a mocap body (position in the per-environment data) and
    # widens the obstacles' contact exclusions by it; 0 (default): obstacles are fixed world geoms.
    obstacle_shift: float = 0.0
    name: str = "custom"

    def __post_init__(self):
        if len(self.arm_types) != len(self.mounts) or not self.arm_types:
            raise ValueError(f"{len(self.arm_types)} arm types but {len(self.mounts)} mounts")
        if not self.targets:
            raise ValueError("a scene needs at least one target")
        for _, h in self.targets:
            if abs(h - self.casing_center_z) > self.casing_half_height:
                raise ValueError(f"target height {h} is off the casing's cylindrical side")
        if self.substeps < 1 or self.timestep <= 0:
            raise ValueError("timestep must be positive and substeps >= 1")
        if self.solver_loop not in SOLVER_LOOPS:
            names = ", ".join(f"'{n}'" for n in SOLVER_LOOPS[:-1]) + f" or '{SOLVER_LOOPS[-1]}'"
            raise ValueError(f"solver_loop must be {names}, got {self.solver_loop!r}")
        if self.solver_loop == "exact" and self.contact_condim != 1:
            raise ValueError(
                "solver_loop='exact' solves frictionless contacts only (contact_condim 1), got "
                f"contact_condim {self.contact_condim}: use solver_loop='unrolled'"
            )
        if self.mass_ops not in MASS_OPS:
            raise ValueError(f"mass_ops must be one of {MASS_OPS}, got {self.mass_ops!r}")
        if self.scatters not in SCATTERS:
            raise ValueError(f"scatters must be one of {SCATTERS}, got {self.scatters!r}")
        if self.tree_scans not in TREE_SCANS:
            raise ValueError(f"tree_scans must be one of {TREE_SCANS}, got {self.tree_scans!r}")
        if self.point_jacobians not in POINT_JACOBIANS:
            raise ValueError(
                f"point_jacobians must be one of {POINT_JACOBIANS}, got {self.point_jacobians!r}"
            )
        if not (isinstance(self.obstacle_shift, int | float) and 0 <= self.obstacle_shift < math.inf):
            raise ValueError(f"obstacle_shift must be a finite number >= 0, got {self.obstacle_shift!r}")

    @property
    def num_arms(self) -> int:
        return len(self.arm_types)

    @property
    def num_targets(self) -> int:
        return len(self.targets)

    @property
    def control_dt(self) -> float:
        return self.timestep * self.substeps

    def contact_bounds(self) -> tuple[int, int]:
        """(max_contact_points, max_geom_pairs) for MJX's custom numerics; -1 means unbounded."""
        mcp = self.max_contact_points if self.max_contact_points is not None else 2 * self.num_arms
        mgp = self.max_geom_pairs if self.max_geom_pairs is not None else -1
        return mcp, mgp

    def mount_frame(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Base point [3] and rotation [3, 3]: columns x inward, y = z x x (clockwise), z along the arm."""
        mnt = self.mounts[i]
        radial = np.array([math.cos(mnt.azimuth), math.sin(mnt.azimuth), 0.0])
        up = np.array([0.0, 0.0, 1.0])
        z = math.cos(mnt.tilt) * up - math.sin(mnt.tilt) * radial
        x = -math.cos(mnt.tilt) * radial - math.sin(mnt.tilt) * up
        return radial * mnt.radius + up * mnt.height, np.stack([x, np.cross(z, x), z], axis=1)

    def target_positions(self) -> np.ndarray:
        r = self.casing_radius + self.target_offset
        return np.array([[r * math.cos(a), r * math.sin(a), h] for a, h in self.targets])


# --------------------------------------------------------------------------- named scenarios
_SCENARIOS = {
    # arm type pattern, number of targets, number of posts
    "simple": (("reacher", "nimble") * 2, 4, 2),
    "medium": (("reacher", "nimble") * 3, 6, 3),
    "complex": (("reacher", "nimble") * 5, 8, 5),
}
STUDY_SCENARIOS = tuple(_SCENARIOS)  # the study's three worlds
# simple_arc: simple's arms, targets and tasks on one side of the casing (overlapping reach)
SCENARIO_NAMES = (*STUDY_SCENARIOS, "simple_arc", "tiny")
_MOUNT = {"reacher": (0.62, 0.05, 0.35), "nimble": (0.46, 0.28, 0.3)}  # radius, height, tilt


def make_scene_config(name: str, **overrides) -> SceneConfig:
    """The named scenario (``simple``: 4 arms / 4 targets, ``medium``: 6 / 6, ``complex``: 10 / 8;
    ``simple_arc``: 4 / 4 with overlapping reach, :func:`_simple_arc_scene`; ``tiny``: 2 / 2, the
    test world of :func:`_tiny_scene`).

    Arms alternate reacher / nimble on evenly spaced azimuths; targets sit between neighbouring arms at
    alternating heights; vertical posts stand in every other gap between arms (radius 0.36) and a
    horizontal pipe crosses the gap between arms 0 and 1. ``overrides`` replace any
    :class:`SceneConfig` field.
    """
    if name not in SCENARIO_NAMES:
        raise ValueError(f"unknown scenario {name!r}; valid names: {list(SCENARIO_NAMES)}")
    if name == "tiny":
        return replace(_tiny_scene(), **overrides)
    if name == "simple_arc":
        return replace(_simple_arc_scene(), **overrides)
    pattern, k, n_posts = _SCENARIOS[name]
    n = len(pattern)
    arm_types = tuple(ARM_TYPES[p] for p in pattern)
    mounts = tuple(Mount(2 * math.pi * i / n, *_MOUNT[p]) for i, p in enumerate(pattern))
    targets = tuple((2 * math.pi * (j + 0.5) / k, (0.3, 0.45)[j % 2]) for j in range(k))
    obstacles = []
    for j in range(n_posts):
        az = 2 * math.pi * (2 * j + 0.5) / n
        obstacles.append(Obstacle("capsule", (0.36 * math.cos(az), 0.36 * math.sin(az), 0.25), (0.025, 0.25)))
    az, r = math.pi / n, 0.29  # a pipe: a horizontal chord at z = 0.5 across the gap of arms 0 and 1
    half = 0.6 * r * math.tan(math.pi / n)
    obstacles.append(
        Obstacle(
            "capsule",
            (r * math.cos(az), r * math.sin(az), 0.5),
            (0.03, half),
            (-math.sin(az), math.cos(az), 0.0),
        )
    )
    cfg = SceneConfig(arm_types, mounts, targets, tuple(obstacles), name=name)
    return replace(cfg, **overrides)


def _simple_arc_scene() -> SceneConfig:
    """``simple_arc``: ``simple``'s four arms and four targets packed on one side of the casing.

    Why it exists: in ``simple`` every target is in reach of only the two arms beside it, so every
    feasible assignment keeps the arms' ring order and nothing a coordinator or policy decides can
    entangle them (Ent.(%) is 0 for every learner there; experiments/README.md). Here the arm bases
    stand 45 degrees apart (-67.5 to 67.5, same types, radii, heights and tilts as ``simple``) and the
    targets sit at -45, -15, 15 and 45 degrees (heights alternating as in ``simple``), so the middle
    arms reach three or four targets and an arm can be sent past its neighbour (arms per target 3, 3,
    3, 2 in ``env.reachable`` and in unloaded IK: ``experiments/layout_probe.py``). Posts stand in the
    first and last gap; no pipe. Not one of the study's scenes: it is the 4-arm world in which
    "lower entanglement on simple" can be measured at all.
    """
    base = make_scene_config("simple")
    arm_deg = (-67.5, -22.5, 22.5, 67.5)
    mounts = tuple(
        Mount(math.radians(a), *_MOUNT[t.name]) for a, t in zip(arm_deg, base.arm_types, strict=True)
    )
    targets = tuple((math.radians(a), h) for a, h in ((-45, 0.3), (-15, 0.45), (15, 0.3), (45, 0.45)))
    posts = []
    for j in (0, 2):
        az = math.radians((arm_deg[j] + arm_deg[j + 1]) / 2)
        posts.append(Obstacle("capsule", (0.36 * math.cos(az), 0.36 * math.sin(az), 0.25), (0.025, 0.25)))
    return replace(base, mounts=mounts, targets=targets, obstacles=tuple(posts), name="simple_arc")


def _tiny_scene() -> SceneConfig:
    """``tiny``: two short arms side by side, for the CPU tests and smoke runs; not a study scenario.

    Why it exists: MJX traces an arm's body chain one level per link, so a training program's compile
    time grows with link depth; the CPU suite's end-to-end runs compile several. Here a reacher and a
    nimble arm keep their reach and speed but have 4 links and 1 section each (2 commands), stand
    10 degrees apart at the same radius (bases 9.6 cm apart, both leaning in), and each has one target
    on the far side of the other, so that reaching crosses the arms: under the exploration noise of a
    fresh policy the safety layer acts (about 6% of arm-steps in 48-step random rollouts at a quarter
    of the full command rate), and nothing touches at rest. No posts or pipe; arm-static contacts off
    (the arms may pass through the casing). Each target lies on a tip position of its arm's
    constant-curvature section (within 3 mm of the target surface).
    """
    short = lambda a: replace(a, n_links=4, link_length=a.reach / 4, n_sections=1)  # noqa: E731
    az = math.radians(5.0)
    return SceneConfig(
        arm_types=(short(REACHER), short(NIMBLE)),
        mounts=(Mount(az, 0.55, 0.1, 0.3), Mount(-az, 0.55, 0.1, 0.3)),
        # reacher (at +5 deg) -> -63.5 deg, nimble (at -5 deg) -> +15.8 deg
        targets=((math.radians(-63.5), 0.505), (math.radians(15.8), 0.305)),
        arm_obstacle_contacts=False,
        name="tiny",
    )
