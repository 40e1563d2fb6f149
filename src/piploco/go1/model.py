"""The Go1 MJCF, written from `go1_facts.json`, and the terrain it stands on.

Masses are explicit `<inertial>` elements, so the primitive visual geoms never change the dynamics.
Two collision variants:

* ``feet``: only the four foot spheres collide with the terrain (training default, fast in MJX).
* ``full``: trunk, hips, thighs and calves collide too; the env uses their contacts for termination
  and a collision penalty. MJX collides heightfields with spheres, capsules and boxes only, so the
  trunk's two cylinders become one covering box and each hip cylinder a sphere of its radius.

Solver settings are chosen for MJX speed (MuJoCo's MJX performance notes): Newton with few iterations, pyramidal
cone, Euler integration with ``eulerdamp`` disabled (joint damping is small and explicit at 200 Hz).
"""

from __future__ import annotations

import mujoco
import numpy as np

from piploco.go1.constants import (
    FACTS,
    FOOT_GEOMS,
    JOINT_NAMES,
    NOMINAL_Q,
    START_HEIGHT,
    TORQUE_LIMIT,
    TRUNK_BOX_HALF,
)

COLLISIONS = ("feet", "full")


def _fmt(v) -> str:
    return " ".join(f"{float(x):.7g}" for x in np.atleast_1d(v))


def _collision_geom_xml(g: dict, variant: str) -> str:
    """One facts collision primitive as MJCF (collision + visual), per the variant."""
    is_foot = g["name"] in FOOT_GEOMS
    collides = is_foot or variant == "full"
    size = [s for s in g["size"] if s != 0.0] or [g["size"][0]]
    gtype = g["type"]
    pos, quat = g["pos"], g["quat"]
    name = f' name="{g["name"]}"' if g["name"] else ""
    if gtype == "cylinder" and g["body"] != "trunk" and collides:
        gtype, size = "sphere", [g["size"][0]]  # hip cylinder -> sphere (hfield-compatible)
    if gtype == "cylinder" and g["body"] == "trunk":
        # Drawn as a cylinder; the trunk's collision box is added once per body (see _trunk_box).
        return (
            f'<geom type="cylinder" size="{_fmt(size)}" pos="{_fmt(pos)}" quat="{_fmt(quat)}" '
            f'contype="0" conaffinity="0" group="1" rgba="0.2 0.2 0.22 1"/>'
        )
    flags = 'contype="1" conaffinity="0"' if collides else 'contype="0" conaffinity="0"'
    rgba = "0.1 0.1 0.1 1" if is_foot else "0.75 0.75 0.78 1"
    extra = ' condim="3" priority="1"' if is_foot else ""
    return (
        f'<geom{name} type="{gtype}" size="{_fmt(size)}" pos="{_fmt(pos)}" quat="{_fmt(quat)}" '
        f'{flags}{extra} group="1" rgba="{rgba}"/>'
    )


def _trunk_box(variant: str) -> str:
    flags = 'contype="1" conaffinity="0"' if variant == "full" else 'contype="0" conaffinity="0"'
    return (
        f'<geom name="trunk_collision" type="box" size="{" ".join(map(str, TRUNK_BOX_HALF))}" {flags} group="3" '
        'rgba="0.2 0.2 0.22 0.3"/>'
    )


def _body_xml(
    name: str, children: dict[str, list[str]], variant: str, indent: int, frictionloss: bool, joint_limits: bool
) -> str:
    facts = {b["name"]: b for b in FACTS["bodies"]}
    b = facts[name]
    pad = " " * indent
    lines = [f'{pad}<body name="{name}" pos="{_fmt(b["pos"])}" quat="{_fmt(b["quat"])}">']
    lines.append(
        f'{pad}  <inertial pos="{_fmt(b["inertia_pos"])}" quat="{_fmt(b["inertia_quat"])}" '
        f'mass="{b["mass"]:.7g}" diaginertia="{_fmt(b["diag_inertia"])}"/>'
    )
    for j in FACTS["joints"]:
        if j["body"] != name:
            continue
        if j["type"] == "free":
            lines.append(f'{pad}  <freejoint name="{j["name"]}"/>')
        else:
            lines.append(
                f'{pad}  <joint name="{j["name"]}" type="hinge" axis="{_fmt(j["axis"])}" '
                f'range="{_fmt(j["range"])}" armature="{j["armature"]}" damping="{j["damping"]}" '
                f'frictionloss="{j["frictionloss"] if frictionloss else 0}" limited="{str(joint_limits).lower()}"/>'
            )
    if name == "trunk":
        lines.append(f"{pad}  {_trunk_box(variant)}")
        imu = FACTS["imu_site_in_trunk"]
        lines.append(f'{pad}  <site name="imu" pos="{_fmt(imu)}" size="0.01"/>')
    for g in FACTS["collision_geoms"]:
        if g["body"] == name:
            lines.append(f"{pad}  {_collision_geom_xml(g, variant)}")
    for child in children.get(name, []):
        lines.append(_body_xml(child, children, variant, indent + 2, frictionloss, joint_limits))
    lines.append(f"{pad}</body>")
    return "\n".join(lines)


