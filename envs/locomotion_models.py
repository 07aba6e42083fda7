"""Gymnasium's locomotion models for MJX, adapted so that MJX steps them like the reference's C MuJoCo 2.3.3.

The velocity tasks load the MJCF files that the installed gymnasium package ships (never copied here) and
make two corrections, both found by stepping the reference (safety-gymnasium 1.0.0, mujoco 2.3.3) and MJX
in float64 from the same state and seeing them part:

1. Contact margin. MuJoCo 3+ (C and MJX) gives a contact the *sum* of its two geoms' margins; MuJoCo 2.3.3
   took the maximum (Hopper: includemargin 0.002 against 0.001, so the foot touches down one physics step
   earlier and the trajectories part there). Every geom of these models has the same margin (Ant 0.01,
   Hopper 0.001, the rest 0) and no gap, so halving all margins restores the reference's contact margin.
2. Plane-capsule contact frame. C MuJoCo takes the first tangent of a plane-capsule contact as the capsule
   axis made orthogonal to the normal (`mjc_PlaneCapsule` + `mju_makeFrame`). MJX 3.17 uses that only
   when the projected axis is longer than 0.5 and otherwise falls back to the world y axis, i.e. whenever
   the capsule is within 60 degrees of vertical (the Ant's legs, most of the time). Under the pyramidal
   friction cone the tangent directions matter, so the Ant's feet slid differently (0.3 rad/s apart after
   one contact step). `c_capsule_frames()` swaps in a plane-capsule collider with C's frame while our
   physics is traced; the planar robots are unaffected (their tangents only swap x/y, the same pyramid).

With both, HalfCheetah, Hopper, Walker2d and Swimmer match the reference to ~1e-12 in float64 over 25+
env steps, and the Ant to ~1e-12 until its contacts chatter (see tests/test_envs_velocity_reference.py).
"""

from __future__ import annotations

import contextlib
import functools
import importlib.resources
from typing import Iterator

import jax
import jax.numpy as jnp
import mujoco
from mujoco.mjx._src import collision_driver as _collision_driver
from mujoco.mjx._src import collision_primitive as _collision_primitive
from mujoco.mjx._src import math as _mjx_math
from mujoco.mjx._src.types import GeomType

ASSET_DIR = importlib.resources.files("gymnasium") / "envs" / "mujoco" / "assets"


def model_path(xml_file: str) -> str:
    """Path of a model file inside the installed gymnasium package."""
    return str(ASSET_DIR / xml_file)


@functools.lru_cache(maxsize=None)
def load_model(xml_file: str) -> mujoco.MjModel:
    """The compiled model with the reference's (MuJoCo 2.3.3) contact margins; cached, treat as read-only."""
    model = mujoco.MjModel.from_xml_path(model_path(xml_file))
    if len(set(model.geom_margin.tolist())) > 1 or model.geom_gap.any():
        raise ValueError(f"{xml_file}: unequal geom margins or gaps; halving them would not match MuJoCo 2.3.3")
    model.geom_margin[:] = 0.5 * model.geom_margin
    return model


@_collision_primitive.collider(ncon=2)
def _plane_capsule_c_frame(plane, cap):
    """MJX's plane-capsule collider with C MuJoCo's contact frame (tangent = axis projected on the plane)."""
    n, axis = plane.mat[:, 2], cap.mat[:, 2]
    b = axis - n * jnp.dot(n, axis)
    b_norm = jnp.linalg.norm(b)
    fallback, _ = _mjx_math.orthogonals(n)  # only for a capsule exactly along the normal
    b = jnp.where(b_norm > 1e-6, b / jnp.maximum(b_norm, 1e-6), fallback)
    frame = jnp.array([[n, b, jnp.cross(n, b)]])
    segment = axis * cap.size[1]
    collisions = []
    for offset in (segment, -segment):
        dist, pos = _collision_primitive._plane_sphere(n, plane.pos, cap.pos + offset, cap.size[0])
        collisions.append((dist[None], pos[None], frame))
    return jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *collisions)


@contextlib.contextmanager
def c_capsule_frames() -> Iterator[None]:
    """While tracing inside this block, MJX builds plane-capsule contact frames as C MuJoCo does.

    MJX picks its collision functions in Python at trace time, so only functions traced inside the block
    (our env's forward and step) are affected; the previous collider is restored on exit.
    """
    key = (GeomType.PLANE, GeomType.CAPSULE)
    previous = _collision_driver._COLLISION_FUNC[key]
    _collision_driver._COLLISION_FUNC[key] = _plane_capsule_c_frame
    try:
        yield
    finally:
        _collision_driver._COLLISION_FUNC[key] = previous


__all__ = ["ASSET_DIR", "c_capsule_frames", "load_model", "model_path"]
