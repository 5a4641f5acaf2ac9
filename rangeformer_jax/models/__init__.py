"""Networks (Flax linen), one file each, and what every caller needs to build and run one.

    model = models.build(config.model)          # the `model` config group
    forward = models.make_forward(model)        # jitted (params, batch_stats, x) -> outputs

`model.name` picks the network (:data:`NETWORKS`): ``rangeformer`` (rangeformer.py),
``fidnet`` (fidnet.py), ``cenet`` (cenet.py), ``rangenet`` (rangenet.py: RangeNet++'s
DarkNet21 / 53), ``squeezeseg`` (squeezeseg.py: SqueezeSeg / V2) or ``salsanext``
(salsanext.py); `model.variant` one entry of that file's VARIANTS table. Every network
returns {"logits": [B,H,W,K], "aux_logits": tuple (train only)}, plus "heatmap" /
"offset" for a panoptic RangeFormer.

`STRIDE` is the networks' total downsampling: the range image's H and W (W / Z with STR)
must be multiples of it (RangeFormer's; FIDNet and CENet take any size; RangeNet++ and
SqueezeSeg need W a multiple of their output stride, SalsaNext H and W multiples of 16,
which their forwards check).
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp

from rangeformer_jax.models import (
    cenet,
    fidnet,
    options,
    rangeformer,
    rangenet,
    salsanext,
    squeezeseg,
)

# The networks' total downsampling (defined once, in the network's own file).
STRIDE = rangeformer.STRIDE

# model.name -> the network's file (each has VARIANTS and model_from_config).
_MODULES = {
    "rangeformer": rangeformer,
    "fidnet": fidnet,
    "cenet": cenet,
    "rangenet": rangenet,
    "squeezeseg": squeezeseg,
    "salsanext": salsanext,
}
NETWORKS = tuple(_MODULES)

log = logging.getLogger(__name__)

# model keys only FIDNet / CENet read (rangeformer_jax/config.py), and their defaults.
_PEER_KEYS = {"activation": "leaky_relu", "peer_input": False}


def build(model_config: Mapping[str, Any], axis_name: str | None = None):
    """The flax module a `model` config group describes (keys: name, variant, num_classes,
    panoptic, dtype, remat, activation, peer_input, overrides; see config.model_config).
    `axis_name` makes BatchNorm reduce over that mapped axis (pmap / shard_map)."""
    cfg = dict(model_config.to_dict() if hasattr(model_config, "to_dict") else model_config)
    name = cfg.pop("name", "rangeformer")
    if name not in NETWORKS:
        raise ValueError(f"model.name={name!r}: choose from {NETWORKS}")
    cfg.pop("init_from", None)  # where the weights come from, not the network's shape
    if axis_name is not None:
        cfg["overrides"] = {**dict(cfg.get("overrides") or {}), "axis_name": axis_name}
    if name == "rangeformer":
        for key in _PEER_KEYS:
            cfg.pop(key, None)
    if cfg.get("dtype") == options.AUTO:
        # Resolved per host: say which, since the same config computes differently elsewhere.
        log.info(
            "model.dtype %s: %s on this host", options.AUTO, options.resolve_policy(options.AUTO)
        )
    return _MODULES[name].model_from_config(cfg)


def check_model_config(model_config: Mapping[str, Any]) -> None:
    """Raise ValueError naming the key when a `model` group cannot build a network."""
    cfg = dict(model_config)
    name = cfg.get("name", "rangeformer")
    if name not in NETWORKS:
        raise ValueError(f"config.model.name={name!r}: choose from {NETWORKS}")
    try:
        options.resolve_policy(str(cfg.get("dtype", "float32")))
    except ValueError as e:
        raise ValueError(f"config.model.dtype: {e}") from None
    variants = _MODULES[name].VARIANTS
    if cfg.get("variant") not in variants:
        choices = sorted(variants)
        raise ValueError(
            f"config.model.variant={cfg.get('variant')!r}: choose from {choices} ({name})"
        )
    if name == "rangeformer":
        for key, default in _PEER_KEYS.items():
            if cfg.get(key, default) != default:
                raise ValueError(f"config.model.{key} is a FIDNet / CENet option, not {name}'s")
        return
    if cfg.get("panoptic"):
        raise ValueError(f"config.model.panoptic=True: {name} has no panoptic head")
    try:
        fidnet.activation_name(str(cfg.get("activation", "leaky_relu")))
    except ValueError as e:
        raise ValueError(f"config.model.{e}") from None


def input_shape(data_config, batch: int = 1) -> tuple[int, int, int, int]:
    """[B, H, W', 6] of the range images a `data` config group feeds (W' = W / str_views;
    channels x, y, z, depth, intensity, existence)."""
    d = data_config
    return (batch, int(d.height), int(d.width) // max(int(d.str_views), 1), 6)


def init_variables(model, params_rng: jax.Array, dropout_rng: jax.Array, shape) -> dict:
    """{"params", "batch_stats"} of `model` for inputs of `shape` (traceable, so that
    `jax.eval_shape` gives their structure without computing them). The keys may be typed
    (`jax.random.key`) or raw (`jax.random.PRNGKey`): equal bits give equal variables."""
    shape = tuple(int(d) for d in shape)
    if run_once_options(params_rng) is None:  # inside another trace
        return reused(_init_program, model, shape, None)(params_rng, dropout_rng)
    # Called with the keys' bits, rewrapped inside: typed and raw keys share one program.
    impl = _key_impl(params_rng)
    data = [jax.random.key_data(k) if _is_typed(k) else k for k in (params_rng, dropout_rng)]
    return reused(_init_program, model, shape, impl)(*data)


def _is_typed(key) -> bool:
    return jnp.issubdtype(key.dtype, jax.dtypes.prng_key)


def _key_impl(key) -> str:
    if _is_typed(key):
        return str(jax.random.key_impl(key))
    return str(jax.config.jax_default_prng_impl)  # what a raw key is drawn with


def run_once_options(arg) -> dict | None:
    """:data:`RUN_ONCE_OPTIONS` for a program called with `arg` at the top level; None
    inside another's trace (compiler options are for a top-level program only)."""
    return None if isinstance(arg, jax.core.Tracer) else RUN_ONCE_OPTIONS


