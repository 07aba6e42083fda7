"""Update machinery (non-finite skip, warmup, scan == repeated single updates) and checkpoint round trips."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from copdt_jax import config as config_lib
from copdt_jax.checkpoint import Checkpointer, CheckpointError
from copdt_jax.config import OptimConfig
from copdt_jax.optim import TrainState, make_optimizer, make_scanned_updates, make_update


def quadratic_loss(params, frozen, batch, key):
    del key
    loss = jnp.sum((params["w"] - batch) ** 2) * frozen
    return loss, {"w0": params["w"][0]}


def test_warmup_schedule_and_plain_adam_step():
    opt = make_optimizer(OptimConfig(learning_rate=1e-2, warmup_steps=10, weight_decay=0.0, grad_clip=100.0))
    params = {"w": jnp.array([1.0, -2.0])}
    state = TrainState.create(params, opt)
    state, _ = jax.jit(make_update(quadratic_loss, opt))(state, 1.0, jnp.zeros(2), jax.random.PRNGKey(0))
    # First Adam step moves each coordinate by lr_0 * sign(grad), lr_0 = 1e-2 / 10 (linear warmup start).
    np.testing.assert_allclose(np.asarray(state.params["w"]), [1.0 - 1e-3, -2.0 + 1e-3], rtol=1e-5)
    assert int(state.step) == 1


def test_nonfinite_update_is_skipped_and_reported():
    opt = make_optimizer(OptimConfig(warmup_steps=0))
    state = TrainState.create({"w": jnp.ones(2)}, opt)
    new_state, metrics = make_update(quadratic_loss, opt)(state, jnp.nan, jnp.zeros(2), jax.random.PRNGKey(0))
    assert float(metrics["nonfinite"]) == 1.0
    np.testing.assert_array_equal(np.asarray(new_state.params["w"]), np.ones(2))
    assert int(new_state.step) == 0


def test_scanned_updates_equal_repeated_single_updates():
    opt = make_optimizer(OptimConfig(learning_rate=1e-1, warmup_steps=3))
    sample = lambda data, key: data + jax.random.normal(key, (2,))
    run = jax.jit(make_scanned_updates(quadratic_loss, opt, sample, num_updates=5))
    state0 = TrainState.create({"w": jnp.zeros(2)}, opt)
    key = jax.random.PRNGKey(3)
    scanned, metrics = run(state0, 1.0, jnp.ones(2), key)
    update = make_update(quadratic_loss, opt)
    state = state0
    for key_t in jax.random.split(key, 5):
        key_batch, key_loss = jax.random.split(key_t)
        state, _ = update(state, 1.0, sample(jnp.ones(2), key_batch), key_loss)
    np.testing.assert_allclose(np.asarray(scanned.params["w"]), np.asarray(state.params["w"]), rtol=1e-5, atol=1e-7)
    assert float(metrics["nonfinite"]) == 0.0


def test_checkpoint_save_restore_identical(tmp_path):
    opt = make_optimizer(OptimConfig())
    state = TrainState.create({"w": jnp.arange(4.0), "b": {"c": jnp.ones((2, 3))}}, opt)
    meta = {"config": config_lib.to_dict(config_lib.small()), "stage": "dt"}
    ck = Checkpointer(tmp_path / "ck")
    ck.save(7, state, meta)
    assert ck.latest_step() == 7
    target = TrainState.create({"w": jnp.zeros(4), "b": {"c": jnp.zeros((2, 3))}}, opt)
    restored, restored_meta = Checkpointer(tmp_path / "ck").restore(target)
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(restored)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert config_lib.from_dict(restored_meta["config"]) == config_lib.small()


def test_checkpoint_keeps_zero_size_leaves(tmp_path):
    """MJX states hold empty arrays (e.g. `act` with no stateful actuators), which orbax cannot save alone."""
    state = {"act": jnp.zeros((64, 0)), "ids": jnp.zeros((0,), jnp.int32), "q": jnp.arange(3.0)}
    Checkpointer(tmp_path / "ck").save(2, state, {})
    restored, _ = Checkpointer(tmp_path / "ck").restore(jax.tree.map(jnp.zeros_like, state))
    chex.assert_trees_all_equal_shapes_and_dtypes(restored, state)
    np.testing.assert_array_equal(restored["q"], state["q"])


def test_checkpoint_errors(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint"):
        Checkpointer(tmp_path / "empty").restore({"w": jnp.zeros(2)})
    ck = Checkpointer(tmp_path / "ck")
    ck.save(1, {"w": jnp.zeros(2)}, {})
    with pytest.raises(CheckpointError, match="does not match"):
        ck.restore({"w": jnp.zeros(5), "extra": jnp.zeros(1)})


def test_config_dict_round_trip_and_unknown_key():
    cfg = config_lib.variant(config_lib.paper(), "simp_pe")
    assert config_lib.from_dict(config_lib.to_dict(cfg)) == cfg
    bad = config_lib.to_dict(cfg)
    bad["dt"]["embedd_dim"] = 3
    with pytest.raises(ValueError, match="embedd_dim"):
        config_lib.from_dict(bad)
