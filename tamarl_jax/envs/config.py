"""Environment configuration: one frozen, hashable dataclass (static under ``jit``) and its validator.

    cfg = make_env_config("simple")                                  # a named scenario
    cfg = make_env_config("complex", coordinator="topology", safety="active", steps_per_time_unit=2)
    cfg = make_env_config(cfg, obs_noise=0.01)                       # override an existing config

Overrides are :class:`EnvConfig` fields. Three accept shorthands: ``scene`` a :class:`SceneConfig` or a
dict of its fields (applied to the scenario's scene), ``tasks`` a :class:`TaskGraph` or a task-scenario
name, ``safety`` a :class:`SafetyConfig`, a dict of its fields or just its mode (``"off"``,
``"monitor"``, ``"active"``). Every error is a ``ValueError`` naming the field and the valid choices.
``obstacle_jitter > 0`` raises the scene's ``obstacle_shift`` to at least ``OBSTACLE_CLIP *
obstacle_jitter`` (the obstacles become mocap bodies, see :mod:`.scene`).

Rewards (see :mod:`.rewards` for the exact terms): ``reward_*`` coefficients are added, ``penalty_*``
coefficients subtracted; all must be >= 0. Entanglement *thresholds* define the per-step
``entangled`` metric (the study's Ent.(%)); the penalty *dead zones* keep the continuous penalty from
punishing the small linking and writhe that open, untangled arms always have.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from tamarl_jax.envs.safety import SafetyConfig
from tamarl_jax.envs.scene_config import SCENARIO_NAMES, SceneConfig, make_scene_config
from tamarl_jax.envs.tasks import SCENARIO_TASKS, TaskGraph, make_task_graph

COORDINATORS = ("greedy", "topology", "learned")
LEARNED_CONFLICTS = ("index", "nearest", "continuity")
OBSTACLE_CLIP = 4.0  # default scene.obstacle_shift in units of obstacle_jitter (|offset| > 4 std: 0.1%)


@dataclass(frozen=True)
class EnvConfig:
    """Everything that defines one environment. Build it with :func:`make_env_config` (validated)."""

    scenario: str
    scene: SceneConfig
    tasks: TaskGraph
    task_targets: tuple[int, ...]  # target index (scene.targets) of every task; default task i -> target i
    # ----------------------------------------------------------------- time and tasks
    steps_per_time_unit: int = 4  # control steps per study time unit (control step = scene.control_dt)
    tip_tolerance: float = 0.03  # m: a process advances while its arm's tip is this close to the target
    max_steps: int = 400  # episode length in control steps (time limit -> truncated)
    reach_margin: float = 0.97  # arm i may take target k only if |target - base| <= margin * reach
    coordinator: str = "greedy"  # "greedy" | "topology" | "learned" (see .coordinator)
    # Learned-assignment conflicts (several free arms choose one ready process): "index" gives it to the
    # first in arm_priority (None: arm index), "nearest" to the arm whose tip is nearest its target,
    # "continuity" to the arm that completed the task's previous process, else as "index".
    # Why several (experiments/README.md): "index" traps a scripted policy on simple (3 of 4 tasks, 4 of 4
    # with "nearest"), but its fixed pairing of arms and tasks learned faster in a short CPU run;
    # "continuity" keeps the pairing and lets the arm already at a task's target finish it.
    learned_conflicts: str = "index"
    arm_priority: tuple[int, ...] | None = None  # the "index" rule's order (None: 0..N-1)
    # Stall release (0 = off, the default): an assigned arm whose process has not advanced for this many
    # control steps in a row is freed, its process ready again (progress kept), and it may not retake
    # that task for as many steps (.coordinator.release_stalled). Travel to the target counts as a stall,
    # so the limit must exceed the time an arm needs to get there.
    stall_release_steps: int = 0
    # ----------------------------------------------------------------- rewards (per agent, see .rewards)
    reward_progress: float = 10.0  # per metre of decrease of the tip-to-assigned-target distance
    # Precision shaping (0 = off): reward_precision * the step's increase of exp(-d / precision_scale),
    # d the tip-to-assigned-target distance: the linear progress term pays 0.47 for closing the last 4.7 cm
    # to the 3 cm tolerance, which trained arms failed to close (experiments/README.md); this pays most there.
    # Default 5 (with rate commands): TA-MAPPO on simple from 1-2 of 4 tasks to 94% and 100% success in two
    # one-seed CPU runs, 2.7 tasks (11% success, rising) over 3 seeds at 287k steps (experiments/README.md)
    reward_precision: float = 5.0
    precision_scale: float = 0.03  # m
    reward_process: float = 1.0  # to the arm that completes a process
    reward_task: float = 5.0  # to the arm that completes a task's last process
    reward_success: float = 10.0  # shared, once, when every task is done
    penalty_linking: float = 1.0  # per unit of |Lk| above linking_deadzone, summed over partner arms
    penalty_writhe: float = 1.0  # per unit of |writhe| above writhe_deadzone
    penalty_braid: float = 0.5  # shared, per letter the reduced braid word grew this step
    penalty_collision: float = 1.0  # per arm in collision (arm-arm, self or static) per step
    penalty_idle: float = 0.05  # per idle arm-step (see .rewards for "idle")
    penalty_intervention: float = 0.1  # per arm whose command the safety layer replaced
    penalize_monitor_interventions: bool = False  # also charge would-be interventions in monitor mode
    linking_deadzone: float = 0.1
    writhe_deadzone: float = 0.2
    # ----------------------------------------------------------------- entanglement and collisions
    # Entangled if some pair has |Lk| above linking_threshold, or some arm |writhe| above writhe_threshold,
    # or the reduced braid word is longer than braid_threshold letters. None (default): the safety layer's
    # bound (max_abs_linking, max_abs_writhe, max_braid_length), so Ent.(%) measures what it enforces.
    linking_threshold: float | None = None
    writhe_threshold: float | None = None
    braid_threshold: int | None = None
    collision_margin: float = 0.0  # m: arm-arm (and self) collision when surface clearance < margin
    penetration_tolerance: float = 0.002  # m: arm-static collision when a contact penetrates deeper
    braid_capacity: int = 64  # letter slots of the braid word (overflow is flagged, sticky)
    braid_axis_angle: float = -math.pi / 20  # projection axis of the tips' braid (generic for the rings)
    # ----------------------------------------------------------------- safety layer
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    # ----------------------------------------------------------------- randomisation hooks (0 = off)
    target_jitter: float = 0.0  # m: std of a per-episode Gaussian offset of every target position
    # m: std (per axis) of a per-episode Gaussian offset of every static obstacle's position, its length
    # clipped to scene.obstacle_shift (raised to at least OBSTACLE_CLIP * obstacle_jitter: mocap bodies)
    obstacle_jitter: float = 0.0
    obs_noise: float = 0.0  # std of Gaussian noise on the continuous observation entries (not the critic's)
    # Frame of the observation's tip and target_rel blocks: "world", or "mount" (the arm's own mount
    # frame, tip relative to its base): the same reaching motion then reads the same for every arm of a
    # type, so a shared actor need not learn one inverse kinematics per mount (the global state's
    # shared part stays in world)
    obs_frame: str = "world"
    # What an action's commands mean. "absolute": the wanted section bend, x bend limit, approached
    # at the arm's max_bend_rate. "rate" (default): the change of the section bend this step, x
    # max_bend_rate x control_dt (the applied commands integrate it, clipped to the bend limit). Why:
    # in "absolute" mode a Gaussian policy's noise (0.6 x limit at init) is 16x the reacher's per-step
    # rate, so the rate limit saturates: the arm follows sign(want - prev), and neither the noise's
    # std nor a small shift of the mean changes where it goes by much. With "rate", precision shaping and
    # a lower initial std, TA-MAPPO learned simple far faster on CPU (experiments/README.md, session 10)
    command_mode: str = "rate"
    fault_prob: float = 0.0  # per arm and episode: probability of an actuator fault
    # A faulty arm's commands are scaled by this ("rate" mode: its per-step changes, a slower arm)
    fault_gain: float = 0.5
    # ----------------------------------------------------------------- reset cache and numerics
    num_initial_states: int = 64  # cached initial states that resets draw from
    init_bend: float = 0.1  # initial section commands ~ U(-init_bend, init_bend) * bend limit
    init_settle_steps: int = 50  # physics steps (C engine) that settle each cached state
    seed: int = 0  # host-side seed of the reset cache
    refresh_kinematics: bool = False  # mjx.kinematics after the substeps (see env module doc)
    # passed to topology_features, in the env's pass and the safety layer's prediction alike: "auto" is the
    # Pallas kernel on a GPU (2x the XLA pass for 10 arms, benchmarks/RESULTS.md) and XLA elsewhere
    topology_impl: str = "auto"
    debug: bool = False  # report non-finite observations from inside jit (jax.debug.callback)

    @property
    def num_arms(self) -> int:
        return self.scene.num_arms

    @property
    def num_tasks(self) -> int:
        return self.tasks.num_tasks

    @property
    def entanglement_thresholds(self) -> tuple[float, float, int]:
        """(|Lk|, |writhe|, reduced braid length) bounds of the ``entangled`` flag (None: the safety's)."""
        sf = self.safety
        lk = sf.max_abs_linking if self.linking_threshold is None else self.linking_threshold
        wr = sf.max_abs_writhe if self.writhe_threshold is None else self.writhe_threshold
        br = sf.max_braid_length if self.braid_threshold is None else self.braid_threshold
        return float(lk), float(wr), int(br)


_COEFS = tuple(f.name for f in dataclasses.fields(EnvConfig) if f.name.startswith(("reward_", "penalty_")))
_POSITIVE = ("tip_tolerance", "reach_margin", "fault_gain", "precision_scale")
_OPTIONAL_POSITIVE = ("linking_threshold", "writhe_threshold")
_NONNEG = ("linking_deadzone", "writhe_deadzone", "collision_margin", "penetration_tolerance",
           "target_jitter", "obstacle_jitter", "obs_noise", "init_bend")  # fmt: skip
_POS_INT = ("steps_per_time_unit", "max_steps", "braid_capacity", "num_initial_states")
_NONNEG_INT = ("init_settle_steps", "seed", "stall_release_steps")
_BOOL = ("penalize_monitor_interventions", "refresh_kinematics", "debug")
_FIELDS = tuple(f.name for f in dataclasses.fields(EnvConfig))


def default_max_steps(tasks: TaskGraph, num_arms: int, steps_per_time_unit: int) -> int:
    """3 x the makespan lower bound (in control steps) + 100 steps of travel: simple 400 at 4 steps/unit."""
    return 3 * tasks.makespan_lower_bound(num_arms) * steps_per_time_unit + 100


def make_env_config(scenario: str | EnvConfig = "simple", **overrides) -> EnvConfig:
    """A validated :class:`EnvConfig`: a named scenario (or an existing config) with ``overrides``."""
    unknown = sorted(set(overrides) - set(_FIELDS))
    if unknown:
        raise ValueError(f"unknown EnvConfig field(s) {unknown}; valid fields: {list(_FIELDS)}")
    if isinstance(scenario, EnvConfig):
        base = scenario
    elif isinstance(scenario, str):
        if scenario not in SCENARIO_NAMES:
            raise ValueError(f"unknown scenario {scenario!r}; valid names: {list(SCENARIO_NAMES)}")
        base = None
    else:
        raise ValueError(f"scenario must be a name {list(SCENARIO_NAMES)} or an EnvConfig, got {scenario!r}")

    name = base.scenario if base else scenario
    scene = overrides.pop("scene", None)
    if scene is None or isinstance(scene, dict):
        scene = _scene(base.scene if base else make_scene_config(name), scene or {})
    if not isinstance(scene, SceneConfig):
        raise ValueError(f"scene must be a SceneConfig or a dict of its fields, got {type(scene).__name__}")

    tasks = overrides.pop("tasks", base.tasks if base else name)
    if isinstance(tasks, str):
        if tasks not in SCENARIO_TASKS:
            raise ValueError(f"unknown task scenario {tasks!r}; valid names: {sorted(SCENARIO_TASKS)}")
        tasks = make_task_graph(tasks)
    if not isinstance(tasks, TaskGraph):
        raise ValueError(f"tasks must be a TaskGraph or a task-scenario name, got {type(tasks).__name__}")

    safety = overrides.pop("safety", base.safety if base else SafetyConfig())
    if isinstance(safety, str):
        safety = dataclasses.replace(base.safety if base else SafetyConfig(), mode=safety)
    elif isinstance(safety, dict):
        safety = dataclasses.replace(base.safety if base else SafetyConfig(), **safety)
    if not isinstance(safety, SafetyConfig):
        raise ValueError(f"safety must be a SafetyConfig, a dict or a mode string, got {safety!r}")

    if base is not None:
        keep_targets = base.task_targets if tasks.num_tasks == base.num_tasks else None
        cfg = dataclasses.replace(base, scene=scene, tasks=tasks, safety=safety)
        targets = overrides.pop("task_targets", keep_targets)
    else:
        targets = overrides.pop("task_targets", None)
        cfg = EnvConfig(scenario=name, scene=scene, tasks=tasks, task_targets=(), safety=safety)
    if targets is None:
        if tasks.num_tasks > scene.num_targets:
            raise ValueError(
                f"task graph has {tasks.num_tasks} tasks but the scene only {scene.num_targets} targets; "
                "add targets or pass task_targets"
            )
        targets = tuple(range(tasks.num_tasks))
    max_steps = overrides.pop("max_steps", None)
    if max_steps is None and base is not None and base.max_steps != _auto_steps(base):
        max_steps = base.max_steps  # an explicit length is kept; an automatic one follows the new config
    cfg = dataclasses.replace(cfg, task_targets=tuple(targets), **overrides)
    if max_steps is None:
        _int(cfg, "steps_per_time_unit", 1)
        max_steps = _auto_steps(cfg)
    cfg = dataclasses.replace(cfg, max_steps=max_steps)
    # One projection axis for the env's braid word and the safety layer's predicted letters.
    cfg = dataclasses.replace(
        cfg, safety=dataclasses.replace(cfg.safety, braid_axis_angle=cfg.braid_axis_angle)
    )
    validate(cfg)
    shift = OBSTACLE_CLIP * cfg.obstacle_jitter
    if cfg.scene.obstacle_shift < shift:  # jittered obstacles are mocap bodies, and exclusions widen
        cfg = dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, obstacle_shift=shift))
    return cfg


