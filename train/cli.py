"""The `copdt` command line: record datasets, inspect them, train CoPDT, evaluate, sweep beta_end, demo.

    copdt demo                                   # bundled data -> all stages (quick) -> eval 10/20/40/80
    copdt train --data data/bundled/*.hdf5 --out runs/mine --preset quick
    copdt eval runs/mine/model --budgets 10 20 40 80 --episodes 20 --seeds 0 1 2
    copdt sweep runs/mine/model --beta-ends 0.5 0.6 0.7 0.8 0.9
    copdt finetune runs/mine/model --data new_task.hdf5 --out runs/ft --method lora --rank 8   (transfer)
    copdt stats data/bundled/*.hdf5
    copdt behaviour --task HopperVelocityV1 --out-dir runs/behaviour/hopper     (PPO-Lagrangian)
    copdt record --task HopperVelocityV1 --snapshots runs/behaviour/hopper --out data/
    copdt regenerate --all --out data/           # the passing datasets, from data/behaviour/*/recording.json
    copdt bc-safe --data data/bundled --out runs/bc   (the BC-Safe baseline; copdt eval runs/bc/model)

JAX's persistent compilation cache is on by default (~/.cache/copdt-jax/xla, or $COPDT_JAX_CACHE;
--no-compile-cache turns it off).

Devices: train / eval / sweep / demo use every visible device (data-parallel training, episodes split over
the devices); --devices N takes the first N. Several hosts: start the same command in every process with
--coordinator HOST:PORT --num-processes N --process-id I (process 0 hosts the coordinator; the run
directory must be on a filesystem all hosts share). Errors in the input (unknown task, bad budget, invalid dataset, a
checkpoint of another configuration) print one line and exit with status 2; nothing is overwritten.
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import os
import pathlib
import sys
import time

DEFAULT_BUNDLE = pathlib.Path(__file__).resolve().parents[1] / "data" / "bundled"


def _enable_compile_cache(enabled: bool) -> None:
    import jax

    if not enabled:
        return
    path = os.environ.get("COPDT_JAX_CACHE", os.path.expanduser("~/.cache/copdt-jax/xla"))
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def _int_at_least(minimum: int, what: str):
    """argparse type: an integer >= minimum, else an error saying it must be `what`."""

    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{s!r} is not an integer") from None
        if v < minimum:
            raise argparse.ArgumentTypeError(f"{s!r} must be a {what}")
        return v

    return parse


_positive_int = _int_at_least(1, "positive integer")
_nonnegative_int = _int_at_least(0, "non-negative integer")


def _setup_devices(args):
    """jax.distributed.initialize (if asked for) before anything touches JAX devices, then the mesh."""
    from copdt_jax import sharding

    if sharding.initialize_distributed(args.coordinator, args.num_processes, args.process_id):
        import jax
        print(f"process {jax.process_index()} of {jax.process_count()}: {jax.local_device_count()} local device(s), "
              f"{jax.device_count()} in all")
    return sharding.make_mesh(args.devices)


def _mesh(args):
    """The device mesh of this command (set up by `main`; built here when a command is called directly)."""
    if getattr(args, "mesh", None) is None:
        args.mesh = _setup_devices(args)
    return args.mesh


def _is_primary() -> bool:
    import jax

    return jax.process_index() == 0


def _quantile_level(s: str) -> float:
    """A beta_end (Eq. 10): a quantile level in [0, 1] (`eval.evaluator.validate_beta_ends`)."""
    from eval.evaluator import validate_beta_ends
    try:
        return validate_beta_ends([s])[0]
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _positive_float(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r} is not a number") from None
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"{s!r} must be a positive number")
    return v


def _data_files(items) -> list[str]:
    files = []
    for item in items:
        p = pathlib.Path(item)
        if p.is_dir():
            found = sorted(glob.glob(str(p / "*.hdf5")))
            if not found:
                raise FileNotFoundError(f"{p} holds no .hdf5 dataset files")
            files += found
        elif p.exists():
            files.append(str(p))
        else:
            raise FileNotFoundError(f"dataset {p} does not exist")
    return files


def _config(args):
    from copdt_jax import config as config_lib

    cfg = config_lib.PRESETS[args.preset]()
    for v in args.variant or []:
        cfg = config_lib.variant(cfg, v)
    if getattr(args, "steps_scale", None):
        s = args.steps_scale
        r = dataclasses.replace
        cfg = cfg.replace(codec=r(cfg.codec, steps=max(1, int(cfg.codec.steps * s))),
                          prompt=r(cfg.prompt, steps=max(1, int(cfg.prompt.steps * s))),
                          dt=r(cfg.dt, steps=max(1, int(cfg.dt.steps * s))))
    cfg = config_lib.override(cfg, getattr(args, "set", None) or [])
    return cfg if args.seed is None else cfg.replace(seed=args.seed)


def cmd_train(args) -> int:
    from train.pipeline import train_copdt

    t0 = time.perf_counter()
    out = train_copdt(_config(args), _data_files(args.data), args.out, stages=args.stages or ("codecs", "prompt", "policy"),
                      resume=args.resume, checkpoint_every=args.checkpoint_every,
                      progress=not args.no_progress and _is_primary(), mesh=_mesh(args))
    print(f"model written to {out} ({time.perf_counter() - t0:.1f} s)")
    return 0


def cmd_finetune(args) -> int:
    from copdt_jax.lora import DEFAULT_TARGETS, LoRAConfig
    from train.finetune import finetune_copdt

    lora_cfg = LoRAConfig(rank=args.rank, alpha=args.alpha, targets=args.lora_targets or DEFAULT_TARGETS)
    files = _data_files([args.data])
    if len(files) != 1:
        raise ValueError(f"--data must be one dataset file (one new task), got {len(files)}: {files}")
    t0 = time.perf_counter()
    out = finetune_copdt(args.model, files[0], args.out, method=args.method, lora_cfg=lora_cfg, steps=args.steps,
                         learning_rate=args.lr, experts=None if args.experts == 0 else args.experts,
                         expert_budget=args.expert_budget, seed=args.seed, resume=args.resume,
                         checkpoint_every=args.checkpoint_every, progress=not args.no_progress and _is_primary(),
                         mesh=_mesh(args))
    print(f"model written to {out} ({time.perf_counter() - t0:.1f} s)")
    return 0


def _eval_options(args):
    from eval.evaluator import SETTINGS, EvalOptions

    budgets = args.budgets or SETTINGS[args.setting]["budgets"]
    return EvalOptions(budgets=tuple(budgets), episodes=args.episodes, seeds=tuple(args.seeds),
                       tasks=tuple(args.tasks) if args.tasks else None, beta_end=args.beta_end,
                       beta_start=args.beta_start, action=args.action,
                       num_rtg_samples=args.rtg_samples, rtg=args.rtg, max_parallel=args.max_parallel,
                       episode_length=args.episode_length, env_batching=args.env_batching)


def _evaluate_and_report(model_dir, args, out_dir) -> dict:
    from eval import report
    from eval.evaluator import evaluate
    from train.pipeline import load_model

    from train.bc_safe import is_bc_safe_model, load_bc_safe_model

    opts = _eval_options(args)
    t0 = time.perf_counter()
    if is_bc_safe_model(model_dir):  # the baseline: the same protocol, episodes and reports
        from eval.evaluator import evaluate_bc_safe
        model, label, action = load_bc_safe_model(model_dir), "BC-Safe", "mean"
        rows = evaluate_bc_safe(model, opts, mesh=_mesh(args))
    else:
        from copdt_jax.config import variant_label
        from eval.evaluator import deployed_config
        model = load_model(model_dir, mesh=_mesh(args))
        rows = evaluate(model, opts, mesh=_mesh(args))
        label = variant_label(deployed_config(model, opts))  # e.g. "W/o CP" for a CoPDT model under --rtg fixed
        action = model.config.deploy.action if opts.action is None else opts.action
    summary = report.summarize(rows)
    meta = dict(model=str(model_dir), setting=args.setting, options=dataclasses.asdict(opts),
                action_mode=action, eval_seconds=time.perf_counter() - t0, devices=int(_mesh(args).devices.size))
    if not _is_primary():  # process 0 writes the reports of a multi-process run
        return summary
    paths = report.write_reports(str(out_dir), rows, summary, {**meta, "variant": label}, title=label)
    print(report.markdown_table(summary, label))
    print(report.budget_table(summary))
    print(f"reports: {', '.join(paths.values())}")
    return summary


def cmd_eval(args) -> int:
    out = pathlib.Path(args.out or pathlib.Path(args.model).parent / "eval")
    _evaluate_and_report(args.model, args, out)
    return 0


def cmd_sweep(args) -> int:
    from eval import report
    from eval.evaluator import beta_sweep
    from train.pipeline import load_model

    model = load_model(args.model, mesh=_mesh(args))
    points = beta_sweep(model, args.beta_ends, _eval_options(args), mesh=_mesh(args))
    if not _is_primary():
        return 0
    out = pathlib.Path(args.out or pathlib.Path(args.model).parent / "eval")
    out.mkdir(parents=True, exist_ok=True)
    report.plot_beta_sweep(points, str(out / "beta_sweep.png"))
    report.atomic_write(str(out / "beta_sweep.json"), json.dumps(points, indent=2))
    print(json.dumps(points, indent=2))
    print(f"plot: {out / 'beta_sweep.png'}")
    return 0


def cmd_demo(args) -> int:
    from train.pipeline import train_copdt

    files = _data_files([args.data])
    out = pathlib.Path(args.out)
    t0 = time.perf_counter()
    model_dir = train_copdt(_config(args), files, out, resume=args.resume,
                            progress=not args.no_progress and _is_primary(), mesh=_mesh(args))
    t1 = time.perf_counter()
    summary = _evaluate_and_report(model_dir, args, out / "eval")
    t2 = time.perf_counter()
    if _is_primary():
        print(f"demo: training {t1 - t0:.0f} s, evaluation {t2 - t1:.0f} s, total {t2 - t0:.0f} s; "
              f"{summary['num_safe']}/{summary['num_tasks']} tasks safe")
    return 0


def _add_eval_args(p, episodes=20, seeds=(0, 1, 2), with_out=True):
    from eval.evaluator import ENV_BATCHING, RTG_SOURCES, SETTINGS

    p.add_argument("--setting", choices=sorted(SETTINGS), default="multi-constraint-multi-budget",
                   help="the paper's evaluation setting (its budgets); default multi-constraint-multi-budget")
    p.add_argument("--budgets", type=_positive_float, nargs="+", help="budgets (override the setting's)")
    p.add_argument("--episodes", type=int, default=episodes, help=f"episodes per (task, budget, seed) (default {episodes})")
    p.add_argument("--seeds", type=int, nargs="+", default=list(seeds), help="evaluation seeds")
    p.add_argument("--tasks", nargs="+", help="tasks to evaluate (default: all of the model's)")
    p.add_argument("--beta-end", type=_quantile_level, help="override beta_end of Eq. 10 (lower = more conservative)")
    p.add_argument("--beta-start", type=_quantile_level,
                   help="override beta_start of Eq. 10, the CPRTG quantile level until cost is incurred (lower = more "
                        "conservative from the first step; beta_end takes over as the budget is spent)")
    p.add_argument("--action", choices=("mean", "sample"), help="Gaussian mean (OSRL) or a sample (Algorithm 2)")
    p.add_argument("--rtg-samples", type=int, help="X, the number of q_phi samples per step")
    p.add_argument("--rtg", choices=RTG_SOURCES,
                   help="RTG tokens from q_phi's beta-quantile (cprtg, CoPDT) or CDT's hand-set targets, the best "
                        "return of the data within the budget (fixed: on a CoPDT model the W/o CP ablation without "
                        "retraining); default: the model's own")
    p.add_argument("--max-parallel", type=int, default=4096, help="episodes run at once (memory bound)")
    p.add_argument("--episode-length", type=int, help="cap on episode length (default: the task's time limit)")
    p.add_argument("--env-batching", choices=ENV_BATCHING, default="vmap",
                   help="vmap: the env step vectorised over episodes (default); sequential: one row after another "
                        "(a CPU workaround: jaxlib 0.10.x's batched Cholesky can hang small CPUs, see docs/tasks.md)")
    if with_out:
        p.add_argument("--out", help="report directory (default: <model>/../eval)")


def _add_train_args(p, preset="quick"):
    from copdt_jax import config as config_lib

    p.add_argument("--preset", choices=sorted(config_lib.PRESETS), default=preset, help=f"network/training sizes (default {preset})")
    p.add_argument("--variant", action="append",
                   help=f"paper variant switch (repeatable): {', '.join(config_lib.VARIANTS)}")
    p.add_argument("--seed", type=int, help="training seed (default: the preset's)")
    p.add_argument("--steps-scale", type=float, help="multiply every stage's update count (e.g. 0.1 for a smoke run)")
    p.add_argument("--set", action="append", metavar="SECTION.FIELD=VALUE",
                   help="override one config field (repeatable; after --preset, --variant and --steps-scale), e.g. "
                        "--set dt.batch_size=256 --set dt.optim.learning_rate=3e-4 --set codec.hidden=256,256; "
                        "sections: codec, prompt, cprtg, dt, deploy (copdt_jax/config.py)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoints")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _add_device_args(p):
    g = p.add_argument_group("devices", "data parallelism over a 1-D device mesh; several processes / hosts")
    g.add_argument("--devices", type=_positive_int, metavar="N", help="use the first N visible devices (default: all)")
    g.add_argument("--coordinator", metavar="HOST:PORT",
                   help="multi-process run: address of the coordinator (process 0), the same in every process")
    g.add_argument("--num-processes", type=_positive_int, metavar="N", help="multi-process run: number of processes")
    g.add_argument("--process-id", type=_nonnegative_int, metavar="I", help="multi-process run: this process, 0..N-1")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="copdt", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--no-compile-cache", action="store_true", help="do not use JAX's persistent compilation cache")
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train CoPDT (all stages, or some) on DSRL-format datasets")
    t.add_argument("--data", nargs="+", required=True, help="dataset files or directories of .hdf5 files")
    t.add_argument("--out", required=True, help="run directory (checkpoints, logs, model)")
    t.add_argument("--stages", nargs="+", choices=("codecs", "prompt", "policy"),
                   help="train only these stages (the others are taken from the run's checkpoints)")
    t.add_argument("--checkpoint-every", type=int, default=10, help="host calls between checkpoints (default 10)")
    _add_train_args(t)
    _add_device_args(t)
    t.set_defaults(func=cmd_train)

    f = sub.add_parser("finetune", help="transfer a trained model to a new task of its environments (FFT, LoRA, scratch)")
    f.add_argument("model", help="the pretrained model directory (<run>/model)")
    f.add_argument("--data", required=True, help="the new task's dataset file")
    f.add_argument("--out", required=True, help="run directory of the fine-tuning")
    f.add_argument("--method", choices=("fft", "lora", "scratch"), default="lora",
                   help="full fine-tuning, LoRA adapters, or all stages from scratch on the same data (default lora)")
    f.add_argument("--rank", type=_positive_int, default=8, help="LoRA rank r (default 8)")
    f.add_argument("--alpha", type=float, help="LoRA alpha (default 2r, as the paper)")
    f.add_argument("--lora-targets", metavar="REGEX", help="kernels to adapt (default: the DT's transformer and q_phi's MLP)")
    f.add_argument("--experts", type=_nonnegative_int, default=10,
                   help="train on the N best trajectories with cost <= --expert-budget (default 10; 0: all)")
    f.add_argument("--expert-budget", type=_positive_float, default=10.0, help="cost bound of the experts (default 10)")
    f.add_argument("--steps", type=_positive_int, help="policy-stage updates (default: the model's)")
    f.add_argument("--lr", type=_positive_float, help="learning rate (default: the model's)")
    f.add_argument("--seed", type=int, help="seed (default: the model's)")
    f.add_argument("--checkpoint-every", type=int, default=10, help="host calls between checkpoints (default 10)")
    f.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoints")
    f.add_argument("--no-progress", action="store_true", help="no progress bars")
    _add_device_args(f)
    f.set_defaults(func=cmd_finetune)

    e = sub.add_parser("eval", help="evaluate a trained model across budgets on the MJX tasks")
    e.add_argument("model", help="the model directory of a run (<run>/model)")
    _add_eval_args(e)
    _add_device_args(e)
    e.set_defaults(func=cmd_eval)

    s = sub.add_parser("sweep", help="beta_end sweep without retraining (paper Fig. 7)")
    s.add_argument("model")
    s.add_argument("--beta-ends", type=_quantile_level, nargs="+", default=[0.5, 0.6, 0.7, 0.8, 0.9],
                   help="beta_end values, evaluated together in one compiled rollout (default 0.5 ... 0.9)")
    _add_eval_args(s, episodes=5, seeds=(0,))
    _add_device_args(s)
    s.set_defaults(func=cmd_sweep)

    d = sub.add_parser("demo", help="bundled data -> all training stages (quick) -> evaluation over budgets 10/20/40/80")
    d.add_argument("--data", default=str(DEFAULT_BUNDLE), help=f"dataset directory (default {DEFAULT_BUNDLE})")
    d.add_argument("--out", default="runs/demo", help="run directory (default runs/demo)")
    _add_train_args(d)
    _add_eval_args(d, episodes=5, seeds=(0,), with_out=False)
    _add_device_args(d)
    d.set_defaults(func=cmd_demo)

    for name, (module, text) in PASSTHROUGH.items():
        # listed for `copdt --help`; main() hands their arguments to the module's own parser untouched
        x = sub.add_parser(name, help=text, add_help=False)
        x.set_defaults(func=None, module=module)
    return p


# subcommands whose arguments (options first included) go unparsed to `<module>.main(argv)`
PASSTHROUGH = {
    "stats": ("train.dataset_card", "dataset cards and the quality bar of DSRL files"),
    "record": ("train.record", "record a DSRL-format dataset from behaviour snapshots"),
    "behaviour": ("train.ppo_lagrangian", "train a PPO-Lagrangian behaviour agent"),
    "scripted": ("train.scripted", "record demo data with scripted behaviour policies"),
    "bundle": ("train.bundle", "cut a small demo subset from a recording, or record kept snapshots and cut"),
    "regenerate": ("train.regenerate", "re-record the datasets of kept runs from their recording recipes"),
    "bc-safe": ("train.bc_safe", "train the BC-Safe baseline (one cloned policy per task and budget); copdt eval takes it"),
}


def _split_passthrough(argv: list[str]) -> tuple[list[str], list[str]]:
    """(top-level argv up to and including a pass-through subcommand, that subcommand's own arguments).
    The top-level options are flags, so the first token that is not an option is the subcommand."""
    for i, token in enumerate(argv):
        if not token.startswith("-"):
            return (argv[:i + 1], argv[i + 1:]) if token in PASSTHROUGH else (argv, [])
    return argv, []


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    argv, module_argv = _split_passthrough(argv)
    args = parser.parse_args(argv)
    _enable_compile_cache(not args.no_compile_cache)
    from copdt_jax.checkpoint import CheckpointError
    from copdt_jax.dsrl_io import DatasetError
    from train.pipeline import TrainingDiverged
    from copdt_jax.sharding import DistributedInitError

    try:
        if args.func is None:
            import importlib
            return int(importlib.import_module(args.module).main(module_argv) or 0)
        args.mesh = _setup_devices(args)
        return args.func(args)
    except (DatasetError, CheckpointError, TrainingDiverged, DistributedInitError, FileExistsError,
            FileNotFoundError, KeyError, ValueError, TypeError) as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"copdt {args.command}: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
