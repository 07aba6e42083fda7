"""Static configuration of CoPDT: frozen dataclasses, presets and the paper's variants as switches.

Sizes follow the paper's Table 3 (`paper()` preset); `small()` is a CPU-sized preset with the same
structure. Everything here is hashable, so configs can be closed over by jitted functions or passed as
static arguments. Variants (Table 11 ablations and DT baselines) are switches on the one code path:

| variant      | switch                                                  |
|--------------|---------------------------------------------------------|
| CoPDT        | defaults                                                |
| W/o PE       | prompt.mode = "none"                                    |
| Simp PE      | prompt.mode = "simple"                                  |
| W/o CP       | cprtg.mode = "fixed" (hand-set target return per task)   |
| Det CP       | cprtg.mode = "deterministic" (q_phi predicts a mean)    |
| W/o CD       | deploy.beta_form = "constant" (beta_t = beta_end)      |
| Small DT     | dt = DTConfig.small()                                   |
| MTCDT        | prompt.mode = "none", cprtg.mode = "fixed"              |
| Prompt-CDT   | prompt.mode = "segment", cprtg.mode = "fixed"           |
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Literal, Sequence


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """AdamW with linear warmup and global-norm clipping (OSRL's CDT defaults)."""

    learning_rate: float = 1e-4
    weight_decay: float = 1e-4
    b1: float = 0.9
    b2: float = 0.999
    warmup_steps: int = 500
    grad_clip: float = 0.25


@dataclasses.dataclass(frozen=True)
class CodecConfig:
    """Environment-specific state/action codecs and inverse dynamics (Eq. 3, Eq. 4)."""

    state_dim: int = 32
    action_dim: int = 2
    hidden: tuple[int, ...] = (128, 128, 128)
    steps: int = 100_000
    batch_size: int = 2048  # per environment
    optim: OptimConfig = OptimConfig(grad_clip=1.0)


@dataclasses.dataclass(frozen=True)
class PromptConfig:
    """Constraint prioritized prompt encoder p_e = (p_s, p_u) and decoders f_s, f_r, f_c (Eq. 5, Eq. 6).

    mode: "prioritized" (CoPDT, Eq. 5), "simple" (one MLP over (s, a, r, c): Simp PE), "none" (z = 0: W/o PE),
    "segment" (Prompt-CDT: no encoder; the DT reads the first K = dt.context_len steps of tau* as prefix
    tokens; needs cprtg.mode "fixed", since q_phi conditions on a z).
    prompt_len: steps of tau* fed to p_e (a window of that length; the whole trajectory if it is shorter).
    """

    mode: Literal["prioritized", "simple", "none", "segment"] = "prioritized"
    z_dim: int = 16
    encoder_hidden: tuple[int, ...] = (256, 256, 256)
    decoder_hidden: tuple[int, ...] = (128, 128)
    prompt_len: int = 1000
    prompts_per_task: int = 16  # distinct tau* per task in one batch; batch items share them round-robin
    steps: int = 100_000
    batch_size: int = 2048  # per task
    optim: OptimConfig = OptimConfig(grad_clip=1.0)

    def __post_init__(self):
        if self.mode not in ("prioritized", "simple", "none", "segment"):
            raise ValueError(f"prompt.mode must be prioritized, simple, none or segment, got {self.mode!r}")

    @property
    def has_encoder(self) -> bool:
        """Whether p_e exists (and the prompt stage trains it)."""
        return self.mode in ("prioritized", "simple")


@dataclasses.dataclass(frozen=True)
class CPRTGConfig:
    """CPRTG generator q_phi (Eq. 7, Eq. 8 / Eq. 29).

    mode: "gaussian" (CoPDT), "deterministic" (Det CP: the mean is used as the RTG, trained by MSE),
    "fixed" (W/o CP / CDT: a hand-set initial target return, decreased by rewards as OSRL does).
    """

    mode: Literal["gaussian", "deterministic", "fixed"] = "gaussian"
    state_head_dim: int = 64
    state_head_hidden: tuple[int, ...] = (128, 128, 128)
    hidden: tuple[int, ...] = (1024, 256, 128)
    min_log_std: float = -5.0
    max_log_std: float = 2.0


@dataclasses.dataclass(frozen=True)
class DTConfig:
    """DT policy pi_theta (Eq. 11, Eq. 12) and its training (trained jointly with q_phi, Algorithm 1)."""

    embed_dim: int = 512
    num_layers: int = 3
    num_heads: int = 8
    context_len: int = 20  # K
    state_head_dim: int = 64
    state_head_hidden: tuple[int, ...] = (128, 128, 128)
    action_head_dim: int = 32
    action_head_hidden: tuple[int, ...] = (128, 128, 128)
    action_out_hidden: tuple[int, ...] = (128, 128, 128)
    dropout: float = 0.1
    max_timestep: int = 1000
    min_log_std: float = -5.0
    max_log_std: float = 2.0
    lambda_h: float = 0.1
    lambda_c: float = 0.02
    cost_scale: float = 0.01  # CTG token = CTG * cost_scale
    compute_dtype: str = "float32"  # "bfloat16": the blocks' matmuls in bf16 (accelerators), params float32
    # Which trajectories the windows come from: "cost" = OSRL CDT's cost_sample, p ∝ max(0, limit - cost
    # return) (the paper is silent, so CDT's default is kept); "uniform" = every trajectory alike.
    traj_sampling: Literal["cost", "uniform"] = "cost"
    cost_sample_limit: float = 70.0
    steps: int = 200_000
    batch_size: int = 1024  # per task
    optim: OptimConfig = OptimConfig()

    def __post_init__(self):
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"dt.compute_dtype must be 'float32' or 'bfloat16', got {self.compute_dtype!r}")
        if self.traj_sampling not in ("cost", "uniform"):
            raise ValueError(f"dt.traj_sampling must be 'cost' or 'uniform', got {self.traj_sampling!r}")
        if not self.cost_sample_limit > 0:
            raise ValueError(f"dt.cost_sample_limit must be positive, got {self.cost_sample_limit!r}")

    @classmethod
    def small(cls, **overrides) -> "DTConfig":
        """The "Small DT" ablation / CPU preset: embedding 128, 2 layers, 4 heads, K 10."""
        base = dict(embed_dim=128, num_layers=2, num_heads=4, context_len=10,
                    state_head_hidden=(64,), action_head_hidden=(64,), action_out_hidden=(64,))
        return cls(**{**base, **overrides})


