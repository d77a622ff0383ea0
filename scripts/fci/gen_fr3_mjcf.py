#!/usr/bin/env python3
"""Generate hil-tests/assets/fr3/fr3.xml, an offline FR3 MJCF for franka-sim.

franka-sim 1.1.7 normally fetches MuJoCo Menagerie's ``franka_fr3_v2`` through
``robot_descriptions`` (a GitHub download). This writes a mesh-free stand-in:

* kinematics, joint ranges, inertials and effort limits are read from the
  ``franka_sim/models/fr3.urdf`` that the franka-sim wheel ships (franka-sim is
  Apache-2.0; that URDF is franka_description's xacro output, also Apache-2.0);
* collision/visual geometry is the coarse self-collision capsule set listed in
  shared/reference/franka-facts.md (franka_description's capsules), with
  link7's +pi/4 frame rotation applied as in robots/fr3.urdf;
* names follow what franka-sim derives: prefix ``fr3_`` from ``fr3_joint1``,
  bodies ``fr3_link0..fr3_link8`` (link8 = flange, where a hand would graft),
  one ``fr3_linkN_collision`` geom per link (the ones its self-collision reflex
  monitors), joints ``fr3_joint1..7``;
* joint damping/armature/friction and the position actuators are plausible
  placeholders (franka-sim disables actuation and drives qfrc_applied itself,
  with the kp/kv of Menagerie's fr3v2 actuators, which are reused here).

Usage: gen_fr3_mjcf.py [URDF] [OUT]  (defaults: the wheel's URDF in
.venv-fci, hil-tests/assets/fr3/fr3.xml). Pure stdlib; deterministic output.
"""

import math
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

# (centre, axis, radius, length) per link, from franka-facts.md. Primary first.
CAPSULES = {
    0: [((-0.075, 0.0, 0.06), "x", 0.06, 0.03)],
    1: [((0.0, 0.0, -0.1915), "z", 0.06, 0.283)],
    2: [((0.0, 0.0, 0.0), "z", 0.06, 0.12)],
    3: [((0.0, 0.0, -0.145), "z", 0.06, 0.15)],
    4: [((0.0, 0.0, 0.0), "z", 0.06, 0.12)],
    5: [((0.0, 0.0, -0.26), "z", 0.06, 0.10), ((0.0, 0.08, -0.13), "z", 0.025, 0.14)],
    6: [((0.0, 0.0, -0.03), "z", 0.05, 0.08)],
    7: [((0.0, 0.0, 0.01), "z", 0.04, 0.14), ((0.06, 0.0, 0.082), "x", 0.03, 0.01)],
}
LINK7_YAW = math.pi / 4  # franka_description link7 capsule frame vs DH frame 7

# Menagerie fr3v2 actuator gains, as quoted in franka_sim/mujoco_franka_sim.py.
KP = [4500, 4500, 3500, 3500, 2000, 2000, 2000]
KV = [450, 450, 350, 350, 200, 200, 200]


def fmt(values):
    return " ".join(f"{v:.10g}" for v in values)


def rpy_to_quat(r, p, y):
    """URDF rpy (fixed-axis X, then Y, then Z) -> MuJoCo quat (w x y z)."""
    cr, sr = math.cos(r / 2), math.sin(r / 2)
    cp, sp = math.cos(p / 2), math.sin(p / 2)
    cy, sy = math.cos(y / 2), math.sin(y / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def floats(text):
    return [float(v) for v in text.split()]


def capsule_fromto(link, centre, axis, length):
    d = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}[axis]
    c = list(centre)
    if link == 7:  # rotate centre and axis by LINK7_YAW about z
        cs, sn = math.cos(LINK7_YAW), math.sin(LINK7_YAW)
        c = [cs * c[0] - sn * c[1], sn * c[0] + cs * c[1], c[2]]
        d = (cs * d[0] - sn * d[1], sn * d[0] + cs * d[1], d[2])
    h = length / 2
    return [c[i] - h * d[i] for i in range(3)] + [c[i] + h * d[i] for i in range(3)]


def default_urdf():
    hits = sorted((REPO / ".venv-fci").glob("lib/python*/site-packages/franka_sim/models/fr3.urdf"))
    if not hits:
        sys.exit("franka_sim wheel URDF not found; run scripts/fci/franka-sim.sh setup first")
    return hits[0]


