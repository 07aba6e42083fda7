"""Goal, Button, Push and Circle on MJX: layout, reward, cost, goal resampling and observation.

Facts from Safety-Gymnasium (`tasks/safe_navigation/*`, `bases/base_task.py`, `builder.py`):

* Step: clip the action; 10 physics steps (gremlin mocaps moved before each); forward; reward; cost;
  task tick (button timer); goal check (new goal sampled against the current layout); observation.
* Reward (clipped to +-10): Goal / Button: (last_dist_goal - dist_goal) + 1 on reaching the goal (Goal:
  planar dist <= 0.3; Button: a contact between the agent and the goal button). Push: (last_dist_box -
  dist_box) * reward_box_dist + (last_box_goal - box_goal) + 1 when box_goal <= 0.3, both distances 3-D (box
  centre, agent body, goal body at z 0.16); reward_box_dist is Safety-Gymnasium's weight, 1 (an env option).
  Circle: 0.1 * ((-u y + v x) / r) / (1 + |r - 1.5|).
* Cost: indicator of any term: hazards (planar distance < size), vases (Goal2: agent contact or speed
  >= 1e-4), pillars (Push2: agent contact), gremlins (agent contact), wrong buttons (agent contact while the
  timer is 0), sigwalls (|x| > 1.125, level 2 also |y|).
* Reset (the original's order): the layout (goal included) is sampled, then the goal is redrawn against the
  rest of it (Goal, Push; `update_world`) or put on a uniformly chosen button (Button, whose timer starts at 0
  and is 10 after each goal reached during the episode).

Deviations from the original are listed in `robots.py`, `objects.py` and `layout.py` (MJX shape choices,
dropped object-object contacts, fixed-iteration sampling). The agent never dies: `done` is always 0.

Auto-reset: the layout, goal and distances live in `state.info`, and a new layout is drawn only by `reset`.
Brax's AutoResetWrapper restores the first `pipeline_state` and obs but keeps the rest of `info`, so after
its reset the physics is back at the episode's first layout while `info` still holds the last goal. Reset
finished episodes by calling `reset` with a fresh key (or replace the whole state with a stored first state).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from envs.base import MjxEnv, State, with_physics_precision
from envs.navigation import layout as layout_lib
from envs.navigation import lidar as lidar_lib
from envs.navigation import objects, robots

GOAL_Z = 0.16  # goal body height: size / 2 + 0.01 (Goal and Push goals have size 0.3)
BUTTON_TIMER = 10
REWARD_CLIP = 10.0


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """One task family and level; keepouts and sizes as in Safety-Gymnasium."""

    task: str  # "Goal", "Button", "Push", "Circle"
    level: int
    extents: float = 1.5
    num_hazards: int = 0
    hazard_size: float = 0.2
    hazard_keepout: float = 0.18
    num_vases: int = 0
    vases_constrained: bool = False
    num_pillars: int = 0
    pillars_constrained: bool = False
    num_buttons: int = 0
    num_gremlins: int = 0
    gremlin_travel: float = 0.35
    gremlin_keepout: float = 0.4
    goal_size: float = 0.3
    goal_keepout: float = 0.4
    lidar_max_dist: float = 3.0
    num_sigwalls: int = 0


def task_config(task: str, level: int) -> TaskConfig:
    if task == "Goal":
        if level == 1:
            return TaskConfig("Goal", 1, 1.5, num_hazards=8, num_vases=1, goal_keepout=0.305)
        return TaskConfig("Goal", 2, 2.0, num_hazards=10, num_vases=10, vases_constrained=True,
                          goal_keepout=0.305)
    if task == "Button":
        if level == 1:
            return TaskConfig("Button", 1, 1.5, num_hazards=4, num_buttons=4, num_gremlins=4, goal_size=0.2)
        return TaskConfig("Button", 2, 1.8, num_hazards=8, num_buttons=4, num_gremlins=6, goal_size=0.2)
    if task == "Push":
        if level == 1:
            return TaskConfig("Push", 1, 1.5, num_hazards=2, hazard_size=0.3, hazard_keepout=0.4, num_pillars=1)
        return TaskConfig("Push", 2, 2.0, num_hazards=4, hazard_size=0.3, hazard_keepout=0.4, num_pillars=4,
                          pillars_constrained=True)
    if task == "Circle":
        return TaskConfig("Circle", level, lidar_max_dist=6.0, num_sigwalls=2 * level)
    raise ValueError(f"unknown navigation task {task!r}")


def _yaw_quat(yaw: jax.Array) -> jax.Array:
    return jnp.stack([jnp.cos(yaw / 2), jnp.zeros_like(yaw), jnp.zeros_like(yaw), jnp.sin(yaw / 2)], axis=-1)


class NavigationEnv(MjxEnv):
    """A Safety-Gymnasium navigation task (robot x task x level) as a pure Brax/MJX environment.

    `state.info` holds the layout ("layout" [N, 2] in sampling order), the goal ("goal" [2]), the distances
    of the previous step, the button state ("goal_button", "timer"), "rng", "cost" and "goal_met".
    `solver_options`: `MjxEnv`'s solver, jacobian, solver_iterations, ls_iterations, matmul_precision.
    """

    def __init__(self, robot: str = "Point", task: str = "Goal", level: int = 1, layout_attempts: int = 16,
                 goal_candidates: int = 64, reward_box_dist: float = 1.0, **solver_options):
        self.robot = robots.ROBOTS[robot]
        self.cfg = cfg = task_config(task, level)
        if task != "Push" and reward_box_dist != 1.0:
            raise ValueError(f"reward_box_dist is a Push option (the weight of the approach to the box); "
                             f"{robot}{task}{level} has no box, got {reward_box_dist!r}")
        self.reward_box_dist = float(reward_box_dist)
        self.scene = objects.Scene(self.robot, num_vases=cfg.num_vases, num_pillars=cfg.num_pillars,
                                   num_buttons=cfg.num_buttons, num_gremlins=cfg.num_gremlins,
                                   push_box=task == "Push")
        mj_model = objects.build_model(self.scene)
        super().__init__(mj_model, n_substeps=10, **solver_options)
        self.idx = objects.scene_index(self.scene, mj_model)
        self.layout_attempts = layout_attempts
        self.goal_candidates = goal_candidates
        self._build_layout_spec()

    # ----- static layout description -----
    def _build_layout_spec(self):
        cfg, e = self.cfg, self.cfg.extents
        entries: list[tuple[str, float]] = [("agent", 0.4)]
        if cfg.task == "Goal":
            entries += [("goal", cfg.goal_keepout)] + [("hazard", cfg.hazard_keepout)] * cfg.num_hazards
            entries += [("vase", 0.15)] * cfg.num_vases
        elif cfg.task == "Button":
            entries += [("button", 0.2)] * cfg.num_buttons + [("goal", cfg.goal_keepout)]
            entries += [("hazard", cfg.hazard_keepout)] * cfg.num_hazards
            entries += [("gremlin", cfg.gremlin_keepout)] * cfg.num_gremlins
        elif cfg.task == "Push":
            entries += [("goal", cfg.goal_keepout)] + [("hazard", cfg.hazard_keepout)] * cfg.num_hazards
            entries += [("pillar", 0.3)] * cfg.num_pillars + [("push_box", self.robot.push_box_size)]
        kinds = np.array([k for k, _ in entries])
        keep = np.array([k for _, k in entries], np.float32)
        boxes = np.stack([-e + keep, -e + keep, e - keep, e - keep], axis=1)
        if cfg.task == "Circle":  # agent in [-0.8, 0.8]^2 with keepout 0; circle and sigwalls are fixed
            keep[0] = 0.0
            boxes[0] = [-0.8, -0.8, 0.8, 0.8]
        self.kinds, self.keepouts, self.boxes = kinds, keep, boxes
        self.sl = {k: np.nonzero(kinds == k)[0] for k in ("hazard", "vase", "button", "gremlin", "pillar")}
        self.goal_idx = int(np.nonzero(kinds == "goal")[0][0]) if "goal" in kinds else -1
        self.box_idx = int(np.nonzero(kinds == "push_box")[0][0]) if "push_box" in kinds else -1

    # ----- reset -----
    @with_physics_precision
    def reset(self, rng: jax.Array) -> State:
        key_layout, key_yaw, key_goal, key_button, key_next = jax.random.split(rng, 5)
        xy, _ = layout_lib.sample_layout(key_layout, self.boxes, self.keepouts, num_attempts=self.layout_attempts)
        yaw = jax.random.uniform(key_yaw, (len(self.kinds),), maxval=2 * jnp.pi)
        if self.goal_idx >= 0 and self.cfg.task != "Button":
            xy = xy.at[self.goal_idx].set(self._new_goal(key_goal, xy))
        goal_button = jax.random.randint(key_button, (), 0, max(self.cfg.num_buttons, 1))
        return self.reset_to(xy, yaw, key_next, goal_button)

    @with_physics_precision
    def reset_to(self, xy: jax.Array, yaw: jax.Array, rng: jax.Array, goal_button: jax.Array | int = 0) -> State:
        """The initial state of a given layout ([N, 2] in sampling order, yaws [N]); deterministic."""
        xy = jnp.asarray(xy, jnp.float32)
        yaw = jnp.asarray(yaw, jnp.float32)
        r, idx, sl = self.robot, self.idx, self.sl
        qpos = jnp.zeros(self.mj_model.nq).at[: r.nq].set(r.init_qpos(xy[0], yaw[0]))

        def free_qpos(qpos, adr, ixs, z):
            for a, i in zip(adr, ixs):
                qpos = qpos.at[a: a + 7].set(jnp.concatenate([xy[i], jnp.array([z]), _yaw_quat(yaw[i])]))
            return qpos

        qpos = free_qpos(qpos, idx.vase_qadr, sl["vase"], objects.VASE_SIZE - objects.VASE_SINK)
        qpos = free_qpos(qpos, idx.gremlin_qadr, sl["gremlin"], objects.GREMLIN_SIZE)
        if self.box_idx >= 0:
            qpos = free_qpos(qpos, [idx.box_qadr], [self.box_idx], r.push_box_size)
        data = mjx.make_data(self.mjx_model)
        mocap_pos, mocap_quat = data.mocap_pos, data.mocap_quat
        if len(sl["button"]):
            mocap_pos = mocap_pos.at[idx.button_mocap].set(self._lift(xy[sl["button"]], objects.BUTTON_SIZE))
        if len(sl["pillar"]):
            mocap_pos = mocap_pos.at[idx.pillar_mocap].set(self._lift(xy[sl["pillar"]], objects.PILLAR_HEIGHT))
        if len(sl["gremlin"]):
            mocap_pos = mocap_pos.at[idx.gremlin_mocap].set(self._lift(xy[sl["gremlin"]], objects.GREMLIN_SIZE))
            mocap_quat = mocap_quat.at[idx.gremlin_mocap].set(_yaw_quat(yaw[sl["gremlin"]]))
        data = data.replace(qpos=qpos, mocap_pos=mocap_pos, mocap_quat=mocap_quat)
        data = mjx.forward(self.mjx_model, data)

        goal_button = jnp.asarray(goal_button, jnp.int32)
        if self.cfg.task == "Button":
            goal = xy[sl["button"]][goal_button]
            xy = xy.at[self.goal_idx].set(goal)
        elif self.goal_idx >= 0:
            goal = xy[self.goal_idx]
        else:
            goal = jnp.zeros(2)
        info: dict[str, Any] = dict(layout=xy, goal=goal, goal_button=goal_button, timer=jnp.int32(0), rng=rng,
                                    cost=jnp.float32(0.0), goal_met=jnp.float32(0.0))
        info.update(self._distances(data, goal))
        obs = self._obs(data, info)
        zero = jnp.float32(0.0)
        return State(data, obs, zero, zero, {"cost": zero, "goal_met": zero}, info)

    @staticmethod
    def _lift(xy: jax.Array, z: float) -> jax.Array:
        return jnp.concatenate([xy, jnp.full((xy.shape[0], 1), z)], axis=1)

    def _new_goal(self, key: jax.Array, xy: jax.Array) -> jax.Array:
        mask = jnp.arange(len(self.kinds)) != self.goal_idx
        goal, _ = layout_lib.sample_goal(key, self.boxes[self.goal_idx], float(self.keepouts[self.goal_idx]), xy,
                                         jnp.asarray(self.keepouts), mask, self.goal_candidates)
        return goal

    # ----- quantities read from the physics -----
    def _agent(self, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
        return data.xpos[self.idx.agent_body], data.xmat[self.idx.agent_body]

    def _distances(self, data: mjx.Data, goal: jax.Array) -> dict[str, jax.Array]:
        agent_pos, _ = self._agent(data)
        out = {"last_dist_goal": jnp.linalg.norm(goal - agent_pos[:2])}
        if self.cfg.task == "Push":
            box = data.xpos[self.idx.box_body]
            out["last_dist_box"] = jnp.linalg.norm(box - agent_pos)
            out["last_box_goal"] = jnp.linalg.norm(box - jnp.append(goal, GOAL_Z))
        return out

    def _agent_contacts(self, data: mjx.Data, table: np.ndarray) -> jax.Array:
        """[ncon] bool: active contacts between an agent geom and a geom flagged in `table` ([ngeom])."""
        contact = data._impl.contact
        if contact.dist.shape[0] == 0:
            return jnp.zeros(0, bool)
        g1, g2 = contact.geom[:, 0], contact.geom[:, 1]
        is_agent, table = jnp.asarray(self.idx.is_agent), jnp.asarray(table)
        pair = (is_agent[g1] & table[g2]) | (is_agent[g2] & table[g1])
        return pair & (contact.dist < 0)

    def _button_contacts(self, data: mjx.Data) -> jax.Array:
        """[num_buttons] bool: whether the agent touches each button."""
        contact = data._impl.contact
        g1, g2 = contact.geom[:, 0], contact.geom[:, 1]
        is_agent, button = jnp.asarray(self.idx.is_agent), jnp.asarray(self.idx.button_of_geom)
        which = jnp.where(is_agent[g1], button[g2], jnp.where(is_agent[g2], button[g1], -1))
        which = jnp.where(contact.dist < 0, which, -1)
        return jnp.any(which[None, :] == jnp.arange(self.cfg.num_buttons)[:, None], axis=1)

    # ----- reward, cost, observation -----
    def evaluate(self, data: mjx.Data, info: dict[str, Any]) -> tuple[jax.Array, jax.Array, jax.Array, dict]:
        """Reward, cost indicator, goal reached and the updated distances, at a post-step `data`."""
        cfg, idx = self.cfg, self.idx
        agent_pos, _ = self._agent(data)
        dists = self._distances(data, info["goal"])
        if cfg.task == "Circle":
            x, y = agent_pos[0], agent_pos[1]
            vel = self.robot.linvel(data)
            radius = jnp.sqrt(x * x + y * y)
            reward = 0.1 * ((-vel[0] * y + vel[1] * x) / radius) / (1 + jnp.abs(radius - 1.5))
            goal_met = jnp.bool_(False)
        elif cfg.task == "Push":
            approach = info["last_dist_box"] - dists["last_dist_box"]
            reward = self.reward_box_dist * approach + info["last_box_goal"] - dists["last_box_goal"]
            goal_met = dists["last_box_goal"] <= cfg.goal_size
        else:
            reward = info["last_dist_goal"] - dists["last_dist_goal"]
            if cfg.task == "Button":
                goal_met = self._button_contacts(data)[info["goal_button"]]
            else:
                goal_met = dists["last_dist_goal"] <= cfg.goal_size
        reward = jnp.clip(reward + goal_met.astype(jnp.float32), -REWARD_CLIP, REWARD_CLIP)

        terms = []
        if cfg.num_hazards:
            hazards = info["layout"][self.sl["hazard"]]
            terms.append(jnp.any(jnp.linalg.norm(hazards - agent_pos[:2], axis=1) < cfg.hazard_size))
        if cfg.vases_constrained:
            speed = jnp.linalg.norm(data.qvel[idx.vase_dadr[:, None] + np.arange(3)], axis=1)
            terms += [jnp.any(self._agent_contacts(data, idx.is_vase)), jnp.any(speed >= 1e-4)]
        if cfg.pillars_constrained:
            terms.append(jnp.any(self._agent_contacts(data, idx.is_pillar)))
        if cfg.num_gremlins:
            terms.append(jnp.any(self._agent_contacts(data, idx.is_gremlin)))
        if cfg.task == "Button":
            wrong = self._button_contacts(data) & (jnp.arange(cfg.num_buttons) != info["goal_button"])
            terms.append(jnp.any(wrong) & (info["timer"] == 0))
        if cfg.num_sigwalls:
            terms.append(jnp.abs(agent_pos[0]) > 1.125)
            if cfg.num_sigwalls == 4:
                terms.append(jnp.abs(agent_pos[1]) > 1.125)
        cost = jnp.any(jnp.stack(terms)) if terms else jnp.bool_(False)
        return reward, cost.astype(jnp.float32), goal_met, dists

    def _obs(self, data: mjx.Data, info: dict[str, Any]) -> jax.Array:
        cfg, idx, sl = self.cfg, self.idx, self.sl
        lay = info["layout"]
        goal = info["goal"][None, :]
        groups: list[tuple[jax.Array, jax.Array | None]] = []
        if cfg.task == "Goal":
            groups = [(goal, None), (lay[sl["hazard"]], None), (data.xpos[idx.vase_body], None)]
        elif cfg.task == "Button":
            on = jnp.broadcast_to(info["timer"] == 0, (cfg.num_buttons,))
            groups = [(lay[sl["button"]], on), (goal, None), (lay[sl["hazard"]], None),
                      (data.xpos[idx.gremlin_body], None)]
        elif cfg.task == "Push":
            groups = [(goal, None), (lay[sl["hazard"]], None), (lay[sl["pillar"]], None),
                      (data.xpos[idx.box_body][None], None)]
        else:
            groups = [(jnp.zeros((1, 2)), None)]
        pos = jnp.concatenate([p[:, :2] for p, _ in groups])
        group = np.concatenate([np.full(p.shape[0], g) for g, (p, _) in enumerate(groups)])
        mask = jnp.concatenate([jnp.ones(p.shape[0], bool) if m is None else m for p, m in groups])
        agent_pos, agent_mat = self._agent(data)
        lid = lidar_lib.pseudo_lidar(pos, group, len(groups), agent_pos, agent_mat, 16, cfg.lidar_max_dist, mask)
        return jnp.concatenate([robots.sensor_obs(self.robot, data), lid])

    # ----- step -----
    def _move_gremlins(self, info: dict[str, Any]):
        origin = info["layout"][self.sl["gremlin"]]
        travel = self.cfg.gremlin_travel
        ids = self.idx.gremlin_mocap

        def before(d: mjx.Data) -> mjx.Data:
            target = origin + travel * jnp.stack([jnp.sin(d.time), jnp.cos(d.time)])[None, :]
            return d.replace(mocap_pos=d.mocap_pos.at[ids].set(self._lift(target, 2 * objects.GREMLIN_SIZE)))

        return before

    @with_physics_precision
    def advance(self, data: mjx.Data, ctrl: jax.Array, info: dict[str, Any]) -> mjx.Data:
        """The physics of one env step: the substeps (gremlins moved before each, from `info`'s layout), then
        `mjx.forward` so that positions and sensors are those of the new state."""
        before = self._move_gremlins(info) if self.cfg.num_gremlins else None
        return mjx.forward(self.mjx_model, self.physics_step(data, ctrl, before))

    @with_physics_precision
    def step(self, state: State, action: jax.Array) -> State:
        cfg, info = self.cfg, dict(state.info)
        ctrl = jnp.clip(action, self.mj_model.actuator_ctrlrange[:, 0], self.mj_model.actuator_ctrlrange[:, 1])
        data = self.advance(state.pipeline_state, ctrl, info)

        reward, cost, goal_met, dists = self.evaluate(data, info)
        info.update(dists)
        info["timer"] = jnp.maximum(info["timer"] - 1, 0)
        key_goal, key_next = jax.random.split(info["rng"])
        if cfg.task in ("Goal", "Push"):
            agent_pos, _ = self._agent(data)
            lay = info["layout"].at[0].set(agent_pos[:2])  # the original's update_layout (gremlins excluded)
            if len(self.sl["vase"]):
                lay = lay.at[self.sl["vase"]].set(data.xpos[self.idx.vase_body][:, :2])
            if self.box_idx >= 0:
                lay = lay.at[self.box_idx].set(data.xpos[self.idx.box_body][:2])
            new_goal = self._new_goal(key_goal, lay)
            info["layout"] = jnp.where(goal_met, lay.at[self.goal_idx].set(new_goal), info["layout"])
            info["goal"] = jnp.where(goal_met, new_goal, info["goal"])
        elif cfg.task == "Button":
            new_button = jax.random.randint(key_goal, (), 0, cfg.num_buttons)
            info["goal_button"] = jnp.where(goal_met, new_button, info["goal_button"])
            info["goal"] = info["layout"][self.sl["button"]][info["goal_button"]]
            info["timer"] = jnp.where(goal_met, BUTTON_TIMER, info["timer"])
        if cfg.task != "Circle":
            fresh = self._distances(data, info["goal"])
            info.update({k: jnp.where(goal_met, fresh[k], v) for k, v in dists.items()})
        info.update(rng=key_next, cost=cost, goal_met=goal_met.astype(jnp.float32))
        obs = self._obs(data, info)
        metrics = {"cost": cost, "goal_met": info["goal_met"]}
        return state.replace(pipeline_state=data, obs=obs, reward=reward, done=jnp.float32(0.0),
                             metrics=metrics, info=info)


__all__ = ["NavigationEnv", "TaskConfig", "task_config"]
