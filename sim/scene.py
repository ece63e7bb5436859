"""The PREFAIL scene, generated as MJCF in code: a UR5 (CB3) carrying a flat panel with a free object.

Kinematics, masses and limits follow the UR5 ROS description and the UR5 CB3 manual (ROS description offsets, solid-cylinder inertias,
affine PD actuators as in MuJoCo Menagerie with 150 / 28 N m torque limits). Gravity compensation is
routed through the actuators (``actuatorgravcomp``), so it counts against the torque limits as a real
UR controller's model-based feed-forward would.

Solver settings, chosen for MJX speed and stability:

- Newton solver, few iterations (``PhysicsConfig``), pyramidal cone (on a still tilted panel it slides
  at 0.99-1.21 x mu g and creeps 0.05 mm/s; the elliptic cone at 1.2-1.46 x mu g, 1.3 mm/s: README,
  "Solver settings"), Euler integrator (``implicitfast`` blew the object up at the first motion),
  ``eulerdamp`` off.
- Only explicit contact pairs (object-carrier, object-floor); every other geom has contype 0, so MJX
  collides exactly two pairs per world. The arm never reaches the floor on the sampled waypoints, so
  no carrier-floor pair is needed; the falling object passes through arm links (they have no contacts).
- Warm start disabled: a frame's state is then exactly (qpos, qvel), so a replay from a saved frame
  reproduces the rollout bit for bit on C MuJoCo (and the MJX solver does not depend on hidden state).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import mujoco
import numpy as np

from prefail_jax.sim import shapes
from prefail_jax.sim.config import SimConfig

JOINT_NAMES = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
ARM_DOF = 6
# The servo gains, armature and torque limits are SimConfig.servo (sim.config.ServoConfig).
HOME_QPOS = np.array([-math.pi / 2, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0])
OBJECT_FLOOR_FRICTION = 0.8
INITIAL_GAP = 2e-4  # metres between object and panel at reset, so no contact starts in penetration

# (name, parent offset, child frame quaternion, joint axis, mass, COM, (radius, length)) per link.
_Q_PITCH = "0.70710678 0 0.70710678 0"
_LINKS = (
    ("shoulder_link", "0 0 0.089159", "1 0 0 0", "0 0 1", 3.7, (0, 0, 0), (0.06, 0.15)),
    ("upper_arm_link", "0 0.13585 0", _Q_PITCH, "0 1 0", 8.393, (0, 0, 0.2125), (0.06, 0.425)),
    ("forearm_link", "0 -0.1197 0.425", "1 0 0 0", "0 1 0", 2.275, (0, 0, 0.196), (0.05, 0.392)),
    ("wrist_1_link", "0 0 0.39225", _Q_PITCH, "0 1 0", 1.219, (0, 0, 0), (0.04, 0.12)),
    ("wrist_2_link", "0 0.093 0", "1 0 0 0", "0 0 1", 1.219, (0, 0, 0), (0.04, 0.12)),
    ("wrist_3_link", "0 0 0.09465", "1 0 0 0", "0 1 0", 0.1879, (0, 0, 0), (0.04, 0.04)),
)


def _cylinder_inertia(mass: float, radius: float, length: float) -> str:
    axial = 0.5 * mass * radius**2
    transverse = mass * (3 * radius**2 + length**2) / 12.0
    return f"{transverse:.6g} {transverse:.6g} {axial:.6g}"


def _fmt(v) -> str:
    return " ".join(f"{x:.9g}" for x in np.ravel(v))


MIXED = "mixed"
"""The scene of every family at once (``compile_scene(cfg, MIXED)``): one object body holding one geom per
family of ``object.families``, each with its own carrier and floor pairs; a world switches off the
pairs of the families it is not (``world.physics_updates``: pair margin ``PAIR_OFF``), so one MJX model
simulates every bucket (``LabelConfig.mixed``). MJX collides every pair and counts a contact only
within its margin, so the forces are each bucket's own scene's (tests/test_scene.py); C MuJoCo's
convex collider reports the overlapping geoms' contacts shifted by the margin, so the native runner
refuses this scene. On an H100 a world's frame costs 1.5x a bucket's (it collides every geom):
benchmarks/results/gpu_h100_2026-12-22c.md."""
PAIR_OFF = -1.0e3
"""Pair margin (m) of a switched-off object pair: contacts count only within -1 km of touching."""


def _object_xml(cfg: SimConfig, family: str) -> tuple[str, str, str]:
    """(asset, geom, contact pairs) of the object: a box at its largest size, the family's mesh, or
    (``MIXED``) one geom of each family, named ``object_<family>``, each with its pairs."""
    if family == MIXED:
        parts = [_object_xml(cfg, f) for f in cfg.object.families]
        rename = lambda x, f: x.replace('"object"', f'"object_{f}"').replace(
            "object_mesh", f"object_mesh_{f}").replace('"object_carrier"', f'"object_carrier_{f}"').replace(
            '"object_floor"', f'"object_floor_{f}"')
        return tuple("".join(rename(p[i], f) for p, f in zip(parts, cfg.object.families)) for i in range(3))
    solref = f"{cfg.physics.contact_timeconst} 1"
    mu = OBJECT_FLOOR_FRICTION
    pairs = (f'<pair name="object_carrier" geom1="object" geom2="carrier" condim="3" solref="{solref}" '
             'friction="0.6 0.6 0.005 0.0001 0.0001"/>'
             f'<pair name="object_floor" geom1="object" geom2="floor" condim="3" solref="{solref}" '
             f'friction="{mu} {mu} 0.005 0.0001 0.0001"/>')
    if family == "box":
        h = cfg.object.box_half_size[1]
        return "", f'<geom name="object" type="box" size="{h} {h} {h}"/>', pairs
    mesh = shapes.mesh_shape(family, cfg.object.hull_seed)
    return (f'<mesh name="object_mesh" vertex="{_fmt(mesh.vertices)}" maxhullvert="32"/>',
            '<geom name="object" type="mesh" mesh="object_mesh"/>', pairs)


def _arm_xml(cfg: SimConfig) -> str:
    """The UR5's six nested link bodies, each with its joint and a visual capsule (left open)."""
    arm, servo = [], cfg.servo
    for i, (name, pos, quat, axis, mass, com, (radius, length)) in enumerate(_LINKS):
        joint = JOINT_NAMES[i]
        arm.append(
            f'<body name="{name}" pos="{pos}" quat="{quat}" gravcomp="1">'
            f'<inertial pos="{_fmt(com)}" mass="{mass}" diaginertia="{_cylinder_inertia(mass, radius, length)}"/>'
            f'<joint name="{joint}" axis="{axis}" armature="{servo.armature[i]}" actuatorfrcrange="{-servo.torque_limit[i]} {servo.torque_limit[i]}" actuatorgravcomp="true"/>'
            f'<geom class="visual" type="capsule" size="{radius * 0.8}" fromto="0 0 0 {_fmt(2 * np.array(com) if any(com) else (0, 0, 0.01))}"/>')
    return "".join(arm)


