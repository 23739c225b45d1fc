"""Generated MJCF scene for MJX: N continuum-like arms around a maintenance casing.

Configuration and named scenarios live in :mod:`.scene_config` (re-exported here); this module turns
a :class:`SceneConfig` into MJCF (:func:`build_mjcf`), a compiled model and the index arrays the env
needs (:func:`build_model`), and provides jit-able helpers on ``mjx.Data`` (:func:`centerlines`, ...).

Arm (:class:`ArmType`): a serial chain of ``n_links`` capsule links. Every link body carries two
hinge joints at its base, both orthogonal to the link axis (local z): ``arm{i}_j{j}x`` about local +y
(positive bends the chain toward local +x) and ``arm{i}_j{j}y`` about local -x (positive: toward local
+y). The mount frame has +x pointing inward (toward the casing axis, tilted with the arm) and +y
tangential (clockwise seen from above), so a positive x-bend curls an arm toward the casing. Joints
carry passive stiffness (the backbone's elasticity: with actuators off an arm springs back straight)
and damping.

Sections (piecewise-constant curvature): the links are split into ``n_sections`` consecutive sections;
section s has two commands (``2s``: total bend toward x, ``2s + 1``: toward y, radians). Each joint has
its own servo (a ``general`` actuator, force ``(kp + k) ctrl - kp q``, so that with the joint spring
``-k q`` the unloaded equilibrium is exactly ``q = ctrl``), and a section command is divided evenly
among its joints: ``ctrl = command / links_in_section`` (:func:`section_commands_to_ctrl`, a gather).
Why per-joint servos rather than one tendon actuator per section: the arm holds the commanded arc
under gravity and contact with per-joint stiffness (a tendon spreads one torque and its shape
depends on the load distribution), the joint targets are known exactly for the safety layer's
forward kinematics (:func:`commanded_qpos`), and the extra actuators cost nothing in MJX (an
actuator force is one multiply-add per DoF); the action stays ``2 * n_sections`` per arm.

Obstacles are fixed world geoms by default. With ``obstacle_shift > 0`` every obstacle body is a mocap
body: its pose lives in ``data.mocap_pos`` / ``mocap_quat``, per environment, and MJX's kinematics
places it there in every ``mjx.step`` (the env's ``obstacle_jitter`` moves them per episode); the contact
exclusions treat such an obstacle as up to ``obstacle_shift`` closer to every arm.

MJX speed choices (shared README section 5), each measured with ``benchmarks/env_physics_probe.py``
on the 2-core CPU (batch 32, physics steps/s; numbers moved by ~10% with machine load):

- No joint limits (commands are clipped by ``ctrlrange``, a clamp, not a constraint), no equality
  constraints, no sensors: with contacts off the model has no constraint rows at all.
- Arms never collide with arms or themselves: arm geoms contype 1 / conaffinity 0, static geoms 0 / 1,
  so arm-arm and arm-self pairs are never MJX candidates. Arm-arm interpenetration must be detected
  by the topology pass from segment clearances.
- Arm-vs-static contacts are switchable (``arm_obstacle_contacts``). Every static geom sits in its own
  jointless body so that (static, link) pairs out of the link's reach in *any* configuration are
  excluded exactly (:func:`contact_exclusions`; complex: 900 -> 226 candidate pairs, simple 180 -> 51).
  ``max_contact_points`` (default 2 per arm) keeps the deepest contacts. ``max_geom_pairs`` is off by
  default: MJX culls pairs by bounding-sphere distance, and with the casing's large bounding sphere a
  cull to 3 per arm dropped 40% of the penetrating contacts (checked against the C engine) while
  buying nothing once the exclusions are in (complex 3.1k steps/s either way).
- All static collision geoms are capsules (capsule-capsule is MJX's closed-form primitive; boxes and
  cylinders go through the convex and SDF routines); the floor is not a contact geom by default
  (plane pairs skip any cull). Frictionless contacts (condim 1: one constraint row each).
- Constraint solver (``solver_loop``, :mod:`.physics`): ``"exact"`` by default, the frictionless contact
  problem solved exactly in contact space (:mod:`.contact_solver`: one multi-right-hand-side solve with
  M and an active-set LCP of at most ``max_contact_points`` rows; ``iterations`` bounds its passes).
  It is MuJoCo's own optimisation problem at its optimum, where CG-3 stops short of it
  (``benchmarks/contact_solver_probe.py``). With MJX's sparse M routines written out per environment
  (``mass_ops``, :mod:`.mass_matrix`, on a GPU by default) it ran on one H100 at batch 16384 at 2.99M
  physics steps/s on simple (CG-3: 1.94M) and 0.83M on complex (CG-3: 0.68M), and with the GPU
  default's barrier 3.74M and 1.15M on one H200 (session 32), and with the contact rows' and applied
  forces' point Jacobians from a static table (``point_jacobians``, :mod:`.point_jacobians`, the default)
  4.46M on simple on one H200 (session 33); on the 2-core CPU, with MJX's routines, 7.9k against 7.2k
  (simple, batch 128). ``"unrolled"`` is MJX's CG (3 iterations)
  with its while loop traced in straight-line code, the same computation as stock (bit-identical on
  CPU); on one H100 1.97M against stock's 1.22M physics steps/s on simple. CG-3 had been chosen over
  Newton on the CPU (complex 2.5k steps/s with Newton-1 -> 3.3k, simple 8.1k -> 10.4k; Newton forms
  and factors an nv x nv Hessian).
- Euler, 10 ms step (the smallest step for MuJoCo's default 20 ms contact time constant), 5 substeps
  per 50 ms control step; joint damping integrated implicitly (``eulerdamp``). Explicit damping would
  be stable (``h * damping / armature <= 1.5 < 2``) and 7-8% faster on the H100, but its arm tips
  stray 1.6x (simple) to 2.8x (complex) farther from a converged reference
  (``benchmarks/eulerdamp_probe.py``); armature keeps the short distal links stable under the 10 ms
  step. ``jacobian`` auto (sparse for nv >= 60): dense was 25% slower on CPU for complex and, with the
  unrolled loop, 11% slower on the H100 for simple.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from tamarl_jax.envs.scene_config import (
    ARM_TYPES,
    NIMBLE,
    REACHER,
    SCENARIO_NAMES,
    STUDY_SCENARIOS,
    ArmType,
    Mount,
    Obstacle,
    SceneConfig,
    make_scene_config,
)


# --------------------------------------------------------------------------- MJCF
def _v(x) -> str:
    if isinstance(x, str):
        return x
    if isinstance(x, bool | int | np.integer):
        return str(int(x))
    if np.ndim(x):
        return " ".join(f"{float(v):.6g}" for v in np.ravel(x))
    return f"{float(x):.6g}"


def _tag(tag: str, close: bool = True, /, **attrs) -> str:
    body = " ".join(f'{k.rstrip("_")}="{_v(v)}"' for k, v in attrs.items() if v is not None)
    return f"<{tag} {body}{'/' if close else ''}>"


@dataclass(frozen=True)
class _Static:
    """A static collision geom in its own jointless body, with a bounding capsule for reach checks."""

    name: str
    attrs: dict
    seg: tuple[np.ndarray, np.ndarray]  # bounding capsule axis end points
    radius: float  # bounding capsule radius (the geom lies inside it)
    shift: float = 0.0  # m: how far the geom may be moved at run time (a mocap body when > 0)


def _static_geoms(cfg: SceneConfig) -> list[_Static]:
    zc, hc = cfg.casing_center_z, cfg.casing_half_height
    out = [
        _Static("casing", dict(type="capsule", pos=(0, 0, zc), size=(cfg.casing_radius, hc),
                               rgba=(0.55, 0.57, 0.6, 1)),
                (np.array([0, 0, zc - hc]), np.array([0, 0, zc + hc])), cfg.casing_radius),
    ]  # fmt: skip
    for j, ob in enumerate(cfg.obstacles):
        pos, axis = np.asarray(ob.pos, float), np.asarray(ob.axis, float) / np.linalg.norm(ob.axis)
        if ob.kind in ("capsule", "cylinder"):
            seg, r = (pos - ob.size[1] * axis, pos + ob.size[1] * axis), ob.size[0]
        else:  # sphere, box: the circumscribed sphere
            seg, r = (pos, pos), float(np.linalg.norm(ob.size))
        attrs = dict(type=ob.kind, pos=ob.pos, size=ob.size, zaxis=ob.axis, rgba=(0.45, 0.45, 0.5, 1))
        out.append(_Static(f"obstacle{j}", attrs, seg, r, cfg.obstacle_shift))
    for i, arm in enumerate(cfg.arm_types):
        base, _ = cfg.mount_frame(i)
        top = base[2] - arm.link_radius - 0.04
        if top > 0.04:  # raised mounts stand on a post
            a, b = np.array([base[0], base[1], 0.0]), np.array([base[0], base[1], top])
            attrs = dict(type="capsule", fromto=(*a, *b), size=0.03, rgba=(0.35, 0.35, 0.4, 1))
            out.append(_Static(f"pedestal{i}", attrs, (a, b), 0.03))
    return out


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = np.clip((p - a) @ ab / max(ab @ ab, 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + t * ab)))


def contact_exclusions(cfg: SceneConfig) -> list[tuple[str, str]]:
    """(static body, link body) pairs that can never touch in any configuration: excluded from MJX.

    All of link j lies within ``(j + 1) * link_length + link_radius`` of its arm's base point, so a
    static geom whose bounding capsule is farther than that from the base point is out of reach. A
    movable obstacle (``obstacle_shift > 0``) counts as that much closer.
    """
    out = []
    for st in _static_geoms(cfg):
        for i, arm in enumerate(cfg.arm_types):
            gap = _segment_distance(cfg.mount_frame(i)[0], *st.seg) - st.radius - st.shift
            for j in range(arm.n_links):
                if gap > (j + 1) * arm.link_length + arm.link_radius + 0.005:
                    out.append((f"static_{st.name}", f"arm{i}_link{j}"))
    if not cfg.floor_contacts:
        return out
    for i, arm in enumerate(cfg.arm_types):
        height = cfg.mount_frame(i)[0][2]
        out += [("static_floor", f"arm{i}_link{j}") for j in range(arm.n_links)
                if height > (j + 1) * arm.link_length + arm.link_radius + 0.005]  # fmt: skip
    return out


def build_mjcf(cfg: SceneConfig) -> str:
    """The scene as an MJCF string (no asset files)."""
    mcp, mgp = cfg.contact_bounds()
    on = cfg.arm_obstacle_contacts
    flags = dict(frictionloss="disable", contact=None if on else "disable")
    flags["eulerdamp"] = None if cfg.eulerdamp else "disable"
    cd = cfg.contact_condim
    ln = [
        f'<mujoco model="tamarl_{cfg.name}">',
        _tag("compiler", angle="radian", autolimits="true"),
        _tag(
            "option",
            False,
            timestep=cfg.timestep,
            integrator=cfg.integrator,
            solver=cfg.solver,
            iterations=cfg.iterations,
            ls_iterations=cfg.ls_iterations,
            jacobian=cfg.jacobian,
            gravity=(0, 0, 0.0 - cfg.gravity),
            cone="pyramidal",
        ),
        _tag("flag", **flags),
        "</option>",
        "<custom>",
        _tag("numeric", name="max_contact_points", data=mcp),
        _tag("numeric", name="max_geom_pairs", data=mgp) if mgp >= 0 else "",
        "</custom>",
        '<visual><global offwidth="640" offheight="480"/></visual>',
        "<default>",
        _tag("geom", contype=0, conaffinity=int(on), condim=cd, rgba=(0.6, 0.6, 0.65, 1)),
        '<default class="arm">',
        _tag("geom", type="capsule", contype=int(on), conaffinity=0, condim=cd),
        _tag("joint", type="hinge", limited="false"),
        "</default>",
        '<default class="visual">',
        _tag("geom", contype=0, conaffinity=0, group=1),
        "</default>",
        "</default>",
        "<worldbody>",
        _tag("light", pos=(0, 0, 3), dir=(0, 0, -1), directional="true"),
        _tag("camera", name="overview", pos=(1.6, -1.6, 1.5), xyaxes=(1, 1, 0, -0.35, 0.35, 0.87)),
    ]
    ln.append(_tag("body", False, name="static_floor"))
    floor = dict(type="plane", size=(2, 2, 0.05), rgba=(0.3, 0.32, 0.35, 1))
    ln += [_tag("geom", name="floor", conaffinity=int(on and cfg.floor_contacts), **floor), "</body>"]
    for st in _static_geoms(cfg):
        ln += [
            _tag("body", False, name=f"static_{st.name}", mocap="true" if st.shift > 0 else None),
            _tag("geom", name=st.name, **st.attrs),
            "</body>",
        ]
    for k, p in enumerate(cfg.target_positions()):
        ln.append(_tag("site", name=f"target{k}", pos=p, size=0.015, rgba=(0.1, 0.9, 0.2, 1)))
    for i, arm in enumerate(cfg.arm_types):
        ln += _arm_mjcf(cfg, i, arm)
    ln.append("</worldbody>")
    if on:
        ln.append("<contact>")
        ln += [_tag("exclude", body1=b1, body2=b2) for b1, b2 in contact_exclusions(cfg)]
        ln.append("</contact>")
    ln.append("<actuator>")
    for i, arm in enumerate(cfg.arm_types):
        for links in arm.section_links():
            lim = arm.max_bend / len(links)
            for j in links:
                for ax in "xy":
                    ln.append(
                        _tag(
                            "general",
                            name=f"arm{i}_a{j}{ax}",
                            joint=f"arm{i}_j{j}{ax}",
                            biastype="affine",
                            gainprm=arm.kp + arm.joint_stiffness,
                            biasprm=(0, -arm.kp, 0),
                            ctrlrange=(-lim, lim),
                        )
                    )
    ln += ["</actuator>", "</mujoco>"]
    return _indent([line for line in ln if line])


def _indent(lines: list[str]) -> str:
    out, depth = [], 0
    for line in lines:
        depth -= line.startswith("</")
        out.append("  " * depth + line)
        depth += not line.startswith("</") and not line.endswith("/>") and "</" not in line
    return "\n".join(out) + "\n"


def _arm_mjcf(cfg: SceneConfig, i: int, arm: ArmType) -> list[str]:
    """Base body, nested link bodies with two hinges each, tip site."""
    base, rot = cfg.mount_frame(i)
    ln = []
    ln.append(_tag("body", False, name=f"arm{i}_base", pos=base, xyaxes=(*rot[:, 0], *rot[:, 1])))
    ln.append(
        _tag(
            "geom",
            class_="visual",
            type="cylinder",
            size=(1.8 * arm.link_radius, 0.01),
            rgba=(0.2, 0.2, 0.2, 1),
        )
    )
    length = arm.link_length
    for j in range(arm.n_links):
        ln.append(
            _tag("body", False, name=f"arm{i}_link{j}", pos=(0, 0, length if j else 0), childclass="arm")
        )
        for ax, axis in (("x", (0, 1, 0)), ("y", (-1, 0, 0))):
            ln.append(
                _tag(
                    "joint",
                    name=f"arm{i}_j{j}{ax}",
                    axis=axis,
                    stiffness=arm.joint_stiffness,
                    damping=arm.joint_damping,
                    armature=arm.armature,
                )
            )
        ln.append(
            _tag(
                "geom",
                name=f"arm{i}_g{j}",
                fromto=(0, 0, 0, 0, 0, length),
                size=arm.link_radius,
                density=arm.density,
                rgba=arm.rgba,
            )
        )
    ln.append(_tag("site", name=f"arm{i}_tip", pos=(0, 0, length), size=0.01))
    ln += ["</body>"] * (arm.n_links + 1)
    return ln


# --------------------------------------------------------------------------- index
@struct.dataclass
class SceneIndex:
    """Index arrays into the model (numpy; -1 pads). N arms, S = most links, C = 2 * most sections.

    Command ``c`` of an arm drives the x-joints (c even) or y-joints (c odd) of section ``c // 2``.
    ``centerline_ids`` index ``concat(xpos, site_xpos)``: base point, link end points, the tip
    repeated for padded links (zero-length segments, masked out by ``segment_mask``).
    """

    n_links: np.ndarray  # [N]
    n_sections: np.ndarray  # [N]
    segment_mask: np.ndarray  # [N, S] bool: link j of arm i exists
    body_ids: np.ndarray  # [N, S] link bodies
    geom_ids: np.ndarray  # [N, S] link capsules
    tip_site_ids: np.ndarray  # [N]
    centerline_ids: np.ndarray  # [N, S + 1]
    qpos_adr: np.ndarray  # [N, S, 2] (x, y joint of every link)
    qvel_adr: np.ndarray  # [N, S, 2]
    actuator_ids: np.ndarray  # [N, S, 2]
    link_section: np.ndarray  # [N, S]
    command_actuators: np.ndarray  # [N, C, L]: actuators driven by each command (L = most links/section)
    command_limit: np.ndarray  # [N, C] max |command| (0 on padding)
    command_mask: np.ndarray  # [N, C] bool
    max_bend_rate: np.ndarray  # [N]
    actuator_arm: np.ndarray  # [nu]  ctrl[a] = commands[actuator_arm[a], actuator_command[a]] * scale[a]
    actuator_command: np.ndarray  # [nu]
    actuator_scale: np.ndarray  # [nu]
    actuator_qpos_adr: np.ndarray  # [nu] qpos address of each actuator's joint
    target_site_ids: np.ndarray  # [K]
    target_pos: np.ndarray  # [K, 3]
    obstacle_body_ids: np.ndarray  # [M] body of every SceneConfig obstacle
    obstacle_geom_ids: np.ndarray  # [M]
    obstacle_mocap_ids: np.ndarray  # [M] index into data.mocap_pos (-1: fixed, obstacle_shift == 0)
    obstacle_pos: np.ndarray  # [M, 3] nominal centres (SceneConfig obstacles' pos)
    base_pos: np.ndarray  # [N, 3]
    base_rot: np.ndarray  # [N, 3, 3] columns: inward x, tangential y, arm axis z
    link_length: np.ndarray  # [N] m
    arm_type_names: tuple[str, ...] = struct.field(pytree_node=False, default=())
    nbody: int = struct.field(pytree_node=False, default=0)

    @property
    def num_arms(self) -> int:
        return self.n_links.shape[0]

    @property
    def max_links(self) -> int:
        return self.segment_mask.shape[1]

    @property
    def max_commands(self) -> int:
        return self.command_mask.shape[1]


def build_model(cfg: SceneConfig) -> tuple[mujoco.MjModel, SceneIndex]:
    """Compile the scene; return the C model and the index arrays the env needs."""
    m = mujoco.MjModel.from_xml_string(build_mjcf(cfg))
    return m, _make_index(m, cfg)


def _make_index(m: mujoco.MjModel, cfg: SceneConfig) -> SceneIndex:
    nid = lambda t, s: mujoco.mj_name2id(m, t, s)
    OBJ = mujoco.mjtObj
    n = cfg.num_arms
    s_max = max(a.n_links for a in cfg.arm_types)
    c_max = 2 * max(a.n_sections for a in cfg.arm_types)
    l_max = max(len(s) for a in cfg.arm_types for s in a.section_links())
    full = lambda shape, v=-1, dt=np.int32: np.full(shape, v, dt)
    body, geom, sec = full((n, s_max)), full((n, s_max)), full((n, s_max))
    qpa, qva, act = full((n, s_max, 2)), full((n, s_max, 2)), full((n, s_max, 2))
    cmd_act, cmd_lim = full((n, c_max, l_max)), full((n, c_max), 0.0, np.float32)
    tips, cl = full(n), full((n, s_max + 1))
    act_arm, act_cmd, act_scale = full(m.nu), full(m.nu), full(m.nu, 0.0, np.float32)
    for i, arm in enumerate(cfg.arm_types):
        tips[i] = nid(OBJ.mjOBJ_SITE, f"arm{i}_tip")
        for s, links in enumerate(arm.section_links()):
            cmd_lim[i, 2 * s : 2 * s + 2] = arm.max_bend
            for li, j in enumerate(links):
                body[i, j] = nid(OBJ.mjOBJ_BODY, f"arm{i}_link{j}")
                geom[i, j] = nid(OBJ.mjOBJ_GEOM, f"arm{i}_g{j}")
                sec[i, j] = s
                for a, ax in enumerate("xy"):
                    jid = nid(OBJ.mjOBJ_JOINT, f"arm{i}_j{j}{ax}")
                    aid = nid(OBJ.mjOBJ_ACTUATOR, f"arm{i}_a{j}{ax}")
                    qpa[i, j, a], qva[i, j, a], act[i, j, a] = m.jnt_qposadr[jid], m.jnt_dofadr[jid], aid
                    cmd_act[i, 2 * s + a, li] = aid
                    act_arm[aid], act_cmd[aid], act_scale[aid] = i, 2 * s + a, 1.0 / len(links)
        cl[i, : arm.n_links] = body[i, : arm.n_links]
        cl[i, arm.n_links :] = m.nbody + tips[i]
    if (act_arm < 0).any() or (cl < 0).any():
        raise AssertionError("scene index incomplete: MJCF names and index out of sync")
    frames = [cfg.mount_frame(i) for i in range(n)]
    ob_body = [nid(OBJ.mjOBJ_BODY, f"static_obstacle{j}") for j in range(len(cfg.obstacles))]
    ob_body = np.array(ob_body, np.int32)
    n_links = np.array([a.n_links for a in cfg.arm_types], np.int32)
    return SceneIndex(
        n_links=n_links,
        n_sections=np.array([a.n_sections for a in cfg.arm_types], np.int32),
        segment_mask=np.arange(s_max)[None, :] < n_links[:, None],
        body_ids=body,
        geom_ids=geom,
        tip_site_ids=tips,
        centerline_ids=cl,
        qpos_adr=qpa,
        qvel_adr=qva,
        actuator_ids=act,
        link_section=sec,
        command_actuators=cmd_act,
        command_limit=cmd_lim,
        command_mask=cmd_lim > 0,
        max_bend_rate=np.array([a.max_bend_rate for a in cfg.arm_types], np.float32),
        actuator_arm=act_arm,
        actuator_command=act_cmd,
        actuator_scale=act_scale,
        actuator_qpos_adr=m.jnt_qposadr[m.actuator_trnid[:, 0]].astype(np.int32),
        target_site_ids=np.array(
            [nid(OBJ.mjOBJ_SITE, f"target{k}") for k in range(cfg.num_targets)], np.int32
        ),
        target_pos=cfg.target_positions().astype(np.float32),
        obstacle_body_ids=ob_body,
        obstacle_geom_ids=m.body_geomadr[ob_body].astype(np.int32),
        obstacle_mocap_ids=m.body_mocapid[ob_body].astype(np.int32),
        obstacle_pos=np.array([ob.pos for ob in cfg.obstacles], np.float32).reshape(-1, 3),
        base_pos=np.stack([f[0] for f in frames]).astype(np.float32),
        base_rot=np.stack([f[1] for f in frames]).astype(np.float32),
        link_length=np.array([a.link_length for a in cfg.arm_types], np.float32),
        arm_type_names=tuple(a.name for a in cfg.arm_types),
        nbody=m.nbody,
    )


# --------------------------------------------------------------------------- jit-able helpers
def centerlines(data, index: SceneIndex) -> jnp.ndarray:
    """[N, S + 1, 3] arm centerlines (base point, link ends; tip repeated on padding) from ``mjx.Data``.

    Also accepts ``mujoco.MjData``. Positions are those of the last kinematics pass (after
    ``mjx.step`` they belong to the qpos *before* the step's integration, as in MuJoCo).
    """
    points = jnp.concatenate([jnp.asarray(data.xpos), jnp.asarray(data.site_xpos)], axis=0)
    return points[index.centerline_ids]


def centerline_mask(index: SceneIndex) -> np.ndarray:
    """[N, S] bool: segment j of arm i (from point j to j + 1) is a real link."""
    return index.segment_mask


def tip_positions(data, index: SceneIndex) -> jnp.ndarray:
    """[N, 3] arm tip sites."""
    return jnp.asarray(data.site_xpos)[index.tip_site_ids]


def clip_commands(commands: jnp.ndarray, index: SceneIndex) -> jnp.ndarray:
    """Clip section commands [..., N, C] to each arm's ``max_bend``; padded commands become 0."""
    return jnp.clip(commands, -index.command_limit, index.command_limit)


def applied_commands(mode: str, action: jax.Array, prev: jax.Array, limit, rate, gain=None) -> jax.Array:
    """The section commands [N, C] (rad) a step applies, before the safety layer (:mod:`.env` doc, step 2).

    ``mode`` is ``EnvConfig.command_mode``; ``action`` the agents' commands (clipped to [-1, 1]);
    ``prev`` the previous applied commands; ``limit`` [N, C] the bend limits (0 on padding);
    ``rate`` [N, 1] the largest change per step; ``gain`` [N, 1] the actuator-fault factors or None.
    """
    a = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
    if mode == "rate":  # the bend's change this step; a fault slows the arm
        step = a * rate if gain is None else a * rate * gain
        return jnp.clip(prev + step, -limit, limit)
    cmd = prev + jnp.clip(a * limit - prev, -rate, rate)
    return cmd if gain is None else cmd * gain  # a fault weakens the arm


def executed_action(mode: str, commands: jax.Array, prev: jax.Array, limit, rate, gain=None) -> jax.Array:
    """The action in [-1, 1] that :func:`applied_commands` turns into ``commands`` from ``prev``.

    Why: where the safety layer replaced an arm's command, this is what the arm did instead (a hold is
    0 in ``"rate"`` mode), for learners that replay executed rather than commanded actions. Exact where
    that action lies in [-1, 1] (a retract of more than one step's rate is clipped) and, in
    ``"absolute"`` mode, where the change stayed within the rate limit. 0 on padding (``limit`` 0).
    """
    c = jnp.asarray(commands, jnp.float32)
    if mode == "rate":
        scale = rate if gain is None else rate * gain
        a = (c - prev) / jnp.where(scale > 0, scale, 1.0)
    else:
        scale = limit if gain is None else limit * gain
        a = c / jnp.where(scale > 0, scale, 1.0)
    return jnp.where(limit > 0, jnp.clip(a, -1.0, 1.0), 0.0)


def section_commands_to_ctrl(commands: jnp.ndarray, index: SceneIndex) -> jnp.ndarray:
    """Section commands [..., N, C] (rad, per section and axis) -> actuator ctrl [..., nu].

    Clips to the limits, then gives every joint of a section its share: command / links in section.
    """
    cmd = clip_commands(commands, index)
    return cmd[..., index.actuator_arm, index.actuator_command] * index.actuator_scale


def current_commands(qpos: jnp.ndarray, index: SceneIndex) -> jnp.ndarray:
    """The section commands [N, C] whose unloaded shape is closest to ``qpos`` (least squares per
    section: each joint is command x its scale, so command = sum(scale q) / sum(scale^2), the sum of
    the section's joint angles for equal shares), clipped to the limits. The inverse of
    :func:`commanded_qpos` on shapes it can make: what "stop where you are" commands."""
    q = jnp.asarray(qpos)[index.actuator_qpos_adr]  # one environment: qpos [nq]
    # The least-squares weights are the scene's constants (numpy, at trace time): one small matmul per
    # step, no scatter-add (whose atomics are slow and run-to-run nondeterministic on a GPU).
    shape = index.command_limit.shape
    flat = np.ravel_multi_index((index.actuator_arm, index.actuator_command), shape)
    scale = np.asarray(index.actuator_scale, np.float64)
    den = np.bincount(flat, scale * scale, minlength=int(np.prod(shape)))
    weights = np.zeros((len(flat), den.size))
    weights[np.arange(len(flat)), flat] = scale / den[flat]  # padded commands get no actuator: 0
    cmd = (q @ jnp.asarray(weights, q.dtype)).reshape(shape)
    return clip_commands(cmd, index)


def commanded_qpos(commands: jnp.ndarray, index: SceneIndex, qpos0: jnp.ndarray) -> jnp.ndarray:
    """qpos [..., nq] that section commands [..., N, C] settle to without load (forward-kinematics input).

    Each actuator's servo has its unloaded equilibrium at ``q = ctrl`` (see the module doc), so the
    commanded joint angles are the ctrl values written to the actuated joints' qpos addresses.
    """
    ctrl = section_commands_to_ctrl(commands, index)
    qpos = jnp.broadcast_to(jnp.asarray(qpos0, ctrl.dtype), ctrl.shape[:-1] + (qpos0.shape[-1],))
    return qpos.at[..., index.actuator_qpos_adr].set(ctrl)


def contact_geoms(cfg: SceneConfig, m: mujoco.MjModel) -> np.ndarray:
    """Ids of the static (world-fixed or mocap) geoms that arms may touch (empty when contacts are off)."""
    b = m.geom_bodyid
    static = (m.body_weldid[b] == 0) | (m.body_mocapid[b] >= 0)
    ids = [g for g in range(m.ngeom) if static[g] and m.geom_conaffinity[g]]
    return np.array(ids if cfg.arm_obstacle_contacts else [], np.int32)


__all__ = [
    "ARM_TYPES",
    "NIMBLE",
    "REACHER",
    "SCENARIO_NAMES",
    "STUDY_SCENARIOS",
    "ArmType",
    "Mount",
    "Obstacle",
    "SceneConfig",
    "SceneIndex",
    "applied_commands",
    "executed_action",
    "build_mjcf",
    "build_model",
    "centerline_mask",
    "centerlines",
    "clip_commands",
    "commanded_qpos",
    "current_commands",
    "contact_exclusions",
    "contact_geoms",
    "make_scene_config",
    "section_commands_to_ctrl",
    "tip_positions",
]
