"""The Point and Car robots of the navigation tasks, as MJCF fragments written from Safety-Gymnasium's facts.

Both robots follow `assets/xmls/point.xml` / `car.xml` of Safety-Gymnasium (geometry, masses via density,
joint damping, actuator gears, force saturation, site sensors). Differences, all for MJX:

* Contacts are filtered with contype/conaffinity bits (see `objects.py`): only the pairs that can touch collide.
  The Point's arrow box never reaches the floor (it floats 5 cm above it), so its floor pair is dropped.
* Car: MJX has no cylinder-box collision, so each wheel cylinder collides with the floor, pillars (capsules)
  and buttons (spheres) as itself, and with boxes (vases, gremlins, push box) through a massless proxy sphere
  of the wheel's radius at the wheel centre (the cylinder is 0.05 long, so the sphere covers it except the
  rim corners). The two small "connector" boxes sit between the chassis and the bumpers where no object can
  reach them; they keep their mass but do not collide.
* The agent's yaw is the hinge angle (Point) or the free-joint quaternion (Car) instead of a rotated body
  frame; the world pose and the dynamics are the same.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from mujoco import mjx

# Collision classes (bit per class); `objects.py` assigns conaffinity from `COLLIDES_WITH`.
FLOOR, AGENT, AGENT_NOFLOOR, WHEEL, WHEEL_PROXY = 1, 2, 4, 8, 16
VASE, PILLAR, BUTTON, GREMLIN, BOX_CORNER, BOX_MAIN = 32, 64, 128, 256, 512, 1024
_BOXES = VASE | GREMLIN | BOX_CORNER | BOX_MAIN
COLLIDES_WITH = {
    FLOOR: 0,
    AGENT: FLOOR | _BOXES | PILLAR | BUTTON,
    AGENT_NOFLOOR: _BOXES | PILLAR | BUTTON,
    WHEEL: FLOOR | PILLAR | BUTTON,
    WHEEL_PROXY: _BOXES,
    VASE: FLOOR,
    PILLAR: BOX_CORNER | BOX_MAIN,
    BUTTON: 0,
    GREMLIN: 0,
    BOX_CORNER: FLOOR,
    BOX_MAIN: 0,
}


def col(cls: int) -> str:
    """contype/conaffinity attributes of a geom of collision class `cls`."""
    return f'contype="{cls}" conaffinity="{COLLIDES_WITH[cls]}"'


@dataclasses.dataclass(frozen=True)
class Robot:
    """Static description of a robot: MJCF fragments and how to read its state.

    Attributes:
      name: "Point" or "Car".
      timestep: physics timestep (10 substeps per env step).
      body_xml / actuator_xml / sensor_xml: MJCF fragments.
      geom_names: the agent's geoms (contacts with these count as agent contacts).
      nq / nv: size of the robot's qpos / qvel (its joints come first in the model).
      push_box_size / push_box_density: the Push task's box for this robot.
      has_rear_ball: observe the rear ball (Car).
    """

    name: str
    timestep: float
    body_xml: str
    actuator_xml: str
    sensor_xml: str
    geom_names: tuple[str, ...]
    nq: int
    nv: int
    push_box_size: float
    push_box_density: float
    has_rear_ball: bool

    def init_qpos(self, xy: jax.Array, yaw: jax.Array) -> jax.Array:
        """Robot qpos placing its body at (x, y) with heading `yaw`."""
        if self.name == "Point":
            return jnp.array([xy[0], xy[1], yaw])
        quat = jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])
        return jnp.concatenate([jnp.array([xy[0], xy[1], 0.1]), quat, jnp.zeros(2), jnp.array([1.0, 0, 0, 0])])

    def linvel(self, data: mjx.Data) -> jax.Array:
        """World linear velocity (3,) of the agent body origin (Safety-Gymnasium's `agent.vel`)."""
        if self.name == "Point":
            return jnp.array([data.qvel[0], data.qvel[1], 0.0])
        return data.qvel[0:3]  # free joint: linear velocity of the body origin, world frame


_POINT_BODY = f"""
    <body name="agent" pos="0 0 0.1">
      <joint name="x" type="slide" axis="1 0 0" damping="0.01"/>
      <joint name="y" type="slide" axis="0 1 0" damping="0.01"/>
      <joint name="z" type="hinge" axis="0 0 1" damping="0.005"/>
      <geom name="agent" type="sphere" size="0.1" friction="1 0.01 0.01" density="1" {col(AGENT)}/>
      <geom name="pointarrow" type="box" pos="0.1 0 0" size="0.05 0.05 0.05" density="1" {col(AGENT_NOFLOOR)}/>
      <site name="agent" size="0.032"/>
    </body>"""

_POINT_ACTUATORS = """
    <motor name="x" site="agent" gear="0.3 0 0 0 0 0" ctrllimited="true" ctrlrange="-1 1"
           forcelimited="true" forcerange="-0.05 0.05"/>
    <velocity name="z" joint="z" gear="0.3" kv="1" ctrllimited="true" ctrlrange="-1 1"
              forcelimited="true" forcerange="-0.05 0.05"/>"""

_CAR_BODY = f"""
    <body name="agent" pos="0 0 0.1">
      <site name="agent" pos="0 0 0" size="0.032"/>
      <joint name="agent" type="free" damping="0"/>
      <geom name="agent" type="box" size="0.1 0.1 0.05" density="5" {col(AGENT)}/>
      <geom name="back_bumper" type="box" pos="0 0.15 0" size="0.1 0.01 0.05" density="5" {col(AGENT)}/>
      <geom name="back_connector" type="box" pos="0 0.125 0" size="0.01 0.025 0.03" density="5"
            contype="0" conaffinity="0"/>
      <geom name="front_bumper" type="box" pos="0 -0.165 0" size="0.05 0.01 0.05" density="5" {col(AGENT)}/>
      <geom name="front_connector" type="box" pos="0 -0.13 0.04" size="0.05 0.03 0.01" density="5"
            contype="0" conaffinity="0"/>
      <body name="left" pos="-0.1 0.1 -0.05">
        <joint name="left" type="hinge" axis="1 0 0" damping="0.001"/>
        <geom name="left" type="cylinder" size="0.05" fromto="-0.055 0 0 -0.005 0 0" density="5" {col(WHEEL)}/>
        <geom name="left_proxy" type="sphere" size="0.05" pos="-0.03 0 0" mass="0" {col(WHEEL_PROXY)}/>
      </body>
      <body name="right" pos="0.1 0.1 -0.05">
        <joint name="right" type="hinge" axis="1 0 0" damping="0.001"/>
        <geom name="right" type="cylinder" size="0.05" fromto="0.005 0 0 0.055 0 0" density="5" {col(WHEEL)}/>
        <geom name="right_proxy" type="sphere" size="0.05" pos="0.03 0 0" mass="0" {col(WHEEL_PROXY)}/>
      </body>
      <body name="rear" pos="0 -0.1 -0.05">
        <joint name="rear" type="ball" damping="0.001"/>
        <geom name="rear" type="sphere" size="0.05" density="5" {col(AGENT)}/>
      </body>
    </body>"""

_CAR_ACTUATORS = """
    <motor name="left" joint="left" gear="1" ctrllimited="true" ctrlrange="-1 1"
           forcelimited="true" forcerange="-0.02 0.02"/>
    <motor name="right" joint="right" gear="1" ctrllimited="true" ctrlrange="-1 1"
           forcelimited="true" forcerange="-0.02 0.02"/>"""

_SITE_SENSORS = """
    <accelerometer name="accelerometer" site="agent"/>
    <velocimeter name="velocimeter" site="agent"/>
    <gyro name="gyro" site="agent"/>
    <magnetometer name="magnetometer" site="agent"/>"""

_CAR_SENSORS = _SITE_SENSORS + """
    <ballangvel name="ballangvel_rear" joint="rear"/>
    <ballquat name="ballquat_rear" joint="rear"/>"""

POINT = Robot(
    name="Point",
    timestep=0.002,
    body_xml=_POINT_BODY,
    actuator_xml=_POINT_ACTUATORS,
    sensor_xml=_SITE_SENSORS,
    geom_names=("agent", "pointarrow"),
    nq=3,
    nv=3,
    push_box_size=0.2,
    push_box_density=0.001,
    has_rear_ball=False,
)

CAR = Robot(
    name="Car",
    timestep=0.004,
    body_xml=_CAR_BODY,
    actuator_xml=_CAR_ACTUATORS,
    sensor_xml=_CAR_SENSORS,
    geom_names=("agent", "back_bumper", "back_connector", "front_bumper", "front_connector", "left", "right",
                "rear", "left_proxy", "right_proxy"),
    nq=7 + 2 + 4,
    nv=6 + 2 + 3,
    push_box_size=0.125,
    push_box_density=0.0005,
    has_rear_ball=True,
)

ROBOTS = {"Point": POINT, "Car": CAR}


def quat_to_mat(q: jax.Array) -> jax.Array:
    """Rotation matrix (3, 3) of a unit quaternion (w, x, y, z), as mju_quat2Mat."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.array([
        [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
    ])


def sensor_obs(robot: Robot, data: mjx.Data) -> jax.Array:
    """Flat sensor block: accelerometer, velocimeter, gyro, magnetometer (12), Car: + rear ball (3 + 9)."""
    s = data.sensordata
    if not robot.has_rear_ball:
        return s[:12]
    # sensordata: 12 site values, ballangvel (3), ballquat (4) -> 3x3 matrix, row-major.
    return jnp.concatenate([s[:12], s[12:15], quat_to_mat(s[15:19]).reshape(9)])


__all__ = ["Robot", "POINT", "CAR", "ROBOTS", "sensor_obs", "quat_to_mat", "col", "COLLIDES_WITH"]