def _scene(base: SceneConfig, overrides: dict) -> SceneConfig:
    try:
        return dataclasses.replace(base, **overrides)
    except TypeError as e:
        fields = [f.name for f in dataclasses.fields(SceneConfig)]
        raise ValueError(
            f"bad scene override {sorted(overrides)}: {e}; SceneConfig fields: {fields}"
        ) from None


def _auto_steps(cfg: EnvConfig) -> int:
    return default_max_steps(cfg.tasks, cfg.scene.num_arms, cfg.steps_per_time_unit)


def _int(cfg: EnvConfig, k: str, lo: int) -> int:
    v = getattr(cfg, k)
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise ValueError(f"{k} must be an integer >= {lo}, got {v!r}")
    return v


def validate(cfg: EnvConfig) -> None:
    """Raise ``ValueError`` on the first inconsistent or out-of-range field."""
    n, k, t = cfg.scene.num_arms, cfg.scene.num_targets, cfg.tasks.num_tasks
    if len(cfg.task_targets) != t:
        raise ValueError(f"task_targets has {len(cfg.task_targets)} entries but the task graph {t} tasks")
    for j in cfg.task_targets:
        if isinstance(j, bool) or not isinstance(j, int) or not 0 <= j < k:
            raise ValueError(f"task_targets entry {j!r} is not a target index in [0, {k})")
    if len(set(cfg.task_targets)) != t:
        raise ValueError(f"task_targets {cfg.task_targets} repeat a target: one task per target")
    if cfg.arm_priority is not None:
        if len(cfg.arm_priority) != n:
            raise ValueError(f"arm_priority has {len(cfg.arm_priority)} entries but the scene {n} arms")
        if sorted(cfg.arm_priority) != list(range(n)):
            raise ValueError(f"arm_priority must be a permutation of range({n}), got {cfg.arm_priority}")
    if cfg.safety.min_concurrent > n:
        raise ValueError(
            f"safety.min_concurrent={cfg.safety.min_concurrent} is more than the scene's {n} arms"
        )
    if cfg.learned_conflicts not in LEARNED_CONFLICTS:
        raise ValueError(
            f"learned_conflicts must be one of {LEARNED_CONFLICTS}, got {cfg.learned_conflicts!r}"
        )
    if cfg.coordinator not in COORDINATORS:
        raise ValueError(f"coordinator must be one of {COORDINATORS}, got {cfg.coordinator!r}")
    for name in _COEFS:
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
            raise ValueError(f"{name} must be a finite number >= 0 (penalties are subtracted), got {v!r}")
    for name in _POSITIVE + _NONNEG:
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ValueError(f"{name} must be a finite number, got {v!r}")
        if v < 0 or (v == 0 and name in _POSITIVE):
            raise ValueError(f"{name} must be {'positive' if name in _POSITIVE else '>= 0'}, got {v}")
    for name in _OPTIONAL_POSITIVE:
        v = getattr(cfg, name)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int | float) or not v > 0):
            raise ValueError(
                f"{name} must be None (the safety layer's bound) or a positive number, got {v!r}"
            )
    if cfg.braid_threshold is not None:
        _int(cfg, "braid_threshold", 0)
    for name in _POS_INT:
        _int(cfg, name, 1)
    for name in _NONNEG_INT:
        _int(cfg, name, 0)
    for name in _BOOL:
        if not isinstance(getattr(cfg, name), bool):
            raise ValueError(f"{name} must be a bool, got {getattr(cfg, name)!r}")
    if not 0.0 <= cfg.fault_prob <= 1.0:
        raise ValueError(f"fault_prob must be in [0, 1], got {cfg.fault_prob}")
    if cfg.reach_margin > 1.0:
        raise ValueError(f"reach_margin must be in (0, 1], got {cfg.reach_margin}")
    if cfg.init_bend > 1.0:
        raise ValueError(f"init_bend is a fraction of the bend limit, in [0, 1], got {cfg.init_bend}")
    if not math.isfinite(cfg.braid_axis_angle):
        raise ValueError(f"braid_axis_angle must be finite, got {cfg.braid_axis_angle}")
    if cfg.command_mode not in ("absolute", "rate"):
        raise ValueError(f"command_mode must be 'absolute' or 'rate', got {cfg.command_mode!r}")
    if cfg.obs_frame not in ("world", "mount"):
        raise ValueError(f"obs_frame must be 'world' or 'mount', got {cfg.obs_frame!r}")
    if cfg.topology_impl not in ("auto", "xla", "kernel", "interpret"):
        raise ValueError(f"topology_impl must be auto | xla | kernel | interpret, got {cfg.topology_impl!r}")
    if not isinstance(cfg.scenario, str) or not cfg.scenario:
        raise ValueError(f"scenario must be a non-empty name, got {cfg.scenario!r}")
    hash(cfg)  # static under jit: every field must be hashable


__all__ = ["COORDINATORS", "OBSTACLE_CLIP", "EnvConfig", "default_max_steps", "make_env_config", "validate"]
