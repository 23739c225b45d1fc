"""Per-step metric flags and rewards of the multi-arm environment (pure functions of one environment).

Flags (per control step):

- **entangled** (scalar): some arm pair has |Lk| > ``linking_threshold``, or some arm |writhe| >
  ``writhe_threshold``, or the reduced braid word of the tips is longer than ``braid_threshold``
  (:attr:`EnvConfig.entanglement_thresholds`: by default the safety layer's bounds).
- **collision** (per arm): surface clearance (centerline clearance minus both link radii) below
  ``collision_margin`` to another arm (arms passing through each other: MJX never sees it, arm-arm
  pairs are not contact candidates) or to itself (non-adjacent links; the topology pass's diagonal),
  or a contact of one of its links with a static geom deeper than ``penetration_tolerance``.
- **idle** (per arm): some process of the episode is still pending (not every task is done) and the
  arm is not progressing: it is free, or assigned but its tip is not within tolerance of the target
  (travelling, blocked, suppressed or waiting). ``idle_assigned``: the assigned part of that.

Rewards of arm i (``reward_*`` added, ``penalty_*`` subtracted; coefficients in :class:`EnvConfig`):

    progress      reward_progress * (d_prev - d_now)   tip-to-assigned-target distance (m) this step
    precision     reward_precision * (exp(-d_now / s) - exp(-d_prev / s)), s = precision_scale (0: off)
    process       reward_process      if the arm completed a process this step
    task          reward_task         if that process was its task's last
    linking      -penalty_linking * sum_{j != i} max(|Lk_ij| - linking_deadzone, 0)
    writhe       -penalty_writhe * max(|writhe_i| - writhe_deadzone, 0)
    collision    -penalty_collision   if the arm is in collision
    idle         -penalty_idle        if the arm is idle
    intervention -penalty_intervention if the safety layer replaced its command (active mode; also
                                       would-be interventions in monitor mode when
                                       ``penalize_monitor_interventions``)
    release      -(progress + precision earned on the assignment) if the stall release freed the arm
                 this step: approach shaping pays only while an assignment lasts, so without the
                 pay-back a policy could earn it again and again by approaching, stalling and being
                 reassigned (a one-seed CPU run did: return -10 against -45, and no task completed)

plus two shared terms that no single arm causes: ``success`` (+reward_success once, when the last
task completes) and ``braid`` (-penalty_braid per letter the reduced braid word grew this step). The
team reward is the sum of every arm's own terms plus the shared terms; each arm's reward is its own
terms plus the shared terms / N, so ``sum(reward) == team_reward``.

Metrics (:func:`update_metrics`, float32 scalars): per step ``entangled``, ``collisions`` (arms in
collision), ``interventions`` (arms the safety layer would replace: counted in monitor mode too),
``idle`` (idle arms), ``nonfinite`` (non-finite entries in obs, global state and reward); per episode so far
``steps``, ``entangled_steps``, ``collision_arm_steps``, ``intervention_arm_steps``,
``idle_arm_steps``, ``idle_assigned_arm_steps``, ``pending_arm_steps`` (arm-steps while some process
is pending), ``non_generic_steps`` (braid projection degenerate), ``processes_completed``,
``tasks_completed``, ``success`` (1 once all tasks are done), ``makespan`` (control steps to the
last completion, 0 until then), ``episode_return`` (team), ``braid_length`` (current), and two graded
measures of entanglement beside the thresholded flag: ``max_linking_sum`` (the step's largest pair
|Lk|, summed over the episode's steps) and ``braid_length_sum`` (the reduced word's length, summed
likewise). Divided by ``steps`` they give an episode's mean; they tell policies apart where the
flag's bounds are never reached (``simple``: experiments/README.md). ``waiting_arm_steps``: arm-steps
held back by the safety layer's concurrency cap (would-be holds in ``monitor`` mode): the part of
``intervention_arm_steps`` that is the cap's, not the action suppression's.
"""

from __future__ import annotations

import jax.numpy as jnp

from tamarl_jax.envs.config import EnvConfig

AGENT_TERMS = (
    "progress",
    "precision",
    "process",
    "task",
    "linking",
    "writhe",
    "collision",
    "idle",
    "intervention",
    "release",
)
SHARED_TERMS = ("success", "braid")
STEP_METRICS = ("entangled", "collisions", "interventions", "idle", "nonfinite", "unsettled")
EPISODE_METRICS = ("steps", "entangled_steps", "collision_arm_steps", "intervention_arm_steps",
                   "idle_arm_steps", "idle_assigned_arm_steps", "pending_arm_steps", "non_generic_steps",
                   "processes_completed", "tasks_completed", "success", "makespan", "episode_return",
                   "braid_length", "max_linking_sum", "braid_length_sum", "waiting_arm_steps")  # fmt: skip