def terrain_xml(hfield_shape: tuple[int, int] | None, hfield_size: tuple[float, ...] | None) -> tuple[str, str]:
    """(asset xml, worldbody geom xml) for a plane (None) or a heightfield of shape (nrow, ncol)."""
    if hfield_shape is None:
        return "", (
            '<geom name="terrain" type="plane" size="0 0 0.05" contype="0" conaffinity="1" material="grid" condim="3"/>'
        )
    nrow, ncol = hfield_shape
    sx, sy, sz, base = hfield_size
    asset = f'<hfield name="terrain" nrow="{nrow}" ncol="{ncol}" size="{sx:.7g} {sy:.7g} {sz:.7g} {base:.7g}"/>'
    geom = (
        f'<geom name="terrain" type="hfield" hfield="terrain" pos="{sx:.7g} {sy:.7g} 0" '
        'contype="0" conaffinity="1" material="grid" condim="3" margin="0"/>'
    )
    return asset, geom


def go1_xml(
    collision: str = "feet",
    hfield_shape: tuple[int, int] | None = None,
    hfield_size: tuple[float, float, float, float] | None = None,
    timestep: float = 0.005,
    solver_iterations: int = 4,
    ls_iterations: int = 5,
    frictionloss: bool = True,
    joint_limits: bool = True,
) -> str:
    """The Go1 on a plane or a heightfield, as an MJCF string.

    ``frictionloss`` keeps the joints' dry friction and ``joint_limits`` their hard range limits; each
    adds one constraint row per joint to every solve, so turning them off trades fidelity for speed.
    """
    if collision not in COLLISIONS:
        raise ValueError(f"collision must be one of {COLLISIONS}, got {collision!r}")
    children: dict[str, list[str]] = {}
    for b in FACTS["bodies"]:
        children.setdefault(b["parent"], []).append(b["name"])
    robot = _body_xml("trunk", children, collision, 4, frictionloss, joint_limits)
    actuators = "\n".join(
        f'    <motor name="{n.replace("_joint", "")}" joint="{n}" ctrlrange="{-lim:.7g} {lim:.7g}" ctrllimited="true"/>'
        for n, lim in zip(JOINT_NAMES, TORQUE_LIMIT)
    )
    asset, ground = terrain_xml(hfield_shape, hfield_size)
    key_q = _fmt(NOMINAL_Q)
    return f"""<mujoco model="go1">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep}" iterations="{solver_iterations}" ls_iterations="{ls_iterations}"
          solver="Newton" cone="pyramidal" impratio="1" integrator="Euler">
    <flag eulerdamp="disable"/>
  </option>
  <visual><global offwidth="1280" offheight="720"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.32 0.34 0.36" rgb2="0.42 0.44 0.46"
             width="512" height="512"/>
    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true"/>
    {asset}
  </asset>
  <worldbody>
    <light pos="0 0 6" dir="0 0 -1" directional="true"/>
    {ground}
{robot}
  </worldbody>
  <actuator>
{actuators}
  </actuator>
  <keyframe>
    <key name="home" qpos="0 0 {START_HEIGHT} 1 0 0 0 {key_q}"/>
  </keyframe>
</mujoco>
"""


def go1_model(
    collision: str = "feet",
    heights: np.ndarray | None = None,
    horizontal_scale: float = 0.1,
    **kwargs,
) -> mujoco.MjModel:
    """Compile the Go1 model; ``heights`` [ny, nx] (m) makes a heightfield terrain with its corner at (0, 0)."""
    if heights is None:
        return mujoco.MjModel.from_xml_string(go1_xml(collision, **kwargs))
    ny, nx = heights.shape
    hmin, hmax = float(heights.min()), float(heights.max())
    span = max(hmax - hmin, 1e-3)
    size = ((nx - 1) * horizontal_scale / 2, (ny - 1) * horizontal_scale / 2, span, 1.0)
    xml = go1_xml(collision, hfield_shape=(ny, nx), hfield_size=size, **kwargs)
    model = mujoco.MjModel.from_xml_string(xml)
    model.hfield_data[:] = ((heights - hmin) / span).ravel()
    gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "terrain")
    model.geom_pos[gid, 2] = hmin
    return model
