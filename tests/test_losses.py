"""Tests of copdt_jax.losses against hand-computed values (Eq. 3, 4, 6, 8/29, 12, 30)."""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from copdt_jax import losses as L
from copdt_jax.networks import make_copdt_networks, prompt_encoding
from copdt_jax.types import Prompts, TaskBatch, Transitions, Windows

from tiny_copdt import ACT, K, N_ENV, OBS, tiny, tiny_cfg

LOG_2PI = math.log(2 * math.pi)
OBS_MASK = np.array([[1, 1, 1, 0, 0], [1, 1, 1, 1, 1]], np.float32)  # env 0 has 3 real obs columns
ACT_MASK = np.array([[1, 1, 0], [1, 1, 1]], np.float32)  # env 0 has 2 real action columns


def _rng(seed):
    return np.random.default_rng(seed)


def _f32(rng, *shape):
    return rng.normal(size=shape).astype(np.float32)


def _pad(x, mask_row):
    """Zero-pads like the dataset does (padded columns 0)."""
    return x * mask_row


def _prompts(env, p=2, length=5, seed=1):
    r = _rng(seed)
    return Prompts(obs=_pad(_f32(r, p, length, OBS), OBS_MASK[env]),
                   actions=_pad(_f32(r, p, length, ACT), ACT_MASK[env]), rewards=_f32(r, p, length),
                   costs=np.tile(np.arange(length) % 3 == 1, (p, 1)).astype(np.float32),  # safe and unsafe steps
                   mask=np.ones((p, length), np.float32))


def _transitions(env, b=4, seed=2):
    r = _rng(seed)
    return Transitions(obs=_pad(_f32(r, b, OBS), OBS_MASK[env]), actions=_pad(_f32(r, b, ACT), ACT_MASK[env]),
                       next_obs=_pad(_f32(r, b, OBS), OBS_MASK[env]), rewards=_f32(r, b),
                       costs=(r.random(b) < 0.5).astype(np.float32))


def _windows(env, b=3, mask=None, seed=3):
    r = _rng(seed)
    mask = np.ones((b, K), np.float32) if mask is None else mask
    return Windows(obs=_pad(_f32(r, b, K, OBS), OBS_MASK[env]), actions=_pad(_f32(r, b, K, ACT), ACT_MASK[env]),
                   rewards=_f32(r, b, K), costs=(r.random((b, K)) < 0.3).astype(np.float32),
                   rtg=10 * r.random((b, K)).astype(np.float32), ctg=20 * r.random((b, K)).astype(np.float32),
                   timesteps=np.tile(np.arange(K, dtype=np.int32), (b, 1)), mask=mask)


def _task_batch(env, **payload):
    return TaskBatch(task=jnp.int32(env), env=jnp.int32(env), reward_scale=jnp.float32(0.1), **payload)


def _frozen(p):
    return {"codecs": p["codecs"], "prompt_encoder": p["prompt_encoder"]}


def _garbage_padding(x, mask_row):
    return x + (1.0 - mask_row) * 7.0


def test_gaussian_helpers_hand_values():
    x, mean, log_std = jnp.array([1.0, 2.0]), jnp.zeros(2), jnp.array([0.0, math.log(2.0)])
    np.testing.assert_allclose(L.gaussian_log_prob(x, mean, log_std), -1.0 - math.log(2) - LOG_2PI, rtol=1e-6)
    np.testing.assert_allclose(L.gaussian_log_prob(x, mean, log_std, jnp.array([1.0, 0.0])), -0.5 - 0.5 * LOG_2PI,
                               rtol=1e-6)
    np.testing.assert_allclose(L.gaussian_entropy(log_std), LOG_2PI + 1 + math.log(2), rtol=1e-6)
    np.testing.assert_allclose(L.gaussian_entropy(log_std, jnp.array([1.0, 0.0])), 1.4189385, rtol=1e-6)
    np.testing.assert_allclose(L.masked_mse(jnp.ones((2, 2)), jnp.array([[0.0, 3.0], [1.0, 1.0]]),
                                            jnp.array([1.0, 0.0]), jnp.array([1.0, 0.0])), 1.0)


