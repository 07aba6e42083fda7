"""Tests of copdt_jax.layers / networks / transformer: env selection, Eq. 5 routing, DT causality, shapes."""

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from copdt_jax import config as C
from copdt_jax.layers import EnvDense, EnvMLP, MLP
from copdt_jax.networks import PromptEncoder, init_params, make_copdt_networks

from tiny_copdt import ACT, K, N_ENV, OBS, key, tiny, tiny_cfg

B = 3


@pytest.fixture(scope="module")
def nets_params():
    return tiny()


def _dt_inputs(seed, b=B):
    ks = jax.random.split(jax.random.PRNGKey(seed), 6)
    return dict(ctg=jax.random.normal(ks[0], (b, K)), rtg=jax.random.normal(ks[1], (b, K)),
                obs=jax.random.normal(ks[2], (b, K, OBS)), actions=jax.random.normal(ks[3], (b, K, ACT)),
                timesteps=jnp.tile(jnp.arange(K), (b, 1)), mask=jnp.ones((b, K)),
                z=jax.random.normal(ks[4], (b, 3)))


@functools.partial(jax.jit, static_argnames=("nets", "deterministic"))
def _dt_apply(nets, p, inp, env=1, deterministic=True, key=None):
    return nets.dt.apply({"params": p}, inp["ctg"], inp["rtg"], inp["obs"], inp["actions"], inp["timesteps"],
                         inp["mask"], inp["z"], env, deterministic=deterministic,
                         rngs=None if key is None else {"dropout": key})


@functools.partial(jax.jit, static_argnames=("nets",))
def _cprtg_apply(nets, p, inp, env=1):
    return nets.cprtg.apply({"params": p}, inp["ctg"], inp["rtg"], inp["obs"], inp["actions"], inp["mask"],
                            inp["z"], env)


def test_env_dense_selects_env_params():
    x = np.arange(6, dtype=np.float32).reshape(2, 3)
    kernel = np.arange(3 * 3 * 2, dtype=np.float32).reshape(3, 3, 2) / 10
    bias = np.array([[0.0, 1.0], [2.0, 3.0], [4.0, 5.0]], np.float32)
    params = {"params": {"kernel": kernel, "bias": bias}}
    for env in range(3):
        out = EnvDense(3, 2).apply(params, x, env)
        np.testing.assert_allclose(out, x @ kernel[env] + bias[env], rtol=1e-6)
    with pytest.raises(ValueError):
        EnvDense(3, 2).apply(params, x, jnp.array([0, 1]))


