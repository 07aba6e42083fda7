"""Tiny CoPDT networks shared by tests/test_networks.py and tests/test_losses.py (built once per process).

Parameters are initialised under one jit with an "rbg" key: on XLA:CPU that compiles ~4x faster than
threefry; the library itself is indifferent to the key implementation.
"""

import functools

import jax

from copdt_jax import config as C
from copdt_jax.networks import init_params, make_copdt_networks

N_ENV, OBS, ACT, K = 2, 5, 3, 4


def tiny_cfg(prompt_mode="prioritized", cprtg_mode="gaussian", dropout=0.1) -> C.CoPDTConfig:
    return C.CoPDTConfig(
        codec=C.CodecConfig(state_dim=4, action_dim=2, hidden=(8,)),
        prompt=C.PromptConfig(mode=prompt_mode, z_dim=3, encoder_hidden=(8,), decoder_hidden=(8,)),
        cprtg=C.CPRTGConfig(mode=cprtg_mode, state_head_dim=4, state_head_hidden=(8,), hidden=(16,)),
        dt=C.DTConfig(embed_dim=16, num_layers=1, num_heads=2, context_len=K, state_head_dim=8,
                      state_head_hidden=(8,), action_head_dim=4, action_head_hidden=(8,), action_out_hidden=(8,),
                      max_timestep=20, dropout=dropout))


def key(seed: int = 0) -> jax.Array:
    return jax.random.key(seed, impl="rbg")


@functools.lru_cache(maxsize=None)
def tiny(prompt_mode="prioritized", cprtg_mode="gaussian", dropout=0.1, seed=0):
    """(networks, params) for `tiny_cfg(...)`."""
    nets = make_copdt_networks(tiny_cfg(prompt_mode, cprtg_mode, dropout), N_ENV, OBS, ACT)
    return nets, jax.jit(lambda k: init_params(nets, k))(key(seed))