class TestCodecLoss:
    def test_matches_reference_and_ignores_padding(self):
        nets, p = tiny()
        loss_fn = jax.jit(functools.partial(L.codec_loss, networks=nets, obs_mask=OBS_MASK, act_mask=ACT_MASK))
        tr = _transitions(0)
        loss, m = loss_fn(p["codecs"], _task_batch(0, transitions=tr), None)
        cp = {"params": p["codecs"]}
        es = nets.codecs.apply(cp, tr.obs, 0, method="encode_state")
        es2 = nets.codecs.apply(cp, tr.next_obs, 0, method="encode_state")
        ea = nets.codecs.apply(cp, tr.actions, 0, method="encode_action")
        s_rec = np.asarray(nets.codecs.apply(cp, es, 0, method="decode_state"))[:, :3]
        a_rec = np.asarray(nets.codecs.apply(cp, ea, 0, method="decode_action"))[:, :2]
        g = np.asarray(nets.codecs.apply(cp, es, es2, 0, method="inverse_dynamics"))
        np.testing.assert_allclose(m["action_recon"], np.mean((a_rec - tr.actions[:, :2]) ** 2), rtol=1e-5)
        np.testing.assert_allclose(m["state_recon"], np.mean((s_rec - tr.obs[:, :3]) ** 2), rtol=1e-5)
        np.testing.assert_allclose(m["inverse_dynamics"], np.mean((g - np.asarray(ea)) ** 2), rtol=1e-5)
        np.testing.assert_allclose(loss, m["action_recon"] + m["state_recon"] + m["inverse_dynamics"], rtol=1e-6)
        # Garbage in padded columns changes nothing.
        dirty = Transitions(_garbage_padding(tr.obs, OBS_MASK[0]), _garbage_padding(tr.actions, ACT_MASK[0]),
                            _garbage_padding(tr.next_obs, OBS_MASK[0]), tr.rewards, tr.costs)
        np.testing.assert_allclose(loss_fn(p["codecs"], _task_batch(0, transitions=dirty), None)[0], loss, rtol=1e-6)

    def test_action_encoder_is_trained_by_eq3_only(self):
        nets, p = tiny()
        batch = _task_batch(1, transitions=_transitions(1))
        f = functools.partial(L.codec_loss, networks=nets, obs_mask=OBS_MASK, act_mask=ACT_MASK)
        g_total = jax.jit(jax.grad(lambda q: f(q, batch, None)[0]))(p["codecs"])
        g_eq3 = jax.jit(jax.grad(lambda q: f(q, batch, None)[1]["action_recon"]))(p["codecs"])
        for name in ("e_a", "d_a"):
            jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-8),
                         g_total[name], g_eq3[name])
        for name in ("e_s", "d_s", "g"):
            assert float(jnp.abs(g_total[name]["layer_0"]["kernel"][1]).sum()) > 0
            assert not np.any(g_eq3[name]["layer_0"]["kernel"])
        assert not np.any(g_total["e_s"]["layer_0"]["kernel"][0])  # env 0's slice gets nothing from env 1


def test_prompt_loss_matches_reference():
    nets, p = tiny()
    env, tr, pr = 0, _transitions(0, b=4), _prompts(0, p=2)
    params = {"prompt_encoder": p["prompt_encoder"], "prompt_decoders": p["prompt_decoders"]}
    f = functools.partial(L.prompt_loss, networks=nets, obs_mask=OBS_MASK, act_mask=ACT_MASK)
    batch = _task_batch(env, transitions=tr, prompts=pr)
    loss, m = jax.jit(f)(params, batch, None, frozen={"codecs": p["codecs"]})
    cp = {"params": p["codecs"]}
    enc = lambda x, method: nets.codecs.apply(cp, x, env, method=method)
    z = nets.prompt_encoder.apply({"params": p["prompt_encoder"]}, enc(pr.obs, "encode_state"),
                                  enc(pr.actions, "encode_action"), pr.rewards, pr.costs, pr.mask)  # [2, z]
    z_b = np.asarray(z)[[0, 1, 0, 1]]  # round-robin
    s2, r, c = nets.prompt_decoders.apply({"params": p["prompt_decoders"]}, enc(tr.obs, "encode_state"),
                                          enc(tr.actions, "encode_action"), z_b)
    want_s = np.mean((np.asarray(s2) - np.asarray(enc(tr.next_obs, "encode_state"))) ** 2)
    np.testing.assert_allclose(m["state_mse"], want_s, rtol=1e-5)
    np.testing.assert_allclose(m["reward_mse"], np.mean((np.asarray(r) - tr.rewards) ** 2), rtol=1e-5)
    np.testing.assert_allclose(m["cost_mse"], np.mean((np.asarray(c) - tr.costs) ** 2), rtol=1e-5)
    np.testing.assert_allclose(loss, want_s + m["reward_mse"] + m["cost_mse"], rtol=1e-5)
    # Eq. 6 trains p_e (both sub-encoders here) and the decoders.
    g = jax.jit(jax.grad(lambda q: f(q, _task_batch(env, transitions=tr, prompts=pr), None,
                                     frozen={"codecs": p["codecs"]})[0]))(params)
    for sub in (g["prompt_encoder"]["p_s"], g["prompt_encoder"]["p_u"], g["prompt_decoders"]["f_c"]):
        assert float(jnp.abs(sub["layer_0"]["kernel"]).sum()) > 0