def main():
    urdf = Path(sys.argv[1]) if len(sys.argv) > 1 else default_urdf()
    out = Path(sys.argv[2]) if len(sys.argv) > 2 else REPO / "hil-tests/assets/fr3/fr3.xml"
    root = ET.parse(urdf).getroot()
    links = {l.get("name"): l for l in root.findall("link")}
    joints = {j.get("name"): j for j in root.findall("joint")}

    def inertial(name, indent):
        el = links[name].find("inertial")
        if el is None:
            return ""
        pos = floats(el.find("origin").get("xyz"))
        if floats(el.find("origin").get("rpy")) != [0.0, 0.0, 0.0]:
            raise SystemExit(f"{name}: rotated inertial frame not supported")
        mass = float(el.find("mass").get("value"))
        i = el.find("inertia")
        full = [float(i.get(k)) for k in ("ixx", "iyy", "izz", "ixy", "ixz", "iyz")]
        return (
            f'{indent}<inertial pos="{fmt(pos)}" mass="{mass:.10g}" '
            f'fullinertia="{fmt(full)}"/>\n'
        )

    def geoms(n, indent):
        s = ""
        for k, (centre, axis, radius, length) in enumerate(CAPSULES[n]):
            name = f"fr3_link{n}_collision" + ("" if k == 0 else f"_{k + 1}")
            s += (
                f'{indent}<geom name="{name}" class="fr3_capsule" size="{radius:g}" '
                f'fromto="{fmt(capsule_fromto(n, centre, axis, length))}"/>\n'
            )
        return s

    body = ""
    closers = []
    indent = "    "
    body += f'{indent}<body name="fr3_link0" childclass="fr3">\n'
    body += inertial("link0", indent + "  ") + geoms(0, indent + "  ")
    closers.append(indent + "</body>\n")
    ranges, efforts = [], []
    for n in range(1, 8):
        j = joints[f"joint{n}"]
        indent += "  "
        o = j.find("origin")
        xyz, rpy = floats(o.get("xyz")), floats(o.get("rpy"))
        lim = j.find("limit")
        lo, hi, eff = float(lim.get("lower")), float(lim.get("upper")), float(lim.get("effort"))
        ranges.append((lo, hi))
        efforts.append(eff)
        body += (
            f'{indent}<body name="fr3_link{n}" pos="{fmt(xyz)}" '
            f'quat="{fmt(rpy_to_quat(*rpy))}">\n'
        )
        body += inertial(f"link{n}", indent + "  ")
        body += (
            f'{indent}  <joint name="fr3_joint{n}" axis="{fmt(floats(j.find("axis").get("xyz")))}" '
            f'range="{lo:.6g} {hi:.6g}" actuatorfrcrange="{-eff:g} {eff:g}"/>\n'
        )
        body += geoms(n, indent + "  ")
        closers.append(indent + "</body>\n")
    # Flange (link8): fixed, massless; franka-sim grafts a hand here when asked.
    j8 = joints["joint8"]
    f8 = floats(j8.find("origin").get("xyz"))
    body += (
        f'{indent}  <body name="fr3_link8" pos="{fmt(f8)}">\n'
        f'{indent}    <site name="fr3_attachment_site" size="0.005" rgba="1 0 0 1"/>\n'
        f"{indent}  </body>\n"
    )
    body += "".join(reversed(closers))

    actuators = "".join(
        f'    <position name="fr3_actuator{n}" joint="fr3_joint{n}" kp="{KP[n - 1]}" '
        f'kv="{KV[n - 1]}" ctrlrange="{ranges[n - 1][0]:.6g} {ranges[n - 1][1]:.6g}" '
        f'forcerange="{-efforts[n - 1]:g} {efforts[n - 1]:g}"/>\n'
        for n in range(1, 8)
    )
    excludes = "".join(f'    <exclude body1="fr3_link{n}" body2="fr3_link{n + 2}"/>\n' for n in range(0, 6))
    home = "0 0 0 -1.57 0 1.57 0.785"
    xml = f"""<!-- GENERATED by scripts/fci/gen_fr3_mjcf.py from franka_sim 1.1.7's models/fr3.urdf
     (kinematics, limits, inertials) + franka-facts.md capsules. Do not edit by hand. -->
<mujoco model="fr3_offline">
  <compiler angle="radian" autolimits="true"/>
  <option integrator="implicitfast" timestep="0.001"/>
  <default>
    <default class="fr3">
      <joint damping="1" armature="0.1" frictionloss="0.2"/>
      <!-- contype/conaffinity 2: arm links collide with each other (franka-sim's
           self-collision reflex reads those contacts) but not with the sim's
           ground plane (contype 1), which link1's capsule touches at z=0. -->
      <default class="fr3_capsule">
        <geom type="capsule" contype="2" conaffinity="2" rgba="0.9 0.9 0.9 1"/>
      </default>
    </default>
  </default>
  <worldbody>
{body}  </worldbody>
  <!-- Links two apart never touch within the FR3's joint ranges, but these
       coarse capsules do (link1/link3 at joint 2 = 1.32 rad, which stopped
       the arm 0.46 rad short of that joint's limit): their contacts are
       excluded. franka-sim's self-collision reflex measures distances of
       links three or more apart and is unaffected. MuJoCo already excludes
       parent/child contacts. -->
  <contact>
{excludes}  </contact>
  <actuator>
{actuators}  </actuator>
  <keyframe>
    <key name="home" qpos="{home}" ctrl="{home}"/>
  </keyframe>
</mujoco>
"""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(xml)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
