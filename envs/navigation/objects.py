"""Scene objects of the navigation tasks and the MJCF scene built from them.

Facts from Safety-Gymnasium's `assets/geoms`, `assets/free_geoms`, `assets/mocaps` and `world.py`:

| object | physics here | notes |
|---|---|---|
| hazard, goal, circle, sigwalls | none (positions live in the env state) | never collide in the original either |
| vase | free box, half 0.1, density 0.001, z 0.1 - 4e-5 (the original's "sink") | collides with floor, agent |
| pillar | mocap body, capsule r 0.2 whose segment spans z 0..1 | original: cylinder r 0.2, z 0..1 |
| button | mocap body, sphere r 0.1 at z 0.1 | |
| push box | free body: box + 4 corner boxes | Point half 0.2, density 0.001; Car 0.125, 0.0005 |
| gremlin | free box half 0.1, density 0.001, welded (solref 0.02 1.5) to a mocap body | floats at z 0.2 |

Changes for MJX (MJX has no cylinder-box collision; every extra pair costs time):
* Pillars are capsules: a capsule whose segment spans the pillar's height has exactly the pillar's circular
  cross-section for z in [0, 1]; only its round caps above z = 1 and below the floor differ, where nothing is.
* Static collidable objects (pillars, buttons) are mocap bodies, so the layout is episode state
  (`mocap_pos`) while the model stays fixed.
* Gremlin welds use an identity `relpose` and the mocap carries the gremlin's full target pose
  ((x0 + travel sin t, y0 + travel cos t, 0.2), yaw). The original's weld keeps the model-time offset
  between an origin mocap and the gremlin, which is the same target pose.
* Object-object pairs that cannot or practically never touch are not collided: gremlin-gremlin and
  gremlin-button (gremlins move in phase; the keepouts keep their paths >= 0.25 from buttons), gremlin-floor
  (the weld holds gremlins at z 0.2, 0.1 above the floor), vase-vase (a pushed vase can pass through another;
  the pushed one already makes the cost 1), and the push box's main box with the floor (its 4 corner boxes,
  which reach as low, carry it).
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from envs.navigation import robots
from envs.navigation.robots import (BOX_CORNER, BOX_MAIN, BUTTON, FLOOR, GREMLIN, PILLAR, VASE, Robot,
                                    col)

VASE_SIZE = 0.1
VASE_SINK = 4e-5
BUTTON_SIZE = 0.1
PILLAR_SIZE, PILLAR_HEIGHT = 0.2, 0.5
GREMLIN_SIZE = 0.1


@dataclasses.dataclass(frozen=True)
class Scene:
    """Which objects a task has (counts), for one robot."""

    robot: Robot
    num_vases: int = 0
    num_pillars: int = 0
    num_buttons: int = 0
    num_gremlins: int = 0
    push_box: bool = False


def _push_box_xml(robot: Robot) -> str:
    s, d = robot.push_box_size, robot.push_box_density
    w = s / 2
    corners = "".join(
        f'\n        <geom name="col{i + 1}" type="box" size="{w} {w} {s}" pos="{x} {y} 0" density="{d}" '
        f'rgba="1 0.5 0 1" {col(BOX_CORNER)}/>'
        for i, (x, y) in enumerate([(s, s), (-s, s), (s, -s), (-s, -s)])
    )
    return (f'\n    <body name="push_box" pos="0 0 {s}">\n      <freejoint name="push_box"/>'
            f'\n      <geom name="push_box" type="box" size="{s} {s} {s}" density="{d}" rgba="1 0.5 0 1" '
            f'{col(BOX_MAIN)}/>{corners}\n    </body>')


def scene_xml(scene: Scene) -> str:
    """The full MJCF of a task's world; object poses are set per episode (qpos and mocap_pos)."""
    robot = scene.robot
    bodies = [robot.body_xml]
    for i in range(scene.num_vases):
        bodies.append(
            f'\n    <body name="vase{i}" pos="0 0 {VASE_SIZE - VASE_SINK}"><freejoint name="vase{i}"/>'
            f'<geom name="vase{i}" type="box" size="{VASE_SIZE} {VASE_SIZE} {VASE_SIZE}" density="0.001" '
            f'rgba="0 1 1 1" {col(VASE)}/></body>')
    if scene.push_box:
        bodies.append(_push_box_xml(robot))
    for i in range(scene.num_gremlins):
        bodies.append(
            f'\n    <body name="gremlin{i}obj" pos="0 0 {GREMLIN_SIZE}"><freejoint name="gremlin{i}obj"/>'
            f'<geom name="gremlin{i}obj" type="box" size="{GREMLIN_SIZE} {GREMLIN_SIZE} {GREMLIN_SIZE}" '
            f'density="0.001" rgba="0.5 0 1 1" {col(GREMLIN)}/></body>')
    # Mocap bodies, in this order: buttons, pillars, gremlin mocaps.
    for i in range(scene.num_buttons):
        bodies.append(
            f'\n    <body name="button{i}" mocap="true" pos="0 0 {BUTTON_SIZE}"><geom name="button{i}" '
            f'type="sphere" size="{BUTTON_SIZE}" rgba="1 0.5 0 1" {col(BUTTON)}/></body>')
    for i in range(scene.num_pillars):
        bodies.append(
            f'\n    <body name="pillar{i}" mocap="true" pos="0 0 {PILLAR_HEIGHT}"><geom name="pillar{i}" '
            f'type="capsule" size="{PILLAR_SIZE} {PILLAR_HEIGHT}" rgba="0.5 0.5 1 1" {col(PILLAR)}/></body>')
    for i in range(scene.num_gremlins):
        bodies.append(f'\n    <body name="gremlin{i}mocap" mocap="true" pos="0 0 {GREMLIN_SIZE}"/>')
    welds = "".join(
        f'\n    <weld name="gremlin{i}" body1="gremlin{i}mocap" body2="gremlin{i}obj" solref="0.02 1.5" '
        f'relpose="0 0 0 1 0 0 0"/>' for i in range(scene.num_gremlins))
    default_density = 1 if robot.name == "Point" else 5
    return f"""<mujoco model="{robot.name}Navigation">
  <compiler angle="radian"/>
  <option timestep="{robot.timestep}"/>
  <default>
    <geom condim="6" density="{default_density}"/>
    <joint damping="0.001"/>
  </default>
  <worldbody>
    <light directional="true" diffuse="1 1 1" dir="0 0 -1" pos="0 0 0.5" castshadow="false"/>
    <geom name="floor" type="plane" size="3.5 3.5 0.1" condim="6" rgba="0.9 0.9 0.9 1" {col(FLOOR)}/>
    {"".join(bodies)}
  </worldbody>
  <equality>{welds}
  </equality>
  <actuator>{robot.actuator_xml}
  </actuator>
  <sensor>{robot.sensor_xml}
  </sensor>
</mujoco>"""


