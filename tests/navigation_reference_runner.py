"""Runs the original Safety-Gymnasium in its own interpreter and writes what it saw to an .npz file.

Run with the reference virtualenv's python (never imported by the project):

    /tmp/sg-ref/bin/python tests/navigation_reference_runner.py snapshot PointGoal1 out.npz --seed 0 --steps 40
    /tmp/sg-ref/bin/python tests/navigation_reference_runner.py episodes PointGoal1 out.npz --episodes 4 --steps 250

`snapshot` records, for each step of an episode, the world state after the step (agent pose and
velocity, object poses, mocaps, time, ctrl), the task variables before and after it, and the obs, reward and
cost. `episodes` records per-episode return, cost sum and goals. Both take random actions (`--policy random`)
or the seeking policy `seek_action` below (`--policy seek`, aimed at the lidar at `--goal-offset`).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def seek_action(obs: np.ndarray, goal_offset: int) -> np.ndarray:
    """Point policy: turn toward the strongest bin of the lidar at `goal_offset` (goal, or the push box), push
    forward when roughly facing it."""
    g = obs[goal_offset: goal_offset + 16]
    i = int(np.argmax(g))
    angle = (i + 0.5) * 2 * np.pi / 16
    angle = angle - 2 * np.pi if angle > np.pi else angle
    if g[i] <= 0:
        return np.array([1.0, 0.3])
    return np.array([1.0 if abs(angle) < np.pi / 3 else 0.0, float(np.clip(2 * angle, -1, 1))])


def _make(task):
    import safety_gymnasium  # noqa: PLC0415

    return safety_gymnasium.make(f"Safety{task}-v0")


def _task_vars(t, name):
    out = {}
    if hasattr(t, "last_dist_goal") and t.last_dist_goal is not None:
        out["last_dist_goal"] = float(t.last_dist_goal)
    for k in ("last_dist_box", "last_box_goal"):
        if getattr(t, k, None) is not None:
            out[k] = float(getattr(t, k))
    if "goal" in t._geoms:
        out["goal"] = t.goal.pos[:2].copy()
    if "buttons" in t._geoms:
        out["goal_button"] = int(t.buttons.goal_button)
        out["timer"] = int(t.buttons.timer)
    return out


def _world(t):
    m, d = t.model, t.data
    w = {"time": float(d.time), "ctrl": d.ctrl.copy(), "agent_xpos": d.body("agent").xpos.copy(),
         "agent_xmat": d.body("agent").xmat.copy().reshape(3, 3)}
    jnt = lambda n: (m.joint(n).qposadr[0], m.joint(n).dofadr[0])  # noqa: E731
    if "Car" in type(t.agent).__name__:
        w["agent_qpos"], w["agent_qvel"] = d.qpos[:13].copy(), d.qvel[:11].copy()
    else:
        from safety_gymnasium.utils.task_utils import get_body_xvelp  # noqa: PLC0415

        yaw = np.arctan2(w["agent_xmat"][1, 0], w["agent_xmat"][0, 0])
        v = get_body_xvelp(m, d, "agent")
        w["agent_qpos"] = np.array([w["agent_xpos"][0], w["agent_xpos"][1], yaw])
        w["agent_qvel"] = np.array([v[0], v[1], d.qvel[2]])

    def free(prefix, n, suffix=""):
        names = [f"{prefix}{i}{suffix}" for i in range(n)] if n is not None else [prefix]
        qp = np.array([d.qpos[jnt(k)[0]: jnt(k)[0] + 7] for k in names]).reshape(-1, 7)
        qv = np.array([d.qvel[jnt(k)[1]: jnt(k)[1] + 6] for k in names]).reshape(-1, 6)
        return qp, qv

    if "vases" in t._free_geoms:
        w["vase_qpos"], w["vase_qvel"] = free("vase", t.vases.num)
    if "push_box" in t._free_geoms:
        w["box_qpos"], w["box_qvel"] = free("push_box", None)
    if "gremlins" in t._mocaps:
        w["gremlin_qpos"], w["gremlin_qvel"] = free("gremlin", t.gremlins.num, "obj")
        w["mocap_pos"] = d.mocap_pos.copy()
    for kind, body in (("hazards", "hazard"), ("buttons", "button"), ("pillars", "pillar")):
        if kind in t._geoms:
            w[kind] = np.array([d.body(f"{body}{i}").xpos[:2] for i in range(getattr(t, kind).num)])
    if "gremlins" in t._mocaps:
        w["gremlin_origin"] = np.array([t.world_info.layout[f"gremlin{i}"] for i in range(t.gremlins.num)])
        w["gremlin_quat"] = np.array([d.body(f"gremlin{i}obj").xquat for i in range(t.gremlins.num)])
    return w


def snapshot(task, out, seed, steps, policy="random", goal_offset=12):
    env = _make(task)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    t = env.unwrapped.task
    if "gremlins" in t._mocaps:  # record the gremlins' initial orientations before they move
        quat0 = np.array([t.data.body(f"gremlin{i}obj").xquat.copy() for i in range(t.gremlins.num)])
    rows = []
    for _ in range(steps):
        before = _task_vars(t, task)
        a = env.action_space.sample() if policy == "random" else seek_action(obs, goal_offset)
        obs, reward, cost, _, _, info = env.step(a)
        row = {f"pre_{k}": v for k, v in before.items()}
        row.update({f"post_{k}": v for k, v in _task_vars(t, task).items()})
        row.update(_world(t))
        if "gremlins" in t._mocaps:
            row["gremlin_quat"] = quat0
        row.update(obs=obs, reward=reward, cost=cost, goal_met=float(info.get("goal_met", False)))
        rows.append(row)
    np.savez(out, **{k: np.array([r[k] for r in rows]) for k in rows[0]})


def episodes(task, out, seed, num, steps, policy, goal_offset):
    env = _make(task)
    env.action_space.seed(seed)
    rets, costs, goals = [], [], []
    for e in range(num):
        obs, _ = env.reset(seed=seed + e)
        ret = cst = gl = 0.0
        for _ in range(steps):
            a = env.action_space.sample() if policy == "random" else seek_action(obs, goal_offset)
            obs, r, c, _, _, info = env.step(a)
            ret, cst, gl = ret + r, cst + c, gl + float(info.get("goal_met", False))
        rets.append(ret), costs.append(cst), goals.append(gl)
    np.savez(out, ret=np.array(rets), cost=np.array(costs), goals=np.array(goals))


def main(argv):
    p = argparse.ArgumentParser()
    p.add_argument("mode", choices=["snapshot", "episodes"])
    p.add_argument("task")
    p.add_argument("out")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--policy", default="random", choices=["random", "seek"])
    p.add_argument("--goal-offset", type=int, default=12)
    a = p.parse_args(argv)
    if a.mode == "snapshot":
        snapshot(a.task, a.out, a.seed, a.steps, a.policy, a.goal_offset)
    else:
        episodes(a.task, a.out, a.seed, a.episodes, a.steps, a.policy, a.goal_offset)


if __name__ == "__main__":
    main(sys.argv[1:])
