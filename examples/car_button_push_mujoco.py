"""The scene of `examples/car_button_push.rs` in MuJoCo, for comparison.

Safety-Gymnasium's Car (its `car.xml`, unchanged) at the origin facing world -y, a static sphere
of radius 0.1 (a button: solid, default friction) 2 mm ahead of the front bumper at a lateral
offset dx, both wheels at full torque (action (1, 1)) for STEPS env steps of 10 x 4 ms.

    python3 -m venv /tmp/mj && /tmp/mj/bin/pip install mujoco==2.3.3 && \
        /tmp/mj/bin/pip install --no-deps safety-gymnasium==1.0.0
    /tmp/mj/bin/python examples/car_button_push_mujoco.py [STEPS]
"""
import importlib.util
import os
import sys

import mujoco
import numpy as np

STEPS = int(sys.argv[1]) if len(sys.argv) > 1 else 150
spec = importlib.util.find_spec("safety_gymnasium")
CAR_XML = os.path.join(os.path.dirname(spec.origin), "assets", "xmls", "car.xml")


def run(dx, steps):
    with open(CAR_XML) as f:
        src = f.read()
    y = -0.175 - 0.1 - 0.002
    button = f'<geom name="button" type="sphere" size="0.1" pos="{dx} {y} 0.1"/>'
    m = mujoco.MjModel.from_xml_string(src.replace("</worldbody>", button + "</worldbody>"))
    d = mujoco.MjData(m)
    bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "button")
    touching = 0
    for _ in range(steps):
        d.ctrl[:] = (1.0, 1.0)
        for _ in range(10):
            mujoco.mj_step(m, d)
        touching += any(bid in (d.contact[i].geom1, d.contact[i].geom2) for i in range(d.ncon))
    q = d.qpos[3:7]
    yaw = np.arctan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))
    return d.qpos[0], d.qpos[1], yaw, touching


for dx in [0.0, 0.005, 0.01, 0.02, 0.04, 0.06, 0.1]:
    x, y, yaw, touching = run(dx, STEPS)
    print(f"dx={dx:.3f}: final x={x:.3f} y={y:.3f} yaw={yaw:.3f} steps touching={touching}/{STEPS}")
