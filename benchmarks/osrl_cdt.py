"""OSRL's PyTorch CDT, timed at the same sizes as our DT benchmark (the side-by-side baseline).

Needs torch and the `osrl-lib` wheel (pip install --no-deps osrl-lib); OSRL imports loggers from `fsrl`,
which is not on PyPI, so this script registers a two-class stand-in for `fsrl.utils` before importing it
(the loggers are never used for timing). Prints one JSON line per measurement:
    python benchmarks/osrl_cdt.py --batch 64 --context 10 --embed 128
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import types


def _install_fsrl_shim() -> None:
    class _Logger:
        def __init__(self, *a, **k):
            pass

        def store(self, *a, **k):
            pass

        def __getattr__(self, name):
            return lambda *a, **k: None

    utils = types.ModuleType("fsrl.utils")
    utils.DummyLogger = utils.WandbLogger = _Logger
    sys.modules.setdefault("fsrl", types.ModuleType("fsrl"))
    sys.modules.setdefault("fsrl.utils", utils)


def _load_osrl_cdt():
    """Loads osrl/common/net.py and osrl/algorithms/cdt.py by file: OSRL's package __init__ files import its
    dataset and experiment utilities (scipy, yaml, wandb, ...), which CDT's model and trainer do not need."""
    import importlib.util
    import pathlib

    root = pathlib.Path(importlib.util.find_spec("osrl").origin).parent
    for pkg in ("osrl", "osrl.common", "osrl.algorithms"):
        mod = types.ModuleType(pkg)
        mod.__path__ = [str(root / pkg.partition(".")[2].replace(".", "/"))] if "." in pkg else [str(root)]
        sys.modules[pkg] = mod
    loaded = {}
    for name, rel in (("osrl.common.net", "common/net.py"), ("osrl.algorithms.cdt", "algorithms/cdt.py")):
        spec = importlib.util.spec_from_file_location(name, root / rel)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
        loaded[name] = module
    cdt = loaded["osrl.algorithms.cdt"]
    return cdt.CDT, cdt.CDTTrainer


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--context", type=int, default=20)
    p.add_argument("--embed", type=int, default=512)
    p.add_argument("--layers", type=int, default=3)
    p.add_argument("--heads", type=int, default=8)
    p.add_argument("--obs-dim", type=int, default=76)
    p.add_argument("--act-dim", type=int, default=2)
    p.add_argument("--updates", type=int, default=50)
    p.add_argument("--act-steps", type=int, default=200)
    p.add_argument("--threads", type=int, default=0, help="torch.set_num_threads (0: leave)")
    args = p.parse_args(argv)

    _install_fsrl_shim()
    import torch
    CDT, CDTTrainer = _load_osrl_cdt()

    if args.threads:
        torch.set_num_threads(args.threads)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    name = torch.cuda.get_device_name() if device == "cuda" else "cpu"
    model = CDT(args.obs_dim, args.act_dim, 1.0, seq_len=args.context, episode_len=1000, embedding_dim=args.embed,
                num_layers=args.layers, num_heads=args.heads, attention_dropout=0.1, residual_dropout=0.1,
                embedding_dropout=0.1, use_rew=True, use_cost=True, cost_transform=True, stochastic=True,
                init_temperature=0.1, target_entropy=-args.act_dim).to(device)
    trainer = CDTTrainer(model, env=None, learning_rate=1e-4, lr_warmup_steps=500, reward_scale=0.1,
                         loss_cost_weight=0.02, device=device)
    B, K = args.batch, args.context
    g = torch.Generator(device="cpu").manual_seed(0)
    rnd = lambda *s: torch.randn(*s, generator=g).to(device)
    batch = dict(states=rnd(B, K, args.obs_dim), actions=rnd(B, K, args.act_dim).clamp(-1, 1), returns=rnd(B, K),
                 costs_return=rnd(B, K), time_steps=torch.randint(0, 1000, (B, K), generator=g).to(device),
                 mask=torch.ones(B, K, device=device), episode_cost=rnd(B), costs=(rnd(B, K) > 0).float())

    def sync():
        if device == "cuda":
            torch.cuda.synchronize()

    for _ in range(3):
        trainer.train_one_step(**batch)
    sync()
    t0 = time.perf_counter()
    for _ in range(args.updates):
        trainer.train_one_step(**batch)
    sync()
    dt = (time.perf_counter() - t0) / args.updates
    print(json.dumps(dict(bench="osrl_cdt_update", device=name, batch=B, context=K, embed=args.embed,
                          layers=args.layers, heads=args.heads, ms_per_update=dt * 1e3, updates_per_s=1 / dt)))

    # Deployment step: one episode, the model's forward on the K-step context (OSRL's rollout does this per step).
    model.eval()
    one = {k: v[:1] for k, v in batch.items()}
    with torch.no_grad():
        for _ in range(3):
            model(one["states"], one["actions"], one["returns"], one["costs_return"], one["time_steps"])
        sync()
        t0 = time.perf_counter()
        for _ in range(args.act_steps):
            out = model(one["states"], one["actions"], one["returns"], one["costs_return"], one["time_steps"])
            out[0].mean[0, -1].cpu()
        sync()
    dt = (time.perf_counter() - t0) / args.act_steps
    print(json.dumps(dict(bench="osrl_cdt_act", device=name, context=K, embed=args.embed, ms_per_step=dt * 1e3)))


if __name__ == "__main__":
    main()