def _constant_head(tree, path, bias_row, env, n_out):
    """Copy of a params tree whose final layer at `path` outputs `bias_row` for env (kernel zeroed)."""
    tree = jax.tree.map(lambda a: a, tree)
    node = functools.reduce(lambda t, k: t[k], path, tree)
    if node["kernel"].ndim == 3:  # EnvDense
        node["kernel"] = jnp.zeros_like(node["kernel"])
        node["bias"] = node["bias"].at[env].set(jnp.asarray(bias_row, jnp.float32)[:n_out])
    else:
        node["kernel"] = jnp.zeros_like(node["kernel"])
        node["bias"] = jnp.asarray(bias_row, jnp.float32)[:n_out]
    return tree


@pytest.mark.parametrize("mode", ["gaussian", "deterministic"])
def test_cprtg_nll_hand_value(mode):
    nets0, p = tiny()
    nets = dataclasses.replace(nets0, cprtg=nets0.cprtg.clone(mode=mode))
    mask = np.array([[1, 1, 1, 1], [1, 1, 0, 0], [1, 1, 1, 0]], np.float32)
    w = _windows(1, mask=mask)
    q = _constant_head(p["cprtg"], ("mlp", "layer_1"), [0.4, math.log(0.5)], 1, 2)  # mean 0.4, std 0.5
    f = jax.jit(functools.partial(L.cprtg_nll, networks=nets, cost_scale=0.01))
    loss, m = f(q, _task_batch(1, windows=w, prompts=_prompts(1)), None, frozen=_frozen(p))
    target = w.rtg * 0.1  # reward_scale
    nll = 0.5 * ((target - 0.4) / 0.5) ** 2 + math.log(0.5) + 0.5 * LOG_2PI
    want_nll, want_mse = (nll * mask).sum() / mask.sum(), (((target - 0.4) ** 2) * mask).sum() / mask.sum()
    np.testing.assert_allclose(m["cprtg_nll"], want_nll, rtol=1e-5)
    np.testing.assert_allclose(m["cprtg_mse"], want_mse, rtol=1e-5)
    np.testing.assert_allclose(loss, want_nll if mode == "gaussian" else want_mse, rtol=1e-5)


def test_cprtg_vmap_over_tasks_equals_per_task_calls():
    nets, p = tiny()
    f = functools.partial(L.cprtg_nll, networks=nets, obs_mask=OBS_MASK, act_mask=ACT_MASK)
    batches = [_task_batch(e, windows=_windows(e), prompts=_prompts(e)) for e in (0, 1)]
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *batches)
    vm = jax.jit(jax.vmap(lambda b: f(p["cprtg"], b, None, frozen=_frozen(p))[0]))(stacked)
    single = jax.jit(lambda b: f(p["cprtg"], b, None, frozen=_frozen(p))[0])
    np.testing.assert_allclose(vm, [single(b) for b in batches], rtol=1e-5)
    # A precomputed z (policy stage, p_e frozen) is used instead of the prompts: same loss when it matches.
    b0 = batches[0]
    z = prompt_encoding(nets, p["codecs"], p["prompt_encoder"], b0.prompts, 0, OBS_MASK[0], ACT_MASK[0])
    with_z = b0.replace(prompts=None, z=z[np.arange(3) % 2])
    np.testing.assert_allclose(single(with_z), vm[0], rtol=1e-5)
    assert not np.isclose(single(with_z.replace(z=with_z.z + 1.0)), vm[0])