def _carrier_xml(cfg: SimConfig) -> str:
    """The flange with the carrier panel, compiled at its largest size (worlds shrink it through
    geom_size, so bounding radii stay conservative)."""
    pan = cfg.panel
    half_t = pan.thickness / 2
    panel_size = f"{pan.half_size_x[1]} {pan.half_size_y[1]} {half_t}"
    return ('<body name="flange" pos="0 0.0823 0" quat="0.70710678 -0.70710678 0 0" gravcomp="1">'
            '<site name="ee"/>'
            f'<body name="carrier" pos="0 0 {half_t}" gravcomp="1">'
            f'<inertial pos="0 0 0" mass="{pan.mass}" diaginertia="{_cylinder_inertia(pan.mass, 0.12, 0.01)}"/>'
            f'<geom name="carrier" type="box" size="{panel_size}" rgba="0.8 0.3 0.5 1"/>'
            '</body></body>')


def _actuators_xml(cfg: SimConfig) -> str:
    """One PD position actuator per joint (``cfg.servo``: gains and torque limits)."""
    kp, kd, limit = cfg.servo.kp, cfg.servo.kd, cfg.servo.torque_limit
    return "".join(
        f'<general name="{j}" joint="{j}" gainprm="{kp[i]}" biastype="affine" biasprm="0 {-kp[i]} {-kd[i]}" '
        f'forcerange="{-limit[i]} {limit[i]}"/>' for i, j in enumerate(JOINT_NAMES))


def _materials_xml(cfg: SimConfig) -> str:
    """The floor textures the renderer may pick from (``visual.num_floor_textures``)."""
    return "".join(
        f'<texture name="floor_tex{i}" type="2d" builtin="{b}" rgb1="{r1}" rgb2="{r2}" width="64" height="64"/>'
        f'<material name="floor_mat{i}" texture="floor_tex{i}" texrepeat="4 4" reflectance="0.1"/>'
        for i, (b, r1, r2) in enumerate(FLOOR_TEXTURES[: cfg.visual.num_floor_textures]))