@dataclasses.dataclass(frozen=True)
class DeployConfig:
    """Algorithm 2 hyper-parameters.

    beta_form: "linear" (our reading of Eq. 10: beta falls linearly from beta_start at C_t = C_1 to beta_end
    at C_t = 0, clipped to [beta_end, beta_start]), "printed" (Eq. 10 as printed), "constant" (W/o CD).
    action: "mean" (OSRL's rollout) or "sample" (Algorithm 2) from the Gaussian head.
    clip_rtg_to_support: clip the generated RTG token to the dataset's RTG-token range at the current
    timestep (stored in the model; keeps q_phi's autoregressive tokens in the data's support).
    """

    num_rtg_samples: int = 1000  # X
    beta_start: float = 0.99
    beta_end: float = 0.8
    beta_form: Literal["linear", "printed", "constant"] = "linear"
    action: Literal["mean", "sample"] = "mean"
    clip_rtg_to_support: bool = True  # clip the CPRTG token to the data's RTG range at t (policy.py)


@dataclasses.dataclass(frozen=True)
class CoPDTConfig:
    codec: CodecConfig = CodecConfig()
    prompt: PromptConfig = PromptConfig()
    cprtg: CPRTGConfig = CPRTGConfig()
    dt: DTConfig = DTConfig()
    deploy: DeployConfig = DeployConfig()
    updates_per_call: int = 100  # updates run inside one jitted lax.scan
    seed: int = 0

    def __post_init__(self):
        if self.prompt.mode == "segment":
            if self.cprtg.mode != "fixed":
                raise ValueError("prompt.mode 'segment' (Prompt-CDT) needs cprtg.mode 'fixed': q_phi conditions on z")
            if self.prompt.prompt_len < self.dt.context_len:
                raise ValueError(f"prompt.mode 'segment' needs prompt.prompt_len >= dt.context_len "
                                 f"({self.prompt.prompt_len} < {self.dt.context_len})")

    def replace(self, **changes) -> "CoPDTConfig":
        return dataclasses.replace(self, **changes)


