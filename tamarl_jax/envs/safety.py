"""Safety layer: action suppression and dynamic concurrency control, modes ``off`` / ``monitor`` / ``active``.

Everything is a pure function of one environment (the env vmaps it); :class:`SafetyConfig` is static.

**Why three modes.** The study reports a safety-intervention rate for baselines that have no safety
layer (shared README, section 1): baselines run it in ``monitor`` (everything computed, commands
returned unchanged, ``would_intervene`` counted), topology-aware variants in ``active``; ``off`` skips
all work (for speed measurements and ablations).

**Action suppression.** The next configuration is predicted from the commanded joint targets by
forward kinematics alone (:func:`predict`: the servos settle at ``q = ctrl`` with no load, see
:mod:`.scene`), so it is the shape the command asks for, not where the arm will be after one control
step; that errs on the safe side (it sees a collision before the lagging arm gets there). Violations
of the prediction: surface clearance (centerline distance minus both link radii; the diagonal is an
arm's self-clearance) below ``min_clearance``, a pair's |Lk| above ``max_abs_linking``, an arm's
|writhe| above ``max_abs_writhe``, or the reduced braid word of the arm tips (current word plus the
letters of current tips -> predicted tips) longer than ``max_braid_length``.

*Attribution* (who gets suppressed). A violation counts against an arm only if (a) the arm's command
changed this step (``|commands - prev_commands| > move_tol``) and (b) the violated quantity is worse
in the prediction than in ``current`` (so an arm already in a bad state may move out of it: a retract
is never blocked). A pair violation goes to the lower-priority of the pair's moving arms (ties: the
higher index; if only one moved, to that one); self-clearance and writhe to the arm itself; braid
growth to every pair whose tip order along the projection axis swaps, again the lower-priority mover
of each. Suppressed arms get the replacement: ``hold`` (``prev_commands``), ``retract``
(``prev_commands * (1 - retract_fraction)``, toward straight, the arms' rest shape) or ``stop`` (the
commands of the arm's current shape, :func:`~tamarl_jax.envs.scene.current_commands`; waiting arms
stop too; like a retract, a stop may move the command by more than one step's rate). Why ``stop``:
an arm lags its commands, so a held arm keeps moving toward its previous command; under a random
policy on ``simple_arc``, 29-40% of the arm pairs that collided with ``hold`` had both arms held that
step, and ``stop`` with ``repredict`` collided arm-arm in 0.3-0.5% of arm-steps against 1.1-1.2%
(``hold`` with ``repredict``), 2.8-3.7% (``hold``) and 3.0-3.1% (``monitor``); on ``complex`` (one
seed) ``hold`` alone already cut them from 7.5% to 2.6%, and ``stop`` with ``repredict`` (1.4%) was no
better than ``hold`` with it (1.2%); experiments/README.md, ``diag_safety_hits.py``. ``hold`` stays
the default: the recorded TA-MAPPO and TA-MADDPG results ran with it; TA-MASAC's preset uses ``stop``
with ``repredict`` (train/config.py says why).

*Re-prediction.* Blaming only the lower-priority mover of a pair can leave the violation in place (the
other arm still moves, or the held command is itself unsafe because the arm lags its previous
command). ``repredict=True`` runs one more round on the replaced commands and suppresses every
still-moving arm that the new prediction blames: one extra kinematics and topology pass, so it is
off by default (a second round is still not a fixed point; the next step's check sees what remains).

**Dynamic concurrency.** Arms whose predicted tip lies within ``zone_radius`` of the casing axis and
whose commands change (and that were not suppressed: a held or retracting arm is already dealt with)
are *moving in the zone*. Only the C highest-priority of them go (ties: lower index); the rest wait
(hold), with ``C = round(max_concurrent - risk (max_concurrent - min_concurrent))``, where
``max_concurrent=None`` (the default) means every arm: at zero risk nothing waits, and C falls with
risk alone. (A fixed ceiling of 3, the default before session 21, let at most 3 of 4 arms on
``simple_arc`` and 3 of 10 on ``complex`` move in the zone when nothing was at risk; on
``simple_arc`` TA-MAPPO completed 2.33 tasks with it against 4.00 (100% success) from all 4 arms,
3 seeds on one H100, benchmarks/RESULTS.md.) ``risk`` in
[0, 1] is the largest of |Lk| / max_abs_linking over pairs, |writhe| / max_abs_writhe over arms,
min_clearance / surface clearance over pairs, and reduced braid length / max_braid_length, of the
*current* configuration, clipped: one quantity at its threshold gives the minimum C. Self-clearance
is left out of the risk (a straight arm's non-adjacent links are already only ~3 cm apart).
"""

