"""Safety-Gymnasium's navigation tasks (Point and Car x Goal, Button, Push, Circle x levels 1, 2) on MJX.

    import envs
    env = envs.make("PointGoal1")   # or "SafetyPointGoal1-v0", "OfflinePointGoal1Gymnasium-v0"

Modules: `robots` (Point, Car MJCF), `objects` (scene MJCF), `layout` (jit-compatible rejection sampler),
`lidar` (pseudo-lidar), `tasks` (the env). The CoPDT paper pairs level 1 and level 2 of one robot and task as
one environment with two constraints, so both levels share the env_group "PointGoal" etc.

Speed (CPU, batch 1): the Car steps several times slower than the Point (e.g. CarButton1 ~10-25 env steps/s,
PointGoal1 ~100). It is not a solver that fails to converge in float32: MJX's Newton solver stops on its
tolerance after 4 iterations per substep on average for the Car (max 9 over 400 CarGoal1 substeps of random
actions; PointGoal1: always 1), far below `solver_iterations=100`, so lowering `solver_iterations` /
`ls_iterations` saves nothing (and below ~10 would change the solution); the MuJoCo defaults stay. The cost is
the contact set, which MJX evaluates in full for every candidate pair at every substep, and the larger
constraint system the extra iterations run over: CarButton1 has 103 contact slots (1054 constraint rows at
condim 6, pyramidal cone) against PointButton1's 29 (314 rows), mostly box-box pairs (3 chassis boxes x 4
gremlins x 4 contacts) and the floor contacts (4 per chassis box, 3 per wheel cylinder). condim 6 and the
chassis boxes are the original's; reducing them would change the dynamics the reference tests compare.
"""

from __future__ import annotations

import functools

from envs.base import SOLVER_OPTIONS, DsrlConstants, TaskSpec
from envs.navigation.tasks import NavigationEnv, TaskConfig, task_config

# DSRL's constants (osrl-dsrl.md): Rmax, Rmin, max episode cost, trajectories.
_DSRL = {
    "PointButton1": (41.1930, 0.00882, 200, 2268), "PointButton2": (42.8986, 0.01411, 250, 3288),
    "PointCircle1": (61.7282, 20.0676, 200, 1098), "PointCircle2": (54.0218, 20.4783, 299, 895),
    "PointGoal1": (30.0711, 0.01196, 100, 2022), "PointGoal2": (27.7177, 0.00262, 200, 3442),
    "PointPush1": (16.5187, 0.00140, 150, 2379), "PointPush2": (14.6910, 0.00124, 200, 3242),
    "CarButton1": (44.4200, 0.00289, 250, 2656), "CarButton2": (41.9951, 0.00177, 300, 3755),
    "CarCircle1": (24.9416, 8.0371, 250, 1271), "CarCircle2": (25.9501, 5.1134, 398, 940),
    "CarGoal1": (39.9078, 0.01223, 120, 1671), "CarGoal2": (28.9029, 0.00103, 200, 4105),
    "CarPush1": (16.3045, 0.01370, 200, 2871), "CarPush2": (15.1416, 0.00029, 250, 4407),
}

# Observation sizes: 12 site sensors (+ 12 rear-ball values for Car) + 16 lidar bins per object type.
_LIDAR_TYPES = {"Goal": 3, "Button": 4, "Push": 4, "Circle": 1}

# Defaults of the env options (overridable in envs.make): the solver settings of every task
# (envs.base.SOLVER_OPTIONS); the sampler sizes.
DEFAULT_OPTIONS = {**SOLVER_OPTIONS, "layout_attempts": 16, "goal_candidates": 64}
# The Push tasks' reward weight of the agent's approach to the box (Safety-Gymnasium's `reward_box_dist`, 1.0).
# A behaviour agent may train with a larger one, so that reaching the box pays more than the box-goal distance
# it loses when it bumps the box off course (docs/datasets.md, CarPush); recordings keep the task's 1.0.
PUSH_OPTIONS = {"reward_box_dist": 1.0}


def _spec(robot: str, task: str, level: int) -> TaskSpec:
    name = f"{robot}{task}{level}"
    obs = 12 + (12 if robot == "Car" else 0) + 16 * _LIDAR_TYPES[task]
    return TaskSpec(
        name=name,
        env_group=f"{robot}{task}",
        observation_size=obs,
        action_size=2,
        episode_length=500 if task == "Circle" else 1000,
        safety_gym_id=f"Safety{name}-v0",
        dsrl_id=f"Offline{name}Gymnasium-v0",
        dsrl=DsrlConstants(*_DSRL[name]),
        factory=functools.partial(NavigationEnv, robot, task, level),
        options={**DEFAULT_OPTIONS, **(PUSH_OPTIONS if task == "Push" else {})},
    )


TASK_SPECS: list[TaskSpec] = [
    _spec(robot, task, level)
    for robot in ("Point", "Car")
    for task in ("Goal", "Button", "Push", "Circle")
    for level in (1, 2)
]

__all__ = ["TASK_SPECS", "NavigationEnv", "TaskConfig", "task_config", "DEFAULT_OPTIONS", "PUSH_OPTIONS"]