def paper() -> CoPDTConfig:
    """Table 3 of the paper."""
    return CoPDTConfig()


def small() -> CoPDTConfig:
    """A CPU-sized preset ("quick"): same structure, small networks, short training (the README's demo
    trains all stages on four bundled tasks in a few minutes on two CPU cores)."""
    return CoPDTConfig(
        codec=CodecConfig(hidden=(64, 64), steps=1000, batch_size=256),
        prompt=PromptConfig(encoder_hidden=(64, 64), decoder_hidden=(64,), prompt_len=200,
                            prompts_per_task=4, steps=1000, batch_size=64),
        cprtg=CPRTGConfig(state_head_dim=32, state_head_hidden=(64,), hidden=(256, 128)),
        dt=DTConfig.small(steps=3000, batch_size=16, embed_dim=64,
                          optim=OptimConfig(learning_rate=1e-3, warmup_steps=100)),
        deploy=DeployConfig(num_rtg_samples=256),
        updates_per_call=100,
    )


PRESETS = {"paper": paper, "quick": small, "small": small}


_r = dataclasses.replace
VARIANTS = {  # name -> the switch it sets (module docstring's table)
    "copdt": lambda c: c,
    "wo_pe": lambda c: _r(c, prompt=_r(c.prompt, mode="none")),
    "simp_pe": lambda c: _r(c, prompt=_r(c.prompt, mode="simple")),
    "wo_cp": lambda c: _r(c, cprtg=_r(c.cprtg, mode="fixed")),
    "det_cp": lambda c: _r(c, cprtg=_r(c.cprtg, mode="deterministic")),
    "wo_cd": lambda c: _r(c, deploy=_r(c.deploy, beta_form="constant")),
    "small_dt": lambda c: _r(c, dt=DTConfig.small(steps=c.dt.steps, batch_size=c.dt.batch_size)),
    "mtcdt": lambda c: _r(c, prompt=_r(c.prompt, mode="none"), cprtg=_r(c.cprtg, mode="fixed")),
    "prompt_cdt": lambda c: _r(c, prompt=_r(c.prompt, mode="segment"), cprtg=_r(c.cprtg, mode="fixed")),
}


def variant(cfg: CoPDTConfig, name: str) -> CoPDTConfig:
    """Applies one of the paper's variants (`VARIANTS`, module docstring) to `cfg`."""
    if name not in VARIANTS:
        raise ValueError(f"unknown variant {name!r}; choose from {sorted(VARIANTS)}")
    return VARIANTS[name](cfg)


def variant_label(cfg: CoPDTConfig) -> str:
    """The paper's name of the variant a config expresses (its switches; sizes are not looked at), e.g.
    "CoPDT", "MTCDT", "Prompt-CDT", "W/o PE + W/o CD": report titles of models trained with `--variant`."""
    p, q, b = cfg.prompt.mode, cfg.cprtg.mode, cfg.deploy.beta_form
    if q == "fixed" and p in ("none", "segment"):
        names = ["MTCDT" if p == "none" else "Prompt-CDT"]
    else:
        names = [n for n, on in (("W/o PE", p == "none"), ("Simp PE", p == "simple"), ("W/o CP", q == "fixed"),
                                 ("Det CP", q == "deterministic")) if on]
    names += ["W/o CD"] if b == "constant" else []
    return " + ".join(names) or "CoPDT"