from __future__ import annotations

import dataclasses

import flax.struct
import jax
import jax.numpy as jnp
from mujoco import mjx

from tamarl_jax.envs.kinematics import chain_centerlines
from tamarl_jax.envs.scene import SceneIndex, centerline_mask, commanded_qpos, current_commands, tip_positions
from tamarl_jax.topology import (
    BraidWord,
    TopologyFeatures,
    append_reduced,
    braid_letters,
    topology_features,
    word_length,
)

MODES = ("off", "monitor", "active")
REPLACEMENTS = ("hold", "retract", "stop")
REASONS = ("clearance", "linking", "writhe", "braid")  # columns of SafetyOutput.reasons


@dataclasses.dataclass(frozen=True)
class SafetyConfig:
    """Safety-layer settings (host-side and hashable: static under ``jit``). See the module doc."""

    mode: str = "monitor"  # "off" | "monitor" | "active"
    min_clearance: float = 0.01  # m, surface gap: centerline distance minus both link radii
    max_abs_linking: float = 0.5  # |Lk| of an arm pair
    max_abs_writhe: float = 0.5  # |writhe| of an arm
    max_braid_length: int = 8  # reduced braid word length
    replacement: str = "hold"  # "hold" (previous commands) | "retract" | "stop" (current shape): module doc
    retract_fraction: float = 0.5
    zone_radius: float = 0.45  # m: a tip within this distance of the casing axis is in the shared zone
    max_concurrent: int | None = None  # C at zero risk; None: every arm (module doc)
    min_concurrent: int = 1  # C at full risk
    braid_axis_angle: float = 0.0  # projection axis for braid letters (strands = arm tips' x, y)
    repredict: bool = False  # one more prediction round on the replaced commands (module doc)
    move_tol: float = 1e-6  # rad: a command "changes" when some entry moves by more than this
    self_clearance: bool = True  # also check each arm's self-clearance (diagonal) against min_clearance

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"safety mode must be one of {MODES}, got {self.mode!r}")
        if self.replacement not in REPLACEMENTS:
            raise ValueError(f"safety replacement must be one of {REPLACEMENTS}, got {self.replacement!r}")
        if not 0.0 <= self.retract_fraction <= 1.0:
            raise ValueError(f"retract_fraction must be in [0, 1], got {self.retract_fraction}")
        top = self.min_concurrent if self.max_concurrent is None else self.max_concurrent
        if isinstance(self.max_concurrent, bool) or not 1 <= self.min_concurrent <= top:
            # C = 0 could deadlock: risk only falls when arms move.
            got = f"{self.min_concurrent}, {self.max_concurrent}"
            raise ValueError(f"need 1 <= min_concurrent <= max_concurrent, got {got}")
        for k in ("max_abs_linking", "max_abs_writhe", "max_braid_length", "zone_radius"):
            if getattr(self, k) <= 0:
                raise ValueError(f"{k} must be positive, got {getattr(self, k)}")
        if self.min_clearance < 0 or self.move_tol < 0:
            raise ValueError("min_clearance and move_tol must be >= 0")


@flax.struct.dataclass
class SafetyOutput:
    commands: jax.Array  # [N, C] commands to apply (== input commands in "off" and "monitor")
    would_intervene: jax.Array  # [N] bool: suppressed | waiting (monitor and active; all False in off)
    suppressed: jax.Array  # [N] bool: action suppression (prediction violated a threshold)
    waiting: jax.Array  # [N] bool: held back by the dynamic concurrency cap
    cap: jax.Array  # int32 scalar: the concurrency cap C used this step (N in "off": no cap)
    risk: jax.Array  # float scalar in [0, 1]: current topological risk driving C
    predicted_clearance: jax.Array  # [N, N] surface clearance predicted for the input commands (inf in off)
    reasons: jax.Array  # [N, 4] bool: why each arm was suppressed, columns as REASONS
    moving_in_zone: jax.Array  # [N] bool: contenders for the concurrency cap
    predicted_braid_length: jax.Array  # int32 scalar: reduced braid length predicted for the input


@flax.struct.dataclass
class Prediction:
    """Topology and tips of the configuration that a set of commands settles to."""

    features: TopologyFeatures
    tips: jax.Array  # [N, 3]