def scene_xml(cfg: SimConfig, family: str) -> str:
    """The MJCF of the scene with an object of ``family`` (box geometry at its largest size; ``MIXED``:
    one object geom of every family)."""
    ph, vis = cfg.physics, cfg.visual
    assets, object_geom, pairs = _object_xml(cfg, family)
    arm, carrier, tail = _arm_xml(cfg), _carrier_xml(cfg), "</body>" * len(_LINKS)
    actuators, materials = _actuators_xml(cfg), _materials_xml(cfg)
    fovy = vis.camera_fovy_deg
    return f"""
<mujoco model="prefail_ur5_{family}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{ph.timestep:.10g}" integrator="Euler" solver="Newton" cone="pyramidal"
          impratio="{ph.impratio}" iterations="{ph.solver_iterations}" ls_iterations="{ph.ls_iterations}">
    <flag eulerdamp="disable" warmstart="disable"/>
  </option>
  <default><default class="visual"><geom contype="0" conaffinity="0" group="1" rgba="0.6 0.6 0.65 1"/></default>
    <geom contype="0" conaffinity="0"/></default>
  <visual><global offwidth="{max(640, vis.image_size)}" offheight="{max(480, vis.image_size)}"/></visual>
  <asset>{materials}{assets}</asset>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="floor_mat0"/>
    <camera name="top" pos="{_fmt(vis.top_camera_pos)}" xyaxes="0 -1 0 1 0 0" fovy="{fovy}"/>
    <camera name="side" pos="{_fmt(vis.side_camera_pos)}" xyaxes="0 1 0 0 0 1" fovy="{fovy}"/>
    <body name="base_link"><geom class="visual" type="cylinder" size="0.075 0.045" pos="0 0 0.045"/>
      {arm}{carrier}{tail}
    </body>
    <body name="object" pos="0 0 1"><freejoint name="object"/>
      <!-- A non-zero compiled COM offset keeps the body out of MuJoCo's "inertia frame equals body
           frame" fast path, so the per-world COM offsets written into body_ipos take effect. -->
      <inertial pos="1e-4 0 0" mass="0.5" diaginertia="1e-4 1e-4 1e-4"/>
      {object_geom}
    </body>
  </worldbody>
  <contact>{pairs}</contact>
  <actuator>{actuators}</actuator>
</mujoco>"""


FLOOR_TEXTURES = (
    ("checker", "0.45 0.45 0.45", "0.3 0.3 0.3"),
    ("checker", "0.55 0.42 0.3", "0.4 0.3 0.2"),
    ("gradient", "0.5 0.55 0.6", "0.2 0.22 0.25"),
    ("checker", "0.35 0.4 0.35", "0.25 0.3 0.25"),
    ("flat", "0.5 0.5 0.45", "0.5 0.5 0.45"),
    ("gradient", "0.6 0.5 0.4", "0.3 0.25 0.2"),
    ("checker", "0.6 0.6 0.62", "0.5 0.5 0.52"),
    ("flat", "0.3 0.32 0.35", "0.3 0.32 0.35"),
) * 2
"""The floor textures a scenario draws from (``Scenario.floor_texture`` indexes the first
``visual.num_floor_textures``): MuJoCo builtin, first and second RGB; the scene's XML and the JAX renderer
read this one table."""


@dataclasses.dataclass(frozen=True)
class SceneInfo:
    """Compiled model of one shape bucket plus the indices and geometry the simulator needs."""

    family: str
    model: mujoco.MjModel
    arm_qpos_adr: np.ndarray
    arm_dof_adr: np.ndarray
    object_qpos_adr: int
    object_dof_adr: int
    object_body: int
    carrier_body: int
    flange_body: int
    object_geom: int
    carrier_geom: int
    floor_geom: int
    pair_object_carrier: int
    pair_object_floor: int
    ee_site: int
    object_vertices: np.ndarray
    """Object vertices in the object body frame (box: the 8 corners at unit half-size)."""
    object_bottom: float
    """Depth of the object's lowest point below its body origin, for resting it on the panel (box:
    per unit half-size)."""
    unit_inertia: np.ndarray
    """Solid-body diagonal inertia per kg (box: per kg and unit half-size squared, per axis pair)."""
    bucket_geoms: tuple[int, ...] = ()
    """``MIXED``: the object geom of each family of ``object.families`` (the others: empty)."""
    bucket_pairs: tuple[tuple[int, int], ...] = ()
    """``MIXED``: (object-carrier, object-floor) pair of each family (the others: empty)."""

    @property
    def nq(self) -> int:
        return self.model.nq

    @property
    def nv(self) -> int:
        return self.model.nv


def _config_key(cfg: SimConfig) -> str:
    import json
    sections = cfg.to_dict()  # once: the twin asks for a key per restart and bucket
    return json.dumps({k: sections[k] for k in ("physics", "panel", "object", "visual", "servo")}, sort_keys=True)


