"""Env-step throughput of the MJX safety tasks, printed as JSON lines (one per task and batch size).

    python benchmarks/env_throughput.py --tasks HopperVelocityV1 AntVelocityV1 --batch 1 256 4096 --steps 1000

Any name `envs.make` accepts works (velocity and navigation tasks, any alias); options pass as
`--option cost_threshold=2.4`, the solver settings too (`--option ls_iterations=10`; `--option
matmul_precision=none` for JAX's default matmuls, TF32 on recent GPUs; see envs.base.MjxEnv). Each
measurement wraps the task as training does (Brax's VmapWrapper + EpisodeWrapper + AutoResetWrapper, episode
length from the task's spec), jits a `lax.scan` of `--steps` env steps with uniform random actions, and reports
  {task, batch, steps, steps_per_s, compile_s, device, options (the non-default ones)}
steps_per_s = batch * steps / (wall time of one compiled call, best of --repeats); compile_s = trace +
XLA compile of the scan (plus reset). The persistent compile cache is off unless --compile-cache DIR.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time


def _parse_option(text: str):
    key, _, value = text.partition("=")
    for cast in (int, float):
        try:
            return key, cast(value)
        except ValueError:
            pass
    return key, {"true": True, "false": False, "none": None}.get(value.lower(), value)


def measure(task: str, batch: int, steps: int, repeats: int = 1, compile_only: bool = False, **options) -> dict:
    """Steps per second of `batch` parallel episodes of `task`, and the compile time (compile_only: no
    timed call; fills the persistent cache so that a later timed run on a quiet device skips compilation)."""
    import jax
    from brax.envs.wrappers import training as brax_training

    import envs

    spec = envs.spec(task)
    env = brax_training.wrap(envs.make(task, **options), episode_length=spec.episode_length)

    def unroll(state, key):
        def body(carry, unused_t):
            state, key = carry
            key, key_action = jax.random.split(key)
            action = jax.random.uniform(key_action, (batch, spec.action_size), minval=-1.0, maxval=1.0)
            return (env.step(state, action), key), None

        (state, _), _ = jax.lax.scan(body, (state, key), None, length=steps)
        return state

    key_reset, key_run = jax.random.split(jax.random.PRNGKey(0))
    t0 = time.perf_counter()
    reset = jax.jit(env.reset).lower(jax.random.split(key_reset, batch)).compile()
    state = reset(jax.random.split(key_reset, batch))
    run = jax.jit(unroll).lower(state, key_run).compile()
    compile_s = time.perf_counter() - t0
    if compile_only:
        return dict(task=spec.name, batch=batch, steps=steps, compile_s=round(compile_s, 2), options=options)

    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = run(state, key_run)
        jax.block_until_ready(out.obs)
        best = min(best, time.perf_counter() - t0)
    device = jax.devices()[0]
    return dict(task=spec.name, batch=batch, steps=steps, steps_per_s=round(batch * steps / best, 1),
                compile_s=round(compile_s, 2), device=f"{device.platform}:{device.device_kind}", options=options)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=["HopperVelocityV1"])
    p.add_argument("--batch", nargs="+", type=int, default=[1, 256])
    p.add_argument("--steps", type=int, default=100, help="env steps per compiled call")
    p.add_argument("--repeats", type=int, default=1, help="timed calls (best is reported)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE", help="task option, repeatable")
    p.add_argument("--compile-cache", default=None, metavar="DIR", help="use JAX's persistent compile cache")
    p.add_argument("--compile-only", action="store_true", help="compile (fill --compile-cache), do not time")
    args = p.parse_args(argv)

    with contextlib.redirect_stdout(sys.stderr):  # keep stdout JSON-only (mujoco.mjx prints on import)
        import jax

        import envs  # noqa: F401
    if args.compile_cache:
        jax.config.update("jax_compilation_cache_dir", args.compile_cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    options = dict(_parse_option(o) for o in args.option)
    for task in args.tasks:
        for batch in args.batch:
            print(json.dumps(measure(task, batch, args.steps, args.repeats, args.compile_only, **options)), flush=True)


if __name__ == "__main__":
    main()