def predict(index: SceneIndex, data: mjx.Data, commands: jax.Array, impl: str = "auto") -> Prediction:
    """Forward kinematics of the commanded joint targets (no dynamics; the arms' closed-form chain,
    :mod:`.kinematics`), then the topology pass (``impl`` as in :func:`topology_features`; the env
    passes its ``topology_impl``)."""
    lines, tips = chain_centerlines(commanded_qpos(commands, index, data.qpos), index)
    feats = topology_features(lines, centerline_mask(index), impl=impl)
    return Prediction(features=feats, tips=tips)


def surface_clearance(clearance: jax.Array, link_radius: jax.Array) -> jax.Array:
    """[N, N] centerline distances -> surface gaps (diagonal: self-clearance minus two radii)."""
    r = jnp.asarray(link_radius, clearance.dtype)
    return clearance - r[:, None] - r[None, :]


def topological_risk(
    cfg: SafetyConfig, current: TopologyFeatures, word: BraidWord, link_radius: jax.Array
) -> jax.Array:
    """Scalar in [0, 1]: the worst current quantity relative to its threshold (module doc)."""
    n = current.writhe.shape[-1]
    off = ~jnp.eye(n, dtype=bool)
    gap = surface_clearance(current.clearance, link_radius)
    terms = jnp.stack([
        jnp.max(jnp.where(off, jnp.abs(current.linking), 0.0)) / cfg.max_abs_linking,
        jnp.max(jnp.abs(current.writhe)) / cfg.max_abs_writhe,
        jnp.max(jnp.where(off, cfg.min_clearance / jnp.maximum(gap, 1e-6), 0.0)),
        word_length(word).astype(gap.dtype) / cfg.max_braid_length,
    ])  # fmt: skip
    return jnp.clip(jnp.max(terms), 0.0, 1.0)


def concurrency_cap(cfg: SafetyConfig, risk: jax.Array, num_arms: int) -> jax.Array:
    """C = round(max - risk (max - min)), rounding halves up, as int32; max None: ``num_arms``."""
    hi = num_arms if cfg.max_concurrent is None else cfg.max_concurrent
    c = hi - risk * (hi - cfg.min_concurrent)
    return jnp.clip(jnp.floor(c + 0.5), cfg.min_concurrent, hi).astype(jnp.int32)


def _ranks_below(priority: jax.Array) -> jax.Array:
    """[N, N] bool: arm i ranks below arm j (lower priority, or equal priority and higher index)."""
    ar = jnp.arange(priority.shape[0])
    pi, pj = priority[:, None], priority[None, :]
    return (pi < pj) | ((pi == pj) & (ar[:, None] > ar[None, :]))


def _blame(pair_violation: jax.Array, moved: jax.Array, below: jax.Array) -> jax.Array:
    """[N] arms blamed for off-diagonal pair violations: the lower-priority mover of each pair."""
    loses = moved[:, None] & (~moved[None, :] | below) & ~jnp.eye(moved.shape[0], dtype=bool)
    return jnp.any(pair_violation & loses, axis=1)


def _violations(cfg, pred, current, cur_tips, word, moved, below, link_radius):
    """Reasons [N, 4] each arm is blamed for, and the predicted reduced braid length."""
    eye = jnp.eye(moved.shape[0], dtype=bool)
    gap_p = surface_clearance(pred.features.clearance, link_radius)
    gap_c = surface_clearance(current.clearance, link_radius)
    close = (gap_p < cfg.min_clearance) & (gap_p < gap_c)
    self_close = jnp.diagonal(close) & moved & cfg.self_clearance
    lk_p, lk_c = jnp.abs(pred.features.linking), jnp.abs(current.linking)
    linked = (lk_p > cfg.max_abs_linking) & (lk_p > lk_c) & ~eye
    wr_p, wr_c = jnp.abs(pred.features.writhe), jnp.abs(current.writhe)
    writhed = (wr_p > cfg.max_abs_writhe) & (wr_p > wr_c) & moved

    letters, _ = braid_letters(cur_tips[:, :2], pred.tips[:, :2], cfg.braid_axis_angle)
    new_len = append_reduced(word, letters, max_letters=8).length
    grows = (new_len > cfg.max_braid_length) & (new_len > word_length(word))
    c, s = jnp.cos(cfg.braid_axis_angle), jnp.sin(cfg.braid_axis_angle)
    u0 = cur_tips[:, 0] * c + cur_tips[:, 1] * s
    u1 = pred.tips[:, 0] * c + pred.tips[:, 1] * s
    swaps = (u0[:, None] - u0[None, :]) * (u1[:, None] - u1[None, :]) < 0  # tip order along the axis flips

    reasons = jnp.stack(
        [
            _blame(close & ~eye, moved, below) | self_close,
            _blame(linked, moved, below),
            writhed,
            _blame(swaps & grows, moved, below),
        ],
        axis=-1,
    )
    return reasons, new_len


