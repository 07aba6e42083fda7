#!/usr/bin/env bash
# Creates .venv beside this file and installs the project with its test extras (CPU JAX from PyPI).
set -euo pipefail
cd "$(dirname "$0")"
python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[test]"
.venv/bin/python -c "import jax, mujoco, mujoco.mjx, flax, optax, orbax.checkpoint, brax, h5py; print('jax', jax.__version__, 'mujoco', mujoco.__version__, 'on', jax.devices()[0].platform)"