METRICS = STEP_METRICS + EPISODE_METRICS  # definitions: docs/environment.md and the env module doc


def _offdiag(n: int) -> jnp.ndarray:
    return ~jnp.eye(n, dtype=bool)


def surface_gaps(clearance: jnp.ndarray, link_radius: jnp.ndarray) -> jnp.ndarray:
    """[N, N] surface clearance from centerline clearance (diagonal: self-clearance minus two radii)."""
    return clearance - link_radius[:, None] - link_radius[None, :]


def max_pair_linking(linking) -> jnp.ndarray:
    """Scalar: the largest |Lk| over distinct arm pairs (the graded measure behind the pair criterion)."""
    n = linking.shape[-1]
    return jnp.max(jnp.where(_offdiag(n), jnp.abs(linking), 0.0))


def entanglement(cfg: EnvConfig, max_linking, writhe, braid_length) -> jnp.ndarray:
    """Scalar bool: the ``entangled`` flag (module doc); ``max_linking`` from :func:`max_pair_linking`
    (some pair's |Lk| is over the bound exactly when the largest is)."""
    lk, wr, br = cfg.entanglement_thresholds
    return (max_linking > lk) | jnp.any(jnp.abs(writhe) > wr) | (braid_length > br)


def collisions(cfg: EnvConfig, clearance, link_radius, contact_dist=None, contact_arm=None):
    """Per-arm collision flags: (any [N], arm_arm [N, N], self [N], static [N]).

    ``contact_dist [M]`` and ``contact_arm [M]`` (arm of each contact slot's link, -1 none) give the
    arm-static part; without them it is all False.
    """
    n = link_radius.shape[0]
    gap = surface_gaps(clearance, link_radius)
    close = gap < cfg.collision_margin
    arm_arm = close & _offdiag(n)
    self_hit = jnp.diagonal(close)
    if contact_dist is None or contact_dist.shape[0] == 0:
        static = jnp.zeros((n,), bool)
    else:
        deep = contact_dist < -cfg.penetration_tolerance
        static = jnp.any(deep[None, :] & (contact_arm[None, :] == jnp.arange(n)[:, None]), axis=1)
    return jnp.any(arm_arm, axis=1) | self_hit | static, arm_arm, self_hit, static


def approach_shaping(cfg: EnvConfig, busy, d_prev, d_now, carried):
    """(progress_delta, precision_delta, earned), per arm [N], for arms ``busy`` at the step's start
    with tip-to-target distances ``d_prev`` -> ``d_now``: the inputs of the progress and precision
    terms (``precision_delta`` None when ``reward_precision`` is 0: nothing computed), and the shaping
    earned on the current assignment so far in reward units (``carried`` plus this step's), which a
    stall release pays back."""
    progress_delta = jnp.where(busy, d_prev - d_now, 0.0)
    shaping = cfg.reward_progress * progress_delta
    precision_delta = None
    if cfg.reward_precision != 0:
        s = cfg.precision_scale
        precision_delta = jnp.where(busy, jnp.exp(-d_now / s) - jnp.exp(-d_prev / s), 0.0)
        shaping = shaping + cfg.reward_precision * precision_delta
    return progress_delta, precision_delta, jnp.where(busy, carried + shaping, 0.0)