def _passthrough(commands: jax.Array) -> SafetyOutput:
    n = commands.shape[0]
    false = jnp.zeros((n,), bool)
    return SafetyOutput(
        commands=commands,
        would_intervene=false,
        suppressed=false,
        waiting=false,
        cap=jnp.asarray(n, jnp.int32),
        risk=jnp.zeros((), commands.dtype),
        predicted_clearance=jnp.full((n, n), jnp.inf, commands.dtype),
        reasons=jnp.zeros((n, len(REASONS)), bool),
        moving_in_zone=false,
        predicted_braid_length=jnp.zeros((), jnp.int32),
    )


def safety_filter(
    cfg: SafetyConfig,
    index: SceneIndex,
    data: mjx.Data,
    commands: jax.Array,
    prev_commands: jax.Array,
    priority: jax.Array,
    link_radius: jax.Array,
    word: BraidWord,
    current: TopologyFeatures,
    impl: str = "auto",
) -> SafetyOutput:
    """Filter one environment's section commands [N, C] (see the module doc for every rule).

    ``priority`` [N] (higher goes first), ``link_radius`` [N], ``word`` the current reduced braid word
    of the arm tips, ``current`` the topology of the current configuration (that of ``data``),
    ``impl`` the topology pass's implementation (:func:`topology_features`).
    """
    if cfg.mode == "off":
        return _passthrough(commands)
    commands = jnp.asarray(commands)
    prev_commands = jnp.asarray(prev_commands, commands.dtype)
    priority = jnp.asarray(priority)
    below = _ranks_below(priority)
    moved = jnp.any(jnp.abs(commands - prev_commands) > cfg.move_tol, axis=-1)
    cur_tips = tip_positions(data, index)

    pred = predict(index, data, commands, impl)
    reasons, new_len = _violations(cfg, pred, current, cur_tips, word, moved, below, link_radius)
    suppressed = jnp.any(reasons, axis=-1)
    if cfg.replacement == "hold":
        replacement = prev_commands
    elif cfg.replacement == "retract":
        replacement = prev_commands * (1.0 - cfg.retract_fraction)
    else:  # "stop": the shape the arm has now, not the one it was heading to
        replacement = current_commands(data.qpos, index).astype(commands.dtype)
    safe = jnp.where(suppressed[:, None], replacement, commands)

    if cfg.repredict:
        pred2 = predict(index, data, safe, impl)
        moved2 = moved & ~suppressed
        reasons2, _ = _violations(cfg, pred2, current, cur_tips, word, moved2, below, link_radius)
        # Every still-moving arm that the second prediction blames, whatever its priority.
        extra = jnp.any(reasons2, axis=-1) & moved2
        reasons = reasons | (reasons2 & extra[:, None])
        suppressed = suppressed | extra
        safe = jnp.where(suppressed[:, None], replacement, commands)

    risk = topological_risk(cfg, current, word, link_radius)
    cap = concurrency_cap(cfg, risk, pred.tips.shape[0])
    in_zone = jnp.hypot(pred.tips[:, 0], pred.tips[:, 1]) < cfg.zone_radius
    contending = moved & in_zone & ~suppressed
    ahead = jnp.sum(contending[None, :] & below, axis=1)  # contenders ranked above each arm
    waiting = contending & (ahead >= cap)
    safe = jnp.where(waiting[:, None], replacement if cfg.replacement == "stop" else prev_commands, safe)

    return SafetyOutput(
        commands=safe if cfg.mode == "active" else commands,
        would_intervene=suppressed | waiting,
        suppressed=suppressed,
        waiting=waiting,
        cap=cap,
        risk=risk.astype(commands.dtype),
        predicted_clearance=surface_clearance(pred.features.clearance, link_radius),
        reasons=reasons,
        moving_in_zone=contending,
        predicted_braid_length=new_len.astype(jnp.int32),
    )


__all__ = [
    "MODES",
    "REASONS",
    "REPLACEMENTS",
    "Prediction",
    "SafetyConfig",
    "SafetyOutput",
    "concurrency_cap",
    "predict",
    "safety_filter",
    "surface_clearance",
    "topological_risk",
]
