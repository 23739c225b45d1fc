"""Training configuration: one typed dataclass, presets per algorithm and scenario, clear errors.

The algorithm name selects a preset (learner hyperparameters plus the environment settings the study
pairs with it: the safety layer ``active`` for topology-aware variants, ``monitor`` for baselines;
the ``learned`` coordinator where hierarchical control is on, the fixed ``greedy`` one elsewhere).
The device selects the size: a small configuration that finishes on a laptop CPU in minutes, and a
GPU-sized one. Every field can then be overridden from the command line (:mod:`.cli`).

The learner's config type follows the algorithm's family (:data:`LEARNER_CONFIGS`): MAPPO and
TA-MAPPO take a :class:`MAPPOConfig`, MASAC and TA-MASAC a :class:`MASACConfig`, MADDPG and TA-MADDPG
a :class:`MADDPGConfig`; ``TrainConfig.learner`` holds one of them, and :func:`from_dict` restores
the right one from a saved ``config.json``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import jax

from tamarl_jax.envs.config import make_env_config
from tamarl_jax.envs.safety import SafetyConfig
from tamarl_jax.envs.scene_config import SCENARIO_NAMES
from tamarl_jax.train.maddpg import MADDPGConfig
from tamarl_jax.train.mappo import MAPPOConfig
from tamarl_jax.train.masac import MASACConfig
from tamarl_jax.train.offpolicy import OffPolicyConfig

# Algorithms of the study that this codebase trains (with their learner config type), and those that
# are not built yet.
LEARNER_CONFIGS = {
    "mappo": MAPPOConfig,
    "ta_mappo": MAPPOConfig,
    "masac": MASACConfig,
    "ta_masac": MASACConfig,
    "maddpg": MADDPGConfig,
    "ta_maddpg": MADDPGConfig,
}
ALGORITHMS = tuple(LEARNER_CONFIGS)
PLANNED = {
    "happo": "not built yet",
    "facmac": "not built yet",
    "maac": "not built yet",
    "qddpg": "not built yet",
    "rrt_greedy": "not built yet",
}
SAFETY_MODES = ("off", "monitor", "active")


@dataclass(frozen=True)
class TrainConfig:
    algo: str = "ta_mappo"
    scenario: str = "simple"
    seeds: int = 3  # independent seeds trained together (vmap; sharded over devices)
    seed: int = 0  # base seed: seed k of the run uses jax.random.fold_in(key(seed), k)
    num_envs: int = 16  # parallel environments per seed (the study's "training batch" is 128)
    rollout_steps: int = 32  # control steps per environment between updates
    updates: int = 30  # updates in the whole run (rounded up to whole chunks)
    updates_per_chunk: int = 10  # updates per compiled call; logs / checkpoints / progress between
    eval_episodes: int = 16  # deterministic evaluation episodes per seed at the end
    checkpoint_every: int = 1  # chunks between checkpoints (the last chunk is always saved)
    safety: str = "monitor"  # the environment's safety mode (presets: active for TA variants)
    env: dict[str, str] = field(default_factory=dict)  # EnvConfig overrides, e.g. {"max_steps": "200"}
    # SafetyConfig fields other than the mode, e.g. {"max_concurrent": "4", "min_concurrent": "4"} (no
    # concurrency cap with 4 arms), so that the safety layer's parts can be ablated one at a time
    safety_options: dict[str, str] = field(default_factory=dict)
    learner: MAPPOConfig | MASACConfig | MADDPGConfig = field(
        default_factory=MAPPOConfig
    )  # see LEARNER_CONFIGS
    seed_devices: int | None = None  # devices the seeds are split over (None: as many as divide both)
    # Minibatch groups of the environment batch (None: the data-parallel device count). Minibatches
    # are drawn within each group, so a run with the same groups gives the same numbers on 1 or n devices.
    data_shards: int | None = None
    run_root: str = "runs"  # folder that holds the run folders <algo>-<scenario>-<time>/
    video: bool = False  # render one evaluation episode of seed 0 into the run folder
    progress: bool = True

    @property
    def num_chunks(self) -> int:
        return -(-self.updates // self.updates_per_chunk)

    @property
    def total_updates(self) -> int:
        return self.num_chunks * self.updates_per_chunk

    @property
    def env_steps_per_update(self) -> int:
        return self.num_envs * self.rollout_steps


def check_algo(algo: str) -> None:
    if algo in ALGORITHMS:
        return
    if algo in PLANNED:
        raise ValueError(
            f"algorithm {algo!r} is not available yet ({PLANNED[algo]}); available: {list(ALGORITHMS)}"
        )
    raise ValueError(
        f"unknown algorithm {algo!r}; available: {list(ALGORITHMS)} (planned: {sorted(PLANNED)})"
    )


def learner_config_type(algo: str) -> type:
    check_algo(algo)
    return LEARNER_CONFIGS[algo]


def check_scenario(scenario: str) -> None:
    if scenario not in SCENARIO_NAMES:
        raise ValueError(f"unknown scenario {scenario!r}; valid names: {list(SCENARIO_NAMES)}")


def on_gpu() -> bool:
    return jax.default_backend() in ("gpu", "cuda", "rocm")


def preset(algo: str, scenario: str = "simple", gpu: bool | None = None) -> TrainConfig:
    """The default configuration of ``algo`` on ``scenario`` for this device (or ``gpu``)."""
    check_algo(algo)
    check_scenario(scenario)
    gpu = on_gpu() if gpu is None else gpu
    ta = algo.startswith("ta_")
    switches = dict(topology=ta, dual_pool=ta, hierarchy=ta)
    cls = LEARNER_CONFIGS[algo]
    if cls is MAPPOConfig:
        # 8 minibatches (5 epochs: 40 gradient steps per update). With MAPPOConfig's default of 2, a
        # GPU update took 10 gradient steps on 65k transitions: over 6.55M steps per seed the policy
        # moved by an approximate KL of 0.002 per update and its action std stayed at 0.61
        # (benchmarks/RESULTS.md). The GPU size is the run measured there with the session-10
        # defaults: 256 envs x 32 steps x 560 updates, 4.59M steps per seed, 100% deterministic
        # success on `simple` in 3 of 3 seeds, 381 s on one H200 (evaluation included).
        learner = MAPPOConfig(**switches, minibatches=8)
        size = (
            dict(num_envs=256, rollout_steps=32, updates=560, updates_per_chunk=20, eval_episodes=64)
            if gpu
            else {}
        )
    else:
        # Off-policy: every update writes num_envs x rollout_steps transitions and takes
        # gradient_steps SGD steps. CPU: 512 transitions and 64 steps of batch 256 per update, small
        # networks (a smoke-sized run like MAPPO's). GPU: 8192 transitions and 128 steps of batch 1024
        # per update (its sizes not tuned; MASAC's learning values below measured on one).
        if gpu:
            # A checkpoint every 10 chunks: the state holds the replay memory (2.8-3.5 GB for 3 seeds
            # on `simple_arc`), and a synchronous save takes ~10 s (benchmarks/checkpoint.py, 2-core
            # host; 8-11 s per save inferred from session 25's H200 run times) against 2.1 s of compute
            # per chunk (H200, one run alone): saving every chunk spent most of a run's wall time on
            # checkpoints (benchmarks/RESULTS.md). A crash now loses at most 9 chunks (~20 s of GPU).
            size = dict(num_envs=512, rollout_steps=16, updates=300, updates_per_chunk=10, eval_episodes=256,
                        checkpoint_every=10)  # fmt: skip
            sizes = dict(network="M", batch_size=1024, gradient_steps=128, buffer_capacity=262_144,
                         critical_capacity=65_536, learning_starts=16_384)  # fmt: skip
        else:
            size = {}
            sizes = dict(network="S", batch_size=256, gradient_steps=64, buffer_capacity=16_384,
                         critical_capacity=4096, learning_starts=1024)  # fmt: skip
        if cls is MASACConfig:
            # Measured (benchmarks/RESULTS.md): with the study's learning rates (1e-4), gamma 0.99,
            # tau 0.005 and init_alpha 0.1, MASAC completed 0.65 of 4 tasks on `simple_arc` at the
            # GPU preset's 2.46M steps per seed and no episode (session 21, older physics); with
            # these values 3.79 of 4 and 84% of evaluation episodes (session 24; 3 seeds each, and
            # on the CPU 1.6-2.2 training tasks against 0-0.9, two seeds). The reasons, measured on
            # the CPU (experiments/README.md): the initial temperature keeps the policy near uniform
            # for ~7k gradient steps, and the critic's level settles on a 1/(tau (1 - gamma))
            # gradient-step scale.
            sizes |= dict(gamma=0.95, tau=0.02, actor_lr=3e-4, critic_lr=3e-4, init_alpha=0.01)
        else:
            # MADDPG: the same four values alone left it at 0.93 of 4 tasks (session 24, GPU), and
            # exploration noise 0.5 alone at 0 (CPU); together they learned 0.9-1.3 training tasks
            # per episode at 51-102k CPU steps in both seeds tried, where the preset, either change
            # alone and output_reg 0 gave 0 (noise 0.3 with the four values: 0.51; one seed each,
            # experiments/README.md, "What stops MADDPG"). On a GPU (session 25, 3 seeds, 2.46M
            # steps per seed): 3.83 of 4 tasks and 88% evaluation success, against 0.93 and 0% with
            # the four values alone (session 24).
            sizes |= dict(gamma=0.95, tau=0.02, actor_lr=3e-4, critic_lr=3e-4, exploration_noise=0.5)
        learner = cls(**switches, **sizes)
    # TA-MASAC's active layer commands a suppressed or waiting arm's current shape and checks the
    # replaced commands once more (replacement="stop", repredict=True). With the layer's defaults (hold
    # the previous command, one prediction round) TA-MASAC completed 1.04 training tasks per episode on
    # `simple_arc` over its first 1.97M steps per seed and entangled in 0.335% of steps, no better than
    # MASAC's 0.387%; with these two options 2.58 tasks and 0.099% (every seed below every MASAC seed;
    # 3 seeds each, GPU preset, training episodes at 80% of the budget; benchmarks/RESULTS.md, "Session
    # 26"). Over the whole 2.46M steps per seed (session 27): 100% evaluation success in every seed
    # against MASAC's 84.4%, 0.097% entangled training steps against 0.325%. Under a random policy the two
    # options cut arm-arm collisions 6-10x where hold alone cut none (experiments/README.md, "Does the
    # active safety layer stop collisions?"). TA-MAPPO and TA-MADDPG keep the defaults: they learn with
    # them, and their recorded results were measured with them.
    safety_options = {"replacement": "stop", "repredict": "True"} if algo == "ta_masac" else {}
    return TrainConfig(
        algo=algo, scenario=scenario, safety="active" if ta else "monitor", learner=learner,
        safety_options=safety_options, **size,
    )  # fmt: skip


def validate(cfg: TrainConfig) -> TrainConfig:
    """Raise a clear ValueError for a bad configuration; return it unchanged otherwise."""
    check_algo(cfg.algo)
    check_scenario(cfg.scenario)
    for name in (
        "seeds",
        "num_envs",
        "rollout_steps",
        "updates",
        "updates_per_chunk",
        "eval_episodes",
        "checkpoint_every",
    ):
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(cfg, name)}")
    if cfg.safety not in SAFETY_MODES:
        raise ValueError(f"safety must be one of {SAFETY_MODES}, got {cfg.safety!r}")
    if "coordinator" in cfg.env or "safety" in cfg.env:
        raise ValueError(
            "set the coordinator through learner.hierarchy, the safety mode through --safety and the "
            "safety layer's other settings through --safety-options"
        )
    fields = [f.name for f in dataclasses.fields(SafetyConfig) if f.name != "mode"]
    unknown = sorted(set(cfg.safety_options) - set(fields))
    if unknown:
        raise ValueError(f"unknown safety option(s) {unknown}; valid: {fields} (the mode is --safety)")
    SafetyConfig(mode=cfg.safety, **{k: parse_literal(v) for k, v in cfg.safety_options.items()})
    # The environment's own checks (cheap: no model is built), e.g. a min_concurrent above the
    # scenario's arm count, fail here, before anything compiles.
    make_env_config(cfg.scenario, **env_overrides(cfg))
    want = LEARNER_CONFIGS[cfg.algo]
    if type(cfg.learner) is not want:
        raise ValueError(
            f"algorithm {cfg.algo!r} takes a {want.__name__} learner config, got {type(cfg.learner).__name__}"
        )
    if isinstance(cfg.learner, OffPolicyConfig):
        lc = cfg.learner
        if lc.buffer_capacity < cfg.env_steps_per_update:
            raise ValueError(
                f"learner.buffer_capacity={lc.buffer_capacity} is smaller than one update's transitions "
                f"(num_envs x rollout_steps = {cfg.env_steps_per_update})"
            )
        room = lc.buffer_capacity + (lc.critical_capacity if lc.dual_pool else 0)
        if lc.learning_starts > room:
            raise ValueError(
                f"learner.learning_starts={lc.learning_starts} exceeds what the replay can hold ({room}): "
                "learning would never start"
            )
    return cfg


def parse_literal(value: str):
    """A command-line string as the Python literal it spells (``"200"`` -> 200, ``"0.5"`` -> 0.5,
    ``"True"`` -> True), or the string itself."""
    import ast

    try:
        return ast.literal_eval(value)
    except (ValueError, SyntaxError):
        return value


def env_overrides(cfg: TrainConfig) -> dict:
    """EnvConfig overrides of a training config: the preset's safety mode and coordinator, and the
    ``env`` strings parsed as Python literals where they are ones (:func:`parse_literal`)."""
    out = {k: parse_literal(v) for k, v in cfg.env.items()}
    out["safety"] = dict(mode=cfg.safety, **{k: parse_literal(v) for k, v in cfg.safety_options.items()})
    out["coordinator"] = "learned" if cfg.learner.hierarchy else "greedy"
    return out


def to_dict(cfg: TrainConfig) -> dict:
    return dataclasses.asdict(cfg)


def from_dict(d: dict) -> TrainConfig:
    """Inverse of :func:`to_dict` (JSON turns tuples into lists: they are turned back); the learner
    config's type follows the algorithm."""
    learner = {k: tuple(v) if isinstance(v, list) else v for k, v in d["learner"].items()}
    return TrainConfig(**{**d, "learner": learner_config_type(d["algo"])(**learner)})
