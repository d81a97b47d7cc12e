#!/usr/bin/env python3
"""Writes tests/data/mujoco_box_slide.json: MuJoCo's answer to a box slide, the friction oracle of
engine/tests/friction_oracle.rs.

A 0.2 x 0.2 x 0.1 m box of 10 kg rests on a plane (mu = 0.6, condim 3) under gravity and is pushed
through its centre of mass by a constant horizontal force F at an angle theta to the world's x axis,
for 1 s at a 1 ms step. For each cone (MuJoCo's pyramidal, whose four edges lie along x and y, and
its elliptic one), each theta and each F / (mu m g), it records whether the box slid (mean speed
over the last 0.5 s above 5 cm/s: its soft contacts creep a few mm/s while they stick), the ratio of the tangential to the normal contact force summed
over the contacts (mean over the last 0.5 s) and the friction force's angle.

Reproduce: python3 -m venv /tmp/mjv && /tmp/mjv/bin/pip install mujoco==4.2.0 &&
/tmp/mjv/bin/python scripts/mujoco-friction-oracle.py tests/data/mujoco_box_slide.json
"""
import json
import math
import sys

import mujoco
import numpy as np

MU, MASS, G = 0.6, 10.0, 9.81
HALF = (0.1, 0.1, 0.05)


def model(cone: str) -> mujoco.MjModel:
    xml = f"""
<mujoco>
  <option timestep="0.001" gravity="0 0 -{G}" cone="{cone}" impratio="1"/>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 0.1" friction="{MU} 0 0" condim="3"/>
    <body name="box" pos="0 0 {HALF[2]}">
      <freejoint/>
      <geom type="box" size="{HALF[0]} {HALF[1]} {HALF[2]}" mass="{MASS}" friction="{MU} 0 0" condim="3"/>
    </body>
  </worldbody>
</mujoco>"""
    return mujoco.MjModel.from_xml_string(xml)


def run(cone: str, theta_deg: float, share: float) -> dict:
    m = model(cone)
    d = mujoco.MjData(m)
    box = m.body("box").id
    f = share * MU * MASS * G
    th = math.radians(theta_deg)
    force = np.array([f * math.cos(th), f * math.sin(th), 0.0])
    speeds, ratios, angles = [], [], []
    c6 = np.zeros(6)
    for k in range(1000):
        d.xfrc_applied[box, :3] = force
        mujoco.mj_step(m, d)
        if k < 500:
            continue
        speeds.append(float(np.linalg.norm(d.qvel[:2])))
        normal, tangential = 0.0, np.zeros(3)
        for i in range(d.ncon):
            con = d.contact[i]
            mujoco.mj_contactForce(m, d, i, c6)
            frame = con.frame.reshape(3, 3)  # rows: normal, tangent 1, tangent 2 (world)
            normal += c6[0]
            tangential += c6[1] * frame[1] + c6[2] * frame[2]
        if normal <= 0.0:
            continue
        t = tangential[:2]
        ratios.append(float(np.linalg.norm(t) / normal))
        angles.append(math.degrees(math.atan2(-t[1], -t[0])))
    speed = float(np.mean(speeds))
    return {
        "cone": cone,
        "theta_deg": theta_deg,
        "force_over_mu_weight": share,
        # MuJoCo's soft contacts creep a few mm/s while they stick; a slide reaches 0.1 m/s.
        "slid": speed > 0.05,
        "speed_m_per_s": speed,
        "tangential_over_normal": float(np.mean(ratios)),
        "friction_angle_deg": float(np.mean(angles)),
        "contact_steps": len(ratios),
    }


def main() -> None:
    out = sys.argv[1] if len(sys.argv) > 1 else "tests/data/mujoco_box_slide.json"
    cases = [
        run(cone, theta, share)
        for cone in ("pyramidal", "elliptic")
        for theta in (0.0, 30.0, 45.0)
        for share in (0.5, 0.8, 1.5)
    ]
    doc = {
        "source": f"MuJoCo {mujoco.__version__}, scripts/mujoco-friction-oracle.py",
        "setup": {"mu": MU, "mass_kg": MASS, "gravity": G, "half_extents_m": HALF, "step_s": 0.001,
                  "duration_s": 1.0, "measured_over_s": 0.5},
        "cases": cases,
    }
    with open(out, "w") as fh:
        json.dump(doc, fh, indent=1)
        fh.write("\n")
    for c in cases:
        print(c)


if __name__ == "__main__":
    main()