def _init_program(model, shape: tuple[int, ...], impl: str | None):
    """The jitted init; `impl`: it takes raw key data of that PRNG implementation (a
    top-level program, compiled with RUN_ONCE_OPTIONS), None: the keys as given."""

    def init(params_rng, dropout_rng):
        if impl is not None:
            params_rng, dropout_rng = (
                jax.random.wrap_key_data(k, impl=impl) for k in (params_rng, dropout_rng)
            )
        variables = model.init(
            {"params": params_rng, "dropout": dropout_rng},
            jnp.zeros(shape, jnp.float32),
            train=False,
        )
        return {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}

    # Jitted even when called eagerly (a notebook, a test): run op by op, the init forward
    # dispatches every layer's ops one at a time, several times slower than one compile.
    return jax.jit(init, compiler_options=None if impl is None else RUN_ONCE_OPTIONS)


@functools.lru_cache(maxsize=32)  # the latest 32: compiled programs are held
def _reused(build, *key):
    return build(*key)


def reused(build, *key):
    """``build(*key)``, built once per equal key in this process: a jitted function made
    again for an equal model (flax modules compare by their fields) and settings would
    trace, lower and fetch its compiled program again, which for the networks here costs
    seconds (a second Predictor, each validation of a run, a notebook's second run). An
    unhashable key (a module holding a list) builds a new one."""
    try:
        hash(key)
    except TypeError:
        return build(*key)
    return _reused(build, *key)


# A program that runs once (the initialisation) is compiled with XLA's least optimisation:
# its compile, not its run, is what costs (the tiny model's init on a 2-core CPU: 25 s of
# compiling at the default level).
RUN_ONCE_OPTIONS = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def make_forward(model, cpu_fusion: str | None = None):
    """Jitted inference forward: (params, batch_stats, images [V,H,W,6]) -> outputs (eval
    mode, no auxiliary heads). `cpu_fusion`: XLA's CPU library fusions for a compile on
    the CPU (:data:`options.CPU_FUSIONS`; None: :data:`options.CPU_FUSION_DEFAULT`). The
    same function for an equal model and setting (:func:`reused`)."""
    return reused(_forward_program, model, cpu_fusion, jax.default_backend())


def _forward_program(model, cpu_fusion: str | None, backend: str):
    def forward(params, batch_stats, images):
        return model.apply({"params": params, "batch_stats": batch_stats}, images, train=False)

    opts = options.compiler_options(cpu_fusion, backend)
    return jax.jit(forward, compiler_options=opts or None)