def test_env_mlp_vmap_over_envs_equals_loop():
    rng = np.random.default_rng(0)
    w0, b0 = rng.normal(size=(3, 6, 4)).astype(np.float32), rng.normal(size=(3, 4)).astype(np.float32)
    w1, b1 = rng.normal(size=(3, 4, 2)).astype(np.float32), rng.normal(size=(3, 2)).astype(np.float32)
    p = {"params": {"layer_0": {"kernel": w0, "bias": b0}, "layer_1": {"kernel": w1, "bias": b1}}}
    mlp = EnvMLP(3, (4,), 2)
    chex.assert_trees_all_equal_shapes(jax.eval_shape(mlp.init, key(), jnp.zeros((5, 6)), 0), p)
    x = rng.normal(size=(3, 5, 6)).astype(np.float32)  # one [5, 6] batch per env
    apply = jax.jit(mlp.apply)
    vm = jax.jit(jax.vmap(mlp.apply, in_axes=(None, 0, 0)))(p, x, jnp.arange(3))
    for e in range(3):
        ref = np.maximum(x[e] @ w0[e] + b0[e], 0.0) @ w1[e] + b1[e]
        np.testing.assert_allclose(apply(p, x[e], e), ref, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(vm[e], ref, rtol=1e-5, atol=1e-5)


def test_factory_shapes(nets_params):
    nets, p = nets_params
    assert set(p) == {"codecs", "prompt_encoder", "prompt_decoders", "cprtg", "dt"}
    assert set(p["codecs"]) == {"e_s", "d_s", "e_a", "d_a", "g"}
    assert set(p["prompt_encoder"]) == {"p_s", "p_u"}
    chex.assert_shape(p["codecs"]["e_s"]["layer_0"]["kernel"], (N_ENV, OBS, 8))

    @jax.jit
    def run(p, inp):
        obs, act = jnp.ones((B, OBS)), jnp.ones((B, ACT))
        out = nets.codecs.apply({"params": p["codecs"]}, obs, act, obs, 1)
        z = nets.prompt_encoder.apply({"params": p["prompt_encoder"]}, jnp.ones((B, 7, 4)), jnp.ones((B, 7, 2)),
                                      jnp.ones((B, 7)), jnp.zeros((B, 7)), jnp.ones((B, 7)))
        dec = nets.prompt_decoders.apply({"params": p["prompt_decoders"]}, jnp.ones((B, 4)), jnp.ones((B, 2)), z)
        return out, z, dec

    inp = _dt_inputs(2)
    out, z, (s2, r, c) = run(p, inp)
    chex.assert_shape([out["es"], out["ea"], out["obs_rec"], out["act_rec"], out["g"]],
                      [(B, 4), (B, 2), (B, OBS), (B, ACT), (B, 2)])
    chex.assert_shape([z, s2, r, c], [(B, 3), (B, 4), (B,), (B,)])
    chex.assert_shape(_cprtg_apply(nets, p["cprtg"], inp, 0), [(B, K), (B, K)])
    mean, log_std, cost = _dt_apply(nets, p["dt"], inp)
    chex.assert_shape([mean, log_std, cost], [(B, K, ACT), (B, K, ACT), (B, K)])
    chex.assert_tree_all_finite((mean, log_std, cost))


def test_paper_sized_factory_builds():
    nets = make_copdt_networks(C.paper(), 13, 60, 8)
    shapes = jax.eval_shape(lambda k: init_params(nets, k), jax.random.PRNGKey(0))
    assert shapes["dt"]["block_2"]["attn"]["qkv"]["kernel"].shape == (512, 1536)
    assert shapes["dt"]["state_head"]["layer_3"]["kernel"].shape == (13, 128, 64)
    assert shapes["cprtg"]["mlp"]["layer_0"]["kernel"].shape[1] == 1024
    assert nets.cprtg.hist_len == 19 and nets.dt.z_prefix



def test_variants_set_their_switches_and_are_named():
    expected = {"copdt": "CoPDT", "wo_pe": "W/o PE", "simp_pe": "Simp PE", "wo_cp": "W/o CP", "det_cp": "Det CP",
                "wo_cd": "W/o CD", "small_dt": "CoPDT", "mtcdt": "MTCDT", "prompt_cdt": "Prompt-CDT"}
    assert set(expected) == set(C.VARIANTS)
    for name, label in expected.items():
        assert C.variant_label(C.variant(C.paper(), name)) == label, name
    assert C.variant(C.paper(), "small_dt").dt.embed_dim == 128
    assert C.variant_label(C.variant(C.variant(C.paper(), "wo_pe"), "wo_cd")) == "W/o PE + W/o CD"
    with pytest.raises(ValueError, match="unknown variant"):
        C.variant(C.paper(), "cdt_plus")


ENC = PromptEncoder("prioritized", z_dim=3, hidden=(8,))  # = tiny()'s prompt encoder
L = 6


@jax.jit
def _z(p, es, ea, r, costs, mask):
    return ENC.apply({"params": p}, es, ea, r, costs, mask)


def _prompt_inputs():
    ks = jax.random.split(jax.random.PRNGKey(3), 3)
    return jax.random.normal(ks[0], (L, 4)), jax.random.normal(ks[1], (L, 2)), jax.random.normal(ks[2], (L,))


def test_prompt_routing_values_and_gradients(nets_params):
    """Eq. 5: steps with c = 0 go through p_s, steps with c > 0 through p_u; z is their mean."""
    p = nets_params[1]["prompt_encoder"]
    es, ea, r = _prompt_inputs()
    x = jnp.concatenate([es, ea, r[:, None]], -1)
    out_s = MLP((8,), 3).apply({"params": p["p_s"]}, x)
    out_u = MLP((8,), 3).apply({"params": p["p_u"]}, x)
    ones, zeros = jnp.ones(L), jnp.zeros(L)
    mixed = jnp.array([0, 1, 0, 0, 1, 1.0])
    np.testing.assert_allclose(_z(p, es, ea, r, zeros, ones), out_s.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(_z(p, es, ea, r, ones, ones), out_u.mean(0), rtol=1e-5, atol=1e-6)
    want = jnp.where(mixed[:, None] > 0, out_u, out_s).mean(0)
    np.testing.assert_allclose(_z(p, es, ea, r, mixed, ones), want, rtol=1e-5, atol=1e-6)
    assert not np.allclose(_z(p, es, ea, r, zeros, ones), _z(p, es, ea, r, ones, ones))

    grad = jax.jit(jax.grad(lambda q, c: _z(q, es, ea, r, c, ones).sum()))
    norm = lambda t: sum(float(jnp.abs(a).sum()) for a in jax.tree.leaves(t))
    for costs, safe_grad, unsafe_grad in [(ones, False, True), (zeros, True, False), (mixed, True, True)]:
        g = grad(p, costs)
        assert (norm(g["p_s"]) > 0) == safe_grad and (norm(g["p_u"]) > 0) == unsafe_grad


def test_prompt_masked_steps_do_not_affect_z(nets_params):
    p = nets_params[1]["prompt_encoder"]
    es, ea, r = _prompt_inputs()
    mask = jnp.array([1, 1, 0, 1, 0, 0.0])
    costs = jnp.array([0, 1, 0, 0, 1, 0.0])
    z = _z(p, es, ea, r, costs, mask)
    z_garbage = _z(p, es.at[2].set(100.0).at[4].set(-50.0), ea, r, costs.at[2].set(1.0), mask)
    np.testing.assert_allclose(z, z_garbage, rtol=1e-6)
    keep = jnp.array([0, 1, 3])
    z_short = ENC.apply({"params": p}, es[keep], ea[keep], r[keep], costs[keep], jnp.ones(3))
    np.testing.assert_allclose(z, z_short, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("mode", ["simple", "none"])
def test_other_prompt_modes(mode):
    enc = PromptEncoder(mode, z_dim=3, hidden=(8,))
    args = (jnp.ones((2, 5, 4)), jnp.ones((2, 5, 2)), jnp.ones((2, 5)), jnp.array([[0, 1, 0, 0, 1.0]] * 2),
            jnp.ones((2, 5)))
    p = jax.jit(enc.init)(key(), *args)
    apply = jax.jit(enc.apply)
    z = apply(p, *args)
    chex.assert_shape(z, (2, 3))
    if mode == "none":
        assert not p.get("params") and not np.any(z)
    else:
        assert set(p["params"]) == {"p"}
        # The cost is an input of the single MLP, so it changes z.
        assert not np.allclose(z, apply(p, *args[:3], jnp.zeros((2, 5)), args[4]))


class TestDecisionTransformer:
    def test_causality(self, nets_params):
        nets, p = nets_params
        inp = _dt_inputs(4)
        mean, log_std, cost = _dt_apply(nets, p["dt"], inp)
        # Change the action token of step 2: the action at steps <= 2 is read before it, the cost at step 2
        # after it.
        mean2, log_std2, cost2 = _dt_apply(nets, p["dt"], {**inp, "actions": inp["actions"].at[:, 2].add(3.0)})
        np.testing.assert_allclose(mean2[:, :3], mean[:, :3], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(log_std2[:, :3], log_std[:, :3], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(cost2[:, :2], cost[:, :2], rtol=1e-5, atol=1e-6)
        assert not np.allclose(cost2[:, 2], cost[:, 2]) and not np.allclose(mean2[:, 3], mean[:, 3])
        # Change the RTG of step 1: steps 0 unchanged, step 1 action changes.
        mean3, _, cost3 = _dt_apply(nets, p["dt"], {**inp, "rtg": inp["rtg"].at[:, 1].add(3.0)})
        np.testing.assert_allclose(mean3[:, 0], mean[:, 0], rtol=1e-5, atol=1e-6)
        assert not np.allclose(mean3[:, 1], mean[:, 1])
        # The z prefix token conditions every step.
        mean4, _, cost4 = _dt_apply(nets, p["dt"], {**inp, "z": inp["z"] + 1.0})
        assert not np.any(np.isclose(mean4[:, 0], mean[:, 0])) and not np.any(np.isclose(cost4, cost))

    @pytest.mark.parametrize("z_prefix", [True, False])
    def test_masked_steps_never_attended(self, nets_params, z_prefix):
        nets, p = nets_params
        nets = dataclasses.replace(nets, dt=nets.dt.clone(z_prefix=z_prefix))
        inp = _dt_inputs(5)
        left = {**inp, "mask": jnp.array([[0, 0, 1, 1.0]] * B)}  # left padding: needs the key mask
        ref = _dt_apply(nets, p["dt"], left)
        garbage = {**left, "obs": left["obs"].at[:, :2].set(50.0), "rtg": left["rtg"].at[:, :2].set(-9.0)}
        out = _dt_apply(nets, p["dt"], garbage)
        chex.assert_tree_all_finite(out)  # without the prefix, padded queries have no key: uniform, not NaN
        for a, b in zip(ref, out):
            np.testing.assert_allclose(a[:, 2:], b[:, 2:], rtol=1e-5, atol=1e-6)

    def test_prompt_segment_prefix(self):
        """Prompt-CDT: the segment conditions every step; its padded steps are never attended; the window's
        causality is unchanged (step 0 does not see step 1)."""
        from copdt_jax.types import Prompts
        cfg = C.variant(tiny_cfg(), "prompt_cdt")
        nets = make_copdt_networks(cfg, N_ENV, OBS, ACT)
        p = jax.jit(lambda k: init_params(nets, k))(key(3))["dt"]
        ks = jax.random.split(jax.random.PRNGKey(9), 4)
        seg = Prompts(obs=jax.random.normal(ks[0], (B, K, OBS)), actions=jax.random.normal(ks[1], (B, K, ACT)),
                      rewards=jax.random.normal(ks[2], (B, K)), costs=jnp.ones((B, K)),
                      mask=jnp.array([[1, 1, 1, 0.0]] * B))
        inp = {**_dt_inputs(4), "z": seg}
        ref = _dt_apply(nets, p, inp)
        chex.assert_shape(ref[0], (B, K, ACT))
        padded = seg.replace(obs=seg.obs.at[:, 3].set(40.0), rewards=seg.rewards.at[:, 3].set(-7.0))
        for a, b in zip(ref, _dt_apply(nets, p, {**inp, "z": padded})):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
        moved = _dt_apply(nets, p, {**inp, "z": seg.replace(costs=jnp.zeros((B, K)))})[0]
        assert not np.any(np.isclose(moved[:, 0], ref[0][:, 0]))
        later = _dt_apply(nets, p, {**inp, "obs": inp["obs"].at[:, 1].add(2.0)})[0]
        np.testing.assert_allclose(later[:, 0], ref[0][:, 0], rtol=1e-5, atol=1e-6)
        with pytest.raises(ValueError, match="cprtg.mode 'fixed'"):
            tiny_cfg().replace(prompt=dataclasses.replace(tiny_cfg().prompt, mode="segment"))

    def test_dropout_and_attention_paths(self, nets_params):
        nets, params = nets_params
        p = params["dt"]
        inp = _dt_inputs(6)
        # rate 1e-7 keeps every unit: the einsum (training) path must equal dot_product_attention's
        # (deterministic outputs do not depend on the rate).
        nets_keep = dataclasses.replace(nets, dt=nets.dt.clone(dropout=1e-7))
        det = _dt_apply(nets, p, inp)
        train = _dt_apply(nets_keep, p, inp, deterministic=False, key=key(1))
        for a, b in zip(det, train):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
        o1 = _dt_apply(nets, p, inp, deterministic=False, key=key(1))[0]
        o2 = _dt_apply(nets, p, inp, deterministic=False, key=key(2))[0]
        assert not np.allclose(o1, o2) and not np.allclose(o1, det[0])
        with pytest.raises(Exception):  # no dropout key
            _dt_apply(nets, p, inp, deterministic=False)

    def test_bfloat16_compute_matches_float32(self, nets_params):
        """compute_dtype bfloat16: same parameters (float32), float32 outputs within bf16 rounding, finite grads;
        the blocks' matmuls really run in bfloat16 (the jaxpr has bf16 dot_generals)."""
        nets, p = nets_params
        nets16 = dataclasses.replace(nets, dt=nets.dt.clone(dtype="bfloat16"))
        inp = _dt_inputs(9)
        ref, out = _dt_apply(nets, p["dt"], inp), _dt_apply(nets16, p["dt"], inp)
        for a, b in zip(ref, out):
            assert b.dtype == jnp.float32
            np.testing.assert_allclose(b, a, rtol=5e-2, atol=5e-2)
        assert not all(np.array_equal(a, b) for a, b in zip(ref, out))
        jaxpr = str(jax.make_jaxpr(lambda q: nets16.dt.apply({"params": q}, *[inp[k] for k in (
            "ctg", "rtg", "obs", "actions", "timesteps", "mask", "z")], 1))(p["dt"]))
        assert "bf16" in jaxpr
        grads = jax.grad(lambda q: jnp.sum(_dt_apply(nets16, q, inp)[0] ** 2))(p["dt"])
        chex.assert_trees_all_equal_dtypes(grads, p["dt"])
        chex.assert_tree_all_finite(grads)
        with pytest.raises(ValueError, match="compute_dtype"):
            C.DTConfig(compute_dtype="float64")

    def test_log_std_clipping(self, nets_params):
        nets, p = nets_params
        inp = _dt_inputs(7)
        for shift, bound in [(1e3, 2.0), (-1e3, -5.0)]:
            q = jax.tree.map(lambda a: a, p["dt"])
            q["action_out"]["layer_1"]["bias"] = q["action_out"]["layer_1"]["bias"] + shift
            _, log_std, _ = _dt_apply(nets, q, inp)
            np.testing.assert_allclose(log_std, bound)
            c = jax.tree.map(lambda a: a, p["cprtg"])
            c["mlp"]["layer_1"]["bias"] = c["mlp"]["layer_1"]["bias"] + shift
            _, log_std = _cprtg_apply(nets, c, inp, 0)
            np.testing.assert_allclose(log_std, bound)


def test_cprtg_sees_only_its_history(nets_params):
    nets, p = nets_params
    assert nets.cprtg.hist_len == K - 1
    inp = _dt_inputs(8)
    f = lambda d: _cprtg_apply(nets, p["cprtg"], d, 1)[0]
    mean = f(inp)
    # R_t and a_t of step 2 are not inputs at step 2 (they are history for step 3).
    m2 = f({**inp, "rtg": inp["rtg"].at[:, 2].add(2.0), "actions": inp["actions"].at[:, 2].add(2.0)})
    np.testing.assert_allclose(m2[:, :3], mean[:, :3], rtol=1e-5, atol=1e-6)
    assert not np.allclose(m2[:, 3], mean[:, 3])
    # C_t and s_t of step 2 are.
    m3 = f({**inp, "ctg": inp["ctg"].at[:, 2].add(2.0)})
    np.testing.assert_allclose(m3[:, :2], mean[:, :2], rtol=1e-5, atol=1e-6)
    assert not np.allclose(m3[:, 2], mean[:, 2])
    # A masked history step is invisible.
    masked = {**inp, "mask": inp["mask"].at[:, 0].set(0.0)}
    m4 = f({**masked, "obs": masked["obs"].at[:, 0].set(9.0), "rtg": masked["rtg"].at[:, 0].set(9.0)})
    np.testing.assert_allclose(m4[:, 1:], f(masked)[:, 1:], rtol=1e-5, atol=1e-6)
    # Env id enters through the head and the one-hot.
    assert not np.allclose(mean, _cprtg_apply(nets, p["cprtg"], inp, 0)[0])
