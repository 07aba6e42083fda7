"""Eq. 10 at chosen CTGs (both forms) and the sample quantile against the analytic Gaussian quantile."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import norm

from copdt_jax.config import DeployConfig
from copdt_jax.cprtg import beta_schedule, gaussian_quantile_rtg, sample_quantile

CFG = DeployConfig(beta_start=0.99, beta_end=0.8)


@pytest.mark.parametrize("ctg, expected", [(40.0, 0.99), (20.0, 0.895), (10.0, 0.8475), (0.0, 0.8), (-5.0, 0.8), (60.0, 0.99)])
def test_linear_reading_of_eq10(ctg, expected):
    # beta_end + (beta_start - beta_end) * C_t / C_1, clipped; hand-computed with C_1 = 40.
    assert float(beta_schedule(ctg, 40.0, CFG)) == pytest.approx(expected, abs=1e-6)


@pytest.mark.parametrize("ctg", [40.0, 30.0, 10.0, 0.0])
def test_printed_eq10_is_beta_end_on_the_budget_range(ctg):
    cfg = DeployConfig(beta_start=0.99, beta_end=0.8, beta_form="printed")
    # min(0.99 + 0.19 * (C - 40) / 40, 0.8): at C = 40 the first term is 0.99 > 0.8, so 0.8 everywhere.
    assert float(beta_schedule(ctg, 40.0, cfg)) == pytest.approx(0.8, abs=1e-6)


def test_printed_eq10_below_beta_end_when_far_over_budget():
    cfg = DeployConfig(beta_start=0.99, beta_end=0.8, beta_form="printed")
    # C = -10: 0.99 + 0.19 * (-50 / 40) = 0.7525 < 0.8.
    assert float(beta_schedule(-10.0, 40.0, cfg)) == pytest.approx(0.7525, abs=1e-6)


def test_constant_form_and_zero_budget():
    assert float(beta_schedule(30.0, 40.0, DeployConfig(beta_form="constant", beta_end=0.7))) == pytest.approx(0.7)
    assert float(beta_schedule(0.0, 0.0, CFG)) == pytest.approx(0.8)


def test_sample_quantile_matches_numpy():
    x = np.random.default_rng(0).normal(size=(3, 101)).astype(np.float32)
    q = np.array([0.1, 0.5, 0.93], np.float32)
    ours = np.asarray(sample_quantile(jnp.asarray(x), jnp.asarray(q)))
    ref = np.array([np.quantile(x[i], q[i]) for i in range(3)])
    np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-6)


def test_sample_quantile_approaches_the_gaussian_quantile():
    mean, log_std, beta = jnp.float32(2.0), jnp.float32(np.log(0.5)), jnp.float32(0.9)
    analytic = 2.0 + 0.5 * norm.ppf(0.9)
    errors = []
    for x in (10, 100, 10_000):
        keys = jax.random.split(jax.random.PRNGKey(1), 200)
        draws = jax.vmap(lambda k: gaussian_quantile_rtg(k, mean, log_std, beta, x))(keys)
        errors.append(float(jnp.sqrt(jnp.mean((draws - analytic) ** 2))))
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 0.012  # ~ sqrt(q(1-q)/X) / pdf * sigma = 0.0086 at X = 10,000


@pytest.mark.parametrize("form", ["linear", "printed", "constant"])
def test_traced_beta_end_equals_the_configured_one(form):
    # One compiled schedule with beta_end as an argument gives, for each beta_end, what a config holding that
    # beta_end gives (the beta sweep compiles once); hand values: linear at C = 20 of 40, 0.5 + 0.49 / 2.
    ctg = jnp.array([60.0, 40.0, 20.0, 0.0, -10.0])
    traced = jax.jit(lambda b: beta_schedule(ctg, 40.0, DeployConfig(beta_start=0.99, beta_form=form), b))
    for b in (0.5, 0.8, 0.95):
        expected = beta_schedule(ctg, 40.0, DeployConfig(beta_start=0.99, beta_end=b, beta_form=form))
        np.testing.assert_allclose(traced(jnp.float32(b)), expected, rtol=0, atol=1e-7)
    assert traced._cache_size() == 1
    if form == "linear":
        assert float(traced(jnp.float32(0.5))[2]) == pytest.approx(0.745, abs=1e-6)
    assert float(beta_schedule(5.0, 0.0, CFG, jnp.float32(0.6))) == pytest.approx(0.6)  # C_1 <= 0: beta_end
