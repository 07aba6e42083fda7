"""LoRA adapters (copdt_jax.lora): hand-computed merges, the default targets, and training only the adapters."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util

from copdt_jax import lora
from tiny_copdt import tiny


def test_merge_equals_hand_computed_low_rank_update():
    w = jnp.arange(12, dtype=jnp.float32).reshape(3, 4)
    a = jnp.array([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]])
    b = jnp.array([[1.0, 0.0, 0.0, -1.0], [0.0, 0.5, 0.0, 0.0]])
    params = {"net": {"layer": {"kernel": w, "bias": jnp.ones(4)}}}
    adapters = {"net": {"layer": {"kernel": {"a": a, "b": b}}}}
    cfg = lora.LoRAConfig(rank=2, targets=r"net/layer/kernel")  # alpha = 2r = 4 -> scale 2
    merged = lora.merge(params, adapters, cfg)
    expected = np.arange(12, dtype=np.float32).reshape(3, 4) + 2.0 * np.array(
        [[1, 0, 0, -1], [0, 1, 0, 0], [1, 0.5, 0, -1]], np.float32)
    np.testing.assert_allclose(np.asarray(merged["net"]["layer"]["kernel"]), expected)
    np.testing.assert_array_equal(np.asarray(merged["net"]["layer"]["bias"]), np.ones(4))
    merged = lora.merge(params, adapters, lora.LoRAConfig(rank=2, alpha=1.0, targets=r"net/layer/kernel"))
    np.testing.assert_allclose(np.asarray(merged["net"]["layer"]["kernel"] - w), 0.5 * np.asarray(a @ b))


def test_per_environment_kernels_get_their_own_factors():
    w = jax.random.normal(jax.random.PRNGKey(0), (2, 5, 3))  # stacked per-environment head
    cfg = lora.LoRAConfig(rank=2, targets=r"head/kernel")
    adapters = lora.init_adapters(jax.random.PRNGKey(1), {"head": {"kernel": w}}, cfg)
    assert adapters["head"]["kernel"]["a"].shape == (2, 5, 2) and adapters["head"]["kernel"]["b"].shape == (2, 2, 3)
    adapters["head"]["kernel"]["b"] = jax.random.normal(jax.random.PRNGKey(2), (2, 2, 3))
    merged = lora.merge({"head": {"kernel": w}}, adapters, cfg)["head"]["kernel"]
    for e in range(2):
        f = adapters["head"]["kernel"]
        np.testing.assert_allclose(np.asarray(merged[e]), np.asarray(w[e] + 2.0 * f["a"][e] @ f["b"][e]), rtol=1e-6)


def test_default_targets_are_the_transformer_and_cprtg_mlp_and_start_at_the_base():
    _, params = tiny()
    base = {"dt": params["dt"], "cprtg": params["cprtg"]}
    adapters = lora.init_adapters(jax.random.PRNGKey(0), base, lora.LoRAConfig(rank=2))
    paths = {"/".join(p[:-1]) for p in traverse_util.flatten_dict(adapters)}
    assert paths == {"dt/block_0/attn/qkv/kernel", "dt/block_0/attn/out/kernel", "dt/block_0/mlp_in/kernel",
                     "dt/block_0/mlp_out/kernel", "cprtg/mlp/layer_0/kernel", "cprtg/mlp/layer_1/kernel"}
    merged = lora.merge(base, adapters, lora.LoRAConfig(rank=2))  # b = 0: W' = W exactly
    for x, y in zip(jax.tree.leaves(base), jax.tree.leaves(merged)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert lora.count(adapters) == 2 * (16 + 48) + 2 * (16 + 16) + 2 * (16 + 64) * 2 + 2 * (40 + 16) + 2 * (16 + 2)


def test_adapted_loss_trains_only_the_adapters():
    """Gradient descent on a LoRA loss fits a rank-1 target change of a linear map; the base never moves."""
    rng = np.random.default_rng(0)
    w0 = jnp.asarray(rng.normal(size=(4, 3)), jnp.float32)
    u, v = rng.normal(size=(4, 1)), rng.normal(size=(1, 3))
    x = jnp.asarray(rng.normal(size=(64, 4)), jnp.float32)
    y = x @ (w0 + jnp.asarray(u @ v, jnp.float32))

    def loss(params, frozen, batch, key):
        return jnp.mean((batch[0] @ params["lin"]["kernel"] - batch[1]) ** 2), {}

    cfg = lora.LoRAConfig(rank=1, targets=r"lin/kernel")
    base = {"lin": {"kernel": w0}}
    adapters = lora.init_adapters(jax.random.PRNGKey(0), base, cfg)
    f = lora.adapt_loss(loss, cfg)
    grad = jax.jit(jax.grad(lambda ad: f(ad, {lora.BASE_KEY: base}, (x, y), None)[0]))
    first = float(f(adapters, {lora.BASE_KEY: base}, (x, y), None)[0])
    for _ in range(500):
        adapters = jax.tree.map(lambda p, g: p - 0.05 * g, adapters, grad(adapters))
    last = float(f(adapters, {lora.BASE_KEY: base}, (x, y), None)[0])
    assert last < 1e-3 * first
    delta = np.asarray(lora.merge(base, adapters, cfg)["lin"]["kernel"] - w0)
    np.testing.assert_allclose(delta, u @ v, atol=2e-2)
    assert np.linalg.matrix_rank(delta, tol=1e-4) == 1


def test_bad_configurations_are_refused():
    with pytest.raises(ValueError, match="rank"):
        lora.LoRAConfig(rank=0)
    with pytest.raises(ValueError, match="regular expression"):
        lora.LoRAConfig(targets="(")
    with pytest.raises(ValueError, match="match no kernel"):
        lora.init_adapters(jax.random.PRNGKey(0), {"x": {"kernel": jnp.ones((2, 2))}}, lora.LoRAConfig(targets="y"))
    with pytest.raises(ValueError, match="no kernel"):
        lora.merge({"x": {"kernel": jnp.ones((2, 2))}}, {"z": {"kernel": {"a": jnp.ones((2, 1)), "b": jnp.ones((1, 2))}}},
                   lora.LoRAConfig(rank=1))