@functools.lru_cache(maxsize=32)
def _compile(cfg_key: str, family: str) -> SceneInfo:
    import json
    cfg = SimConfig.from_dict(json.loads(cfg_key))
    model = mujoco.MjModel.from_xml_string(scene_xml(cfg, family))
    name = lambda obj, n: mujoco.mj_name2id(model, obj, n)
    joints = [name(mujoco.mjtObj.mjOBJ_JOINT, j) for j in JOINT_NAMES]
    obj_joint = name(mujoco.mjtObj.mjOBJ_JOINT, "object")
    families = cfg.object.families if family == MIXED else ()
    suffix = f"_{families[0]}" if families else ""
    obj_geom = name(mujoco.mjtObj.mjOBJ_GEOM, "object" + suffix)
    if family == MIXED:  # no one shape: the per-family geometry is each family's own scene's
        verts, bottom, unit_inertia = np.zeros((0, 3)), float("nan"), np.full(3, np.nan)
    elif family == "box":
        verts = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
        bottom = 1.0
        unit_inertia = np.array([2.0, 2.0, 2.0]) / 3.0  # m/3 (b^2 + c^2) at unit half-sizes
    else:
        # MuJoCo moves a mesh into its inertial frame; express its vertices in the body frame.
        mid = model.geom_dataid[obj_geom]
        adr, num = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
        local = model.mesh_vert[adr:adr + num].astype(np.float64)
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, model.geom_quat[obj_geom])
        verts = local @ rot.reshape(3, 3).T + model.geom_pos[obj_geom]
        bottom = float(-verts[:, 2].min())
        unit_inertia = _hull_unit_inertia(cfg, family)
    return SceneInfo(
        family=family, model=model,
        arm_qpos_adr=model.jnt_qposadr[joints].copy(), arm_dof_adr=model.jnt_dofadr[joints].copy(),
        object_qpos_adr=int(model.jnt_qposadr[obj_joint]), object_dof_adr=int(model.jnt_dofadr[obj_joint]),
        object_body=name(mujoco.mjtObj.mjOBJ_BODY, "object"),
        carrier_body=name(mujoco.mjtObj.mjOBJ_BODY, "carrier"),
        flange_body=name(mujoco.mjtObj.mjOBJ_BODY, "flange"),
        object_geom=obj_geom, carrier_geom=name(mujoco.mjtObj.mjOBJ_GEOM, "carrier"),
        floor_geom=name(mujoco.mjtObj.mjOBJ_GEOM, "floor"),
        pair_object_carrier=name(mujoco.mjtObj.mjOBJ_PAIR, "object_carrier" + suffix),
        pair_object_floor=name(mujoco.mjtObj.mjOBJ_PAIR, "object_floor" + suffix),
        ee_site=name(mujoco.mjtObj.mjOBJ_SITE, "ee"),
        object_vertices=verts, object_bottom=bottom, unit_inertia=unit_inertia,
        bucket_geoms=tuple(name(mujoco.mjtObj.mjOBJ_GEOM, f"object_{f}") for f in families),
        bucket_pairs=tuple((name(mujoco.mjtObj.mjOBJ_PAIR, f"object_carrier_{f}"),
                            name(mujoco.mjtObj.mjOBJ_PAIR, f"object_floor_{f}")) for f in families))


def _hull_unit_inertia(cfg: SimConfig, family: str) -> np.ndarray:
    """Inertia per kg of the solid hull about its centroid, from MuJoCo's own mesh inertia."""
    mesh = shapes.mesh_shape(family, cfg.object.hull_seed)
    xml = (f'<mujoco><asset><mesh name="m" vertex="{_fmt(mesh.vertices)}" maxhullvert="32"/></asset>'
           '<worldbody><body><freejoint/><geom type="mesh" mesh="m" mass="1"/></body></worldbody></mujoco>')
    m = mujoco.MjModel.from_xml_string(xml)
    # Principal inertia, re-ordered onto the body axes through the geom frame rotation.
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, m.body_iquat[1])
    full = rot.reshape(3, 3) @ np.diag(m.body_inertia[1]) @ rot.reshape(3, 3).T
    return np.diag(full).copy()


def compile_scene(cfg: SimConfig, family: str) -> SceneInfo:
    """The compiled scene for one shape bucket, or (``MIXED``) for all of them at once (cached per
    configuration and family)."""
    if family != MIXED and family not in cfg.object.families:
        raise ValueError(f"family {family!r} is not in object.families {cfg.object.families}")
    return _compile(_config_key(cfg), family)