def compute_rewards(
    cfg: EnvConfig,
    *,
    progress_delta,
    process_completed,
    precision_delta=None,
    task_completed,
    success_now,
    linking,
    writhe,
    braid_growth,
    collided,
    idle,
    intervened,
    release_payback=None,
):
    """Per-agent rewards [N], team reward (scalar) and every term ({name: [N] or scalar}).

    Inputs per arm [N] unless noted: ``progress_delta`` (m, d_prev - d_now, 0 for free arms),
    ``precision_delta`` (exp(-d_now / s) - exp(-d_prev / s), 0 for free arms; None: 0),
    ``process_completed``, ``task_completed``, ``collided``, ``idle``, ``intervened`` (bool);
    ``success_now`` (scalar bool: the episode's last task completed this step); ``linking [N, N]``,
    ``writhe [N]``; ``braid_growth`` (scalar, letters the reduced word grew, negative allowed: only
    growth is penalised); ``release_payback [N]`` (None: 0): the shaping (progress + precision, in
    reward units) the arm earned on an assignment the stall release ended this step.
    """
    f = jnp.float32
    n = writhe.shape[-1]
    lk_excess = jnp.maximum(jnp.abs(linking) - cfg.linking_deadzone, 0.0)
    terms = {
        "progress": cfg.reward_progress * progress_delta.astype(f),
        "precision": cfg.reward_precision
        * (jnp.zeros_like(progress_delta, f) if precision_delta is None else precision_delta.astype(f)),
        "process": cfg.reward_process * process_completed.astype(f),
        "task": cfg.reward_task * task_completed.astype(f),
        "linking": -cfg.penalty_linking * jnp.sum(jnp.where(_offdiag(n), lk_excess, 0.0), axis=1),
        "writhe": -cfg.penalty_writhe * jnp.maximum(jnp.abs(writhe) - cfg.writhe_deadzone, 0.0),
        "collision": -cfg.penalty_collision * collided.astype(f),
        "idle": -cfg.penalty_idle * idle.astype(f),
        "intervention": -cfg.penalty_intervention * intervened.astype(f),
        "release": -(
            jnp.zeros_like(progress_delta, f) if release_payback is None else release_payback.astype(f)
        ),
    }
    shared = {
        "success": cfg.reward_success * jnp.asarray(success_now, f),
        "braid": -cfg.penalty_braid * jnp.maximum(jnp.asarray(braid_growth, f), 0.0),
    }
    own = sum(terms[k].astype(f) for k in AGENT_TERMS)
    shared_total = sum(shared[k] for k in SHARED_TERMS)
    reward = own + shared_total / n
    team = jnp.sum(own) + shared_total
    return reward.astype(f), team.astype(f), {**terms, **shared}


def update_metrics(acc, *, entangled, collided, would, idle, busy, pending, non_generic, adv, done, step_no,
                   team, braid_length, nonfinite, max_linking, waiting, unsettled) -> dict:  # fmt: skip
    """This step's metrics (float32 scalars) from the episode accumulators ``acc`` and the step's flags.

    Per arm [N]: ``collided``, ``would`` (would-be interventions), ``idle``, ``busy``, ``waiting``
    (held by the concurrency cap); scalars:
    ``entangled``, ``pending`` (some process pending at the step's start), ``non_generic``, ``done``,
    ``step_no`` (steps into the episode after this one), ``team`` (team reward), ``braid_length``,
    ``nonfinite``, ``max_linking`` (the largest off-diagonal |Lk|), ``unsettled`` (this step's
    physics substeps whose exact contact solve had not settled); ``adv``: the step's
    :class:`~.coordinator.Advance`.
    """
    f = lambda x: jnp.asarray(x, jnp.float32)
    n = collided.shape[0]
    per_step = dict(entangled=f(entangled), collisions=f(jnp.sum(collided)), interventions=f(jnp.sum(would)),
                    idle=f(jnp.sum(idle)), nonfinite=f(nonfinite), unsettled=f(unsettled))  # fmt: skip
    added = dict(
        steps=1.0,
        entangled_steps=per_step["entangled"],
        collision_arm_steps=per_step["collisions"],
        intervention_arm_steps=per_step["interventions"],
        idle_arm_steps=per_step["idle"],
        idle_assigned_arm_steps=f(jnp.sum(idle & busy)),
        pending_arm_steps=f(pending) * n,
        non_generic_steps=f(non_generic),
        processes_completed=f(jnp.sum(adv.process_completed)),
        tasks_completed=f(jnp.sum(adv.task_completed)),
        episode_return=f(team),
        max_linking_sum=f(max_linking),
        braid_length_sum=f(braid_length),
        waiting_arm_steps=f(jnp.sum(waiting)),
    )
    out = {**per_step, **{k: acc[k] + v for k, v in added.items()}}
    out["success"] = f(done)
    out["makespan"] = jnp.where(done & pending, f(step_no), acc["makespan"])
    out["braid_length"] = f(braid_length)
    return {k: out[k] for k in METRICS}


__all__ = [
    "AGENT_TERMS",
    "EPISODE_METRICS",
    "METRICS",
    "SHARED_TERMS",
    "STEP_METRICS",
    "approach_shaping",
    "collisions",
    "compute_rewards",
    "entanglement",
    "max_pair_linking",
    "surface_gaps",
    "update_metrics",
]