class TestDTLoss:
    MEAN, LOG_STD, COST = [0.5, -0.5, 9.0], [0.0, math.log(2.0), 1.0], 0.3

    def _hand_value(self, w, env, lambda_h, lambda_c):
        am = ACT_MASK[env]
        a, mean, log_std = w.actions, np.array(self.MEAN), np.array(self.LOG_STD)
        nll = ((0.5 * ((a - mean) / np.exp(log_std)) ** 2 + log_std + 0.5 * LOG_2PI) * am).sum(-1)
        ent = ((0.5 * (LOG_2PI + 1) + log_std) * am).sum()
        cost = (self.COST - w.costs) ** 2
        mmean = lambda x: (x * w.mask).sum() / w.mask.sum()
        return mmean(nll), ent, mmean(cost), mmean(nll) - lambda_h * ent + lambda_c * mmean(cost)

    @pytest.mark.parametrize("prompt_mode", ["prioritized", "none"])
    def test_hand_value_and_padding(self, prompt_mode):
        nets0, p = tiny()
        nets = make_copdt_networks(tiny_cfg(prompt_mode=prompt_mode), N_ENV, OBS, ACT)
        env = 0
        q = _constant_head(p["dt"], ("action_out", "layer_1"), self.MEAN + self.LOG_STD, env, 2 * ACT)
        q = _constant_head(q, ("cost_head",), [self.COST], env, 1)
        mask = np.array([[1, 1, 1, 1], [1, 1, 0, 0], [1, 0, 0, 0]], np.float32)
        w = _windows(env, mask=mask)
        f = jax.jit(functools.partial(L.dt_loss, networks=nets, lambda_h=0.1, lambda_c=0.02, obs_mask=OBS_MASK,
                                      act_mask=ACT_MASK, deterministic=True))
        prompts = _prompts(env) if prompt_mode != "none" else None
        loss, m = f(q, _task_batch(env, windows=w, prompts=prompts), None, frozen=_frozen(p))
        nll, ent, cost, want = self._hand_value(w, env, 0.1, 0.02)
        np.testing.assert_allclose([m["nll"], m["entropy"], m["cost_mse"], loss], [nll, ent, cost, want], rtol=1e-5)
        # With the real (non-constant) head: padded columns and masked (right-padded) steps change nothing.
        loss_real = f(p["dt"], _task_batch(env, windows=w, prompts=prompts), None, frozen=_frozen(p))[0]
        dirty = dataclasses.replace(
            w, obs=_garbage_padding(w.obs, OBS_MASK[env]), actions=_garbage_padding(w.actions, ACT_MASK[env]),
            rtg=np.where(mask > 0, w.rtg, 1e3), costs=np.where(mask > 0, w.costs, 1.0))
        loss_dirty = f(p["dt"], _task_batch(env, windows=dirty, prompts=prompts), None, frozen=_frozen(p))[0]
        np.testing.assert_allclose(loss_dirty, loss_real, rtol=1e-5)

    def test_tiny_dt_overfits_fixed_batch(self):
        nets0, p = tiny()
        nets = dataclasses.replace(nets0, dt=nets0.dt.clone(dropout=0.0))
        w = _windows(1, b=8)
        w = dataclasses.replace(w, actions=np.tanh(w.actions))
        batch = _task_batch(1, windows=w, prompts=_prompts(1))
        f = functools.partial(L.dt_loss, networks=nets, frozen=_frozen(p), deterministic=True)
        opt = optax.adam(optax.cosine_decay_schedule(5e-3, 400))

        @jax.jit
        def train(params):
            def step(carry, _):
                params, opt_state = carry
                (_, m), g = jax.value_and_grad(f, has_aux=True)(params, batch, None)
                updates, opt_state = opt.update(g, opt_state)
                return (optax.apply_updates(params, updates), opt_state), (m["dt_loss"], m["action_mse"])
            (params, _), curves = jax.lax.scan(step, (params, opt.init(params)), None, length=400)
            return params, curves

        # Eq. 12 learns the std too (the mean's gradient is scaled by 1 / sigma^2), so the NLL falls much
        # faster than the action MSE; both must fall.
        _, (loss, mse) = train(p["dt"])
        assert loss[0] > 3.0 and loss[-1] < -1.0, (loss[0], loss[-1])
        assert mse[-1] < 0.6 * mse[0], (mse[0], mse[-1])


def test_environment_identification():
    nets, p = tiny()
    tr = _transitions(1, b=6)
    mask = np.array([1, 1, 1, 1, 1, 0], np.float32)
    ident = jax.jit(functools.partial(L.environment_identification_errors, networks=nets))
    errors = ident(p["codecs"], obs=tr.obs, actions=tr.actions, next_obs=tr.next_obs, mask=mask)
    # Eq. 30 = the three codec errors of each env's codecs (codec_loss on the valid steps).
    valid = Transitions(*(np.asarray(x)[:5] for x in (tr.obs, tr.actions, tr.next_obs, tr.rewards, tr.costs)))
    loss_fn = jax.jit(functools.partial(L.codec_loss, networks=nets))
    want = [loss_fn(p["codecs"], _task_batch(e, transitions=valid), None)[0] for e in range(N_ENV)]
    np.testing.assert_allclose(errors, want, rtol=1e-5)
    # Env 1 = env 0's codecs with a biased state decoder: the argmin picks env 0.
    c = jax.tree.map(lambda a: a.at[1].set(a[0]), p["codecs"])
    c["d_s"]["layer_1"]["bias"] = c["d_s"]["layer_1"]["bias"].at[1].add(3.0)
    errors = ident(c, obs=tr.obs, actions=tr.actions, next_obs=tr.next_obs, mask=mask)
    assert int(jnp.argmin(errors)) == 0 and errors[1] > errors[0] + 1.0
    cand = L.candidates_by_width(OBS_MASK, ACT_MASK, 5, 3)
    np.testing.assert_array_equal(cand, [False, True])
    errors = ident(c, obs=tr.obs, actions=tr.actions, next_obs=tr.next_obs, mask=mask, candidates=cand)
    assert np.isinf(errors[0]) and int(jnp.argmin(errors)) == 1