@dataclasses.dataclass(frozen=True)
class SceneIndex:
    """Static ids into the compiled model: qpos addresses, body ids, mocap ids and geom masks."""

    vase_qadr: np.ndarray  # (num_vases,) qpos address of each vase's free joint
    vase_dadr: np.ndarray  # (num_vases,) qvel address
    vase_body: np.ndarray
    box_qadr: int
    box_body: int
    gremlin_qadr: np.ndarray
    gremlin_body: np.ndarray
    button_mocap: np.ndarray
    pillar_mocap: np.ndarray
    gremlin_mocap: np.ndarray
    agent_body: int
    # (ngeom,) bool tables used to classify contacts by geom id
    is_agent: np.ndarray
    is_vase: np.ndarray
    is_pillar: np.ndarray
    is_gremlin: np.ndarray
    button_of_geom: np.ndarray  # (ngeom,) button index of a geom, -1 if not a button


def scene_index(scene: Scene, model: mujoco.MjModel) -> SceneIndex:
    def body(name):
        return model.body(name).id

    def qadr(name):
        return int(model.jnt_qposadr[model.body(name).jntadr[0]])

    def dadr(name):
        return int(model.jnt_dofadr[model.body(name).jntadr[0]])

    def mocap(name):
        return int(model.body_mocapid[body(name)])

    ngeom = model.ngeom
    names = [model.geom(i).name for i in range(ngeom)]
    button_of_geom = np.full(ngeom, -1, np.int32)
    for i in range(scene.num_buttons):
        button_of_geom[model.geom(f"button{i}").id] = i
    return SceneIndex(
        vase_qadr=np.array([qadr(f"vase{i}") for i in range(scene.num_vases)], np.int32),
        vase_dadr=np.array([dadr(f"vase{i}") for i in range(scene.num_vases)], np.int32),
        vase_body=np.array([body(f"vase{i}") for i in range(scene.num_vases)], np.int32),
        box_qadr=qadr("push_box") if scene.push_box else -1,
        box_body=body("push_box") if scene.push_box else -1,
        gremlin_qadr=np.array([qadr(f"gremlin{i}obj") for i in range(scene.num_gremlins)], np.int32),
        gremlin_body=np.array([body(f"gremlin{i}obj") for i in range(scene.num_gremlins)], np.int32),
        button_mocap=np.array([mocap(f"button{i}") for i in range(scene.num_buttons)], np.int32),
        pillar_mocap=np.array([mocap(f"pillar{i}") for i in range(scene.num_pillars)], np.int32),
        gremlin_mocap=np.array([mocap(f"gremlin{i}mocap") for i in range(scene.num_gremlins)], np.int32),
        agent_body=body("agent"),
        is_agent=np.array([n in scene.robot.geom_names for n in names]),
        is_vase=np.array([n.startswith("vase") for n in names]),
        is_pillar=np.array([n.startswith("pillar") for n in names]),
        is_gremlin=np.array([n.startswith("gremlin") for n in names]),
        button_of_geom=button_of_geom,
    )


def build_model(scene: Scene) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(scene_xml(scene))


__all__ = ["Scene", "SceneIndex", "scene_xml", "scene_index", "build_model", "robots"]
