"""Hand-built Car navigation observations for the scripted-controller tests (test_scripted_push/_goal.py):
24 sensor values, then one 16-bin, 3 m pseudo-lidar per object group, as `envs.navigation` writes them."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from envs.navigation import lidar as lidar_lib
from train.scripted_push import CAR_SENSORS


def rot(yaw):
    """The rotation matrix [3, 3] of a yaw about z."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32)


def car_obs(objects, groups, agent=(0.0, 0.0), yaw=0.0, forward_speed=0.0):
    """The observation of a Car at `agent` / `yaw`: zero sensors but the velocimeter's y (minus the forward
    speed), then the lidars of `groups` in order (`objects`: group -> [K, 2] world positions, absent: none)."""
    pos = [np.asarray(objects.get(g, np.zeros((0, 2))), np.float32).reshape(-1, 2) for g in groups]
    group = np.concatenate([np.full(len(p), i) for i, p in enumerate(pos)]).astype(int)
    lid = (lidar_lib.pseudo_lidar(jnp.asarray(np.concatenate(pos)), group, len(groups),
                                  jnp.array([agent[0], agent[1], 0.1]), jnp.asarray(rot(yaw)), 16, 3.0)
           if len(group) else jnp.zeros(len(groups) * 16))
    sensors = np.zeros(CAR_SENSORS, np.float32)
    sensors[4] = -forward_speed
    return jnp.concatenate([jnp.asarray(sensors), lid]).astype(jnp.float32)