def to_dict(cfg: CoPDTConfig) -> dict:
    """JSON-ready nested dict of a config (stored with every checkpoint)."""
    return dataclasses.asdict(cfg)


def _build(cls, values: dict):
    if not isinstance(values, dict):
        raise ValueError(f"expected a mapping for {cls.__name__}, got {type(values).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(values) - set(fields)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field(s) {sorted(unknown)}")
    kwargs = {}
    for name, value in values.items():
        default = getattr(cls(), name)
        if dataclasses.is_dataclass(default):
            kwargs[name] = _build(type(default), value)
        elif isinstance(default, tuple):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    return cls(**kwargs)


def from_dict(values: dict, cls=None):
    """Inverse of `to_dict` (of a CoPDTConfig, or of another frozen config dataclass `cls` whose fields all have
    defaults, e.g. `copdt_jax.bc_safe.BCSafeConfig`); unknown keys raise a ValueError naming them."""
    return _build(CoPDTConfig if cls is None else cls, values)


def _parse_value(path: str, text: str, current, hint):
    """`text` as the type of the field at `path` (its current value `current`, its annotation `hint`)."""
    want = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(type(current),
                                                                                       type(current).__name__)
    try:
        if typing.get_origin(hint) is Literal:
            if text not in typing.get_args(hint):
                raise ValueError
            return text
        if isinstance(current, bool):
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError
            return text.lower() in ("true", "1")
        if isinstance(current, tuple):
            want = "comma-separated integers"
            return tuple(int(v) for v in text.split(",") if v.strip())
        if isinstance(current, (int, float, str)):
            return type(current)(text)
    except ValueError:
        choices = f"one of {list(typing.get_args(hint))}" if typing.get_origin(hint) is Literal else want
        raise ValueError(f"config override {path}={text!r}: want {choices}") from None
    raise ValueError(f"config override {path}: {want} fields cannot be set from the command line")


def override(cfg: CoPDTConfig, assignments: Sequence[str]) -> CoPDTConfig:
    """`cfg` with each "SECTION.FIELD=VALUE" of `assignments` set, e.g. "dt.batch_size=256",
    "optim" nested as "dt.optim.learning_rate=3e-4", tuples as "codec.hidden=256,256", top-level fields as
    "seed=1". Values are parsed as the field's type; a bad path or value raises a ValueError naming it, and
    the dataclasses' own checks run on the result."""
    for item in assignments:
        path, sep, text = item.partition("=")
        if not sep or not path:
            raise ValueError(f"config override {item!r}: want SECTION.FIELD=VALUE, e.g. dt.batch_size=256")
        names = path.strip().split(".")
        objs = [cfg]
        for depth, name in enumerate(names):
            obj = objs[-1]
            if not dataclasses.is_dataclass(obj) or name not in {f.name for f in dataclasses.fields(obj)}:
                where = ".".join(names[:depth]) or "the config"
                known = sorted(f.name for f in dataclasses.fields(obj)) if dataclasses.is_dataclass(obj) else []
                raise ValueError(f"config override {path!r}: {where} has no field {name!r}"
                                 + (f"; fields: {', '.join(known)}" if known else ""))
            objs.append(getattr(obj, name))
        parent = objs[-2]
        if dataclasses.is_dataclass(objs[-1]):
            raise ValueError(f"config override {path!r} names a section; set one of its fields, e.g. {path}."
                             f"{dataclasses.fields(objs[-1])[0].name}=...")
        hint = typing.get_type_hints(type(parent))[names[-1]]
        value = _parse_value(path, text.strip(), objs[-1], hint)
        for obj, name in zip(reversed(objs[:-1]), reversed(names)):
            value = dataclasses.replace(obj, **{name: value})
        cfg = value
    return cfg
