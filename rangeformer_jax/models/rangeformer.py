"""The full RangeFormer / Panoptic-RangeFormer network (paper §3.2, appendix "Model Configuration").

REM (per-pixel MLP, BatchNorm) -> 4-stage transformer encoder -> all-MLP semantic head
(+ 4 auxiliary heads in training) [-> panoptic head].

Usage::

    model = get_model("base", num_classes=20)            # or model_from_config(cfg.model)
    variables = model.init({"params": rng, "dropout": rng}, x, train=False)   # x [B,H,W,6]
    out, updates = model.apply(variables, x, train=True, rngs={"dropout": rng},
                               mutable=["batch_stats"])
    out["logits"]      # [B, H, W, C] float32
    out["aux_logits"]  # tuple of 4 x [B, H, W, C] (train=True only, else ())
    out["heatmap"], out["offset"]   # [B,H,W,1], [B,H,W,2] when panoptic

H and W must be multiples of 8 (three stride-2 stages; the KV reduction ratios R divide the
stage sizes).

Variants (:data:`VARIANTS`):

* ``base``: the paper's configuration: channels [128, 128, 320, 512], depths [3, 4, 6, 3]
  (MiT-B2; the paper's "heads [3, 4, 6, 3]" cannot divide 128 channels), heads [2, 2, 5, 8]
  (head dim 64), R [8, 4, 2, 1], MLP ratio 4, decoder 256.
* ``tiny``: CPU demo scale (MiT-B0-like widths).
* ``test``: unit tests (a few hundred thousand parameters).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from rangeformer_jax.models.decoder import SemanticHead
from rangeformer_jax.models.encoder import Encoder
from rangeformer_jax.models.heads import PanopticHead
from rangeformer_jax.models.layers import RangeEmbedding

Dtype = Any

VARIANTS: dict[str, dict[str, Any]] = {
    "base": dict(
        rem_features=(64, 128, 128),
        hidden_sizes=(128, 128, 320, 512),
        depths=(3, 4, 6, 3),
        num_heads=(2, 2, 5, 8),
        sr_ratios=(8, 4, 2, 1),
        mlp_ratios=(4, 4, 4, 4),
        decoder_dim=256,
        panoptic_hidden=128,
        drop_path_rate=0.1,
    ),
    "tiny": dict(
        rem_features=(32, 64, 64),
        hidden_sizes=(32, 64, 160, 256),
        depths=(2, 2, 2, 2),
        num_heads=(1, 2, 5, 8),
        sr_ratios=(8, 4, 2, 1),
        mlp_ratios=(4, 4, 4, 4),
        decoder_dim=128,
        panoptic_hidden=64,
        drop_path_rate=0.1,
    ),
    "test": dict(
        rem_features=(8, 16, 16),
        hidden_sizes=(16, 32, 48, 64),
        depths=(1, 1, 1, 1),
        num_heads=(1, 2, 2, 4),
        sr_ratios=(8, 4, 2, 1),
        mlp_ratios=(4, 4, 4, 4),
        decoder_dim=32,
        panoptic_hidden=16,
        drop_path_rate=0.1,
    ),
}

# Query chunk used for the attention when remat is on (bounds the [heads, T, S] logits).
# For an H100 target (benchmarks/gpu_memory.py), 4096 instead of 16384 takes the 64x2048
# bf16 train step from 2.72 to 2.45 GB at batch 1.
DEFAULT_REMAT_QUERY_CHUNK = 4096

_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float16": jnp.float16}


class RangeFormer(nn.Module):
    """RangeFormer network: x ``[B, H, W, in_channels]`` -> dict of outputs (module docstring)."""

    num_classes: int
    in_channels: int = 6
    rem_features: Sequence[int] = (64, 128, 128)
    hidden_sizes: Sequence[int] = (128, 128, 320, 512)
    depths: Sequence[int] = (3, 4, 6, 3)
    num_heads: Sequence[int] = (2, 2, 5, 8)
    sr_ratios: Sequence[int] = (8, 4, 2, 1)
    mlp_ratios: Sequence[float] = (4, 4, 4, 4)
    decoder_dim: int = 256
    head_dropout: float = 0.1
    drop_path_rate: float = 0.1
    block_epsilon: float = 1e-6
    panoptic: bool = False
    panoptic_hidden: int = 128
    remat: bool = False
    query_chunk: int | None = None
    attn_implementation: str | None = None
    axis_name: str | None = None
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    def setup(self):
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        self.rem = RangeEmbedding(tuple(self.rem_features), axis_name=self.axis_name, **kw)
        self.encoder = Encoder(
            hidden_sizes=tuple(self.hidden_sizes),
            depths=tuple(self.depths),
            num_heads=tuple(self.num_heads),
            sr_ratios=tuple(self.sr_ratios),
            mlp_ratios=tuple(self.mlp_ratios),
            drop_path_rate=self.drop_path_rate,
            block_epsilon=self.block_epsilon,
            remat=self.remat,
            query_chunk=self.query_chunk,
            attn_implementation=self.attn_implementation,
            **kw,
        )
        self.decoder = SemanticHead(
            self.num_classes,
            self.decoder_dim,
            dropout=self.head_dropout,
            axis_name=self.axis_name,
            **kw,
        )
        if self.panoptic:
            self.panoptic_head = PanopticHead(self.panoptic_hidden, **kw)

    def __call__(self, x: jax.Array, train: bool = False) -> dict[str, Any]:
        if x.ndim != 4 or x.shape[-1] != self.in_channels:
            raise ValueError(
                f"RangeFormer: x must be [B, H, W, {self.in_channels}], got shape {x.shape}"
            )
        h, w = x.shape[1], x.shape[2]
        if h % 8 or w % 8:
            raise ValueError(f"RangeFormer: H and W of x must be multiples of 8, got {h}x{w}")
        x = x.astype(self.dtype)
        feats = self.encoder(self.rem(x, train), train)
        # Aux heads are built at init so that their params exist for training.
        with_aux = train or self.is_initializing()
        logits, fused, aux = self.decoder(feats, train, with_aux)
        out: dict[str, Any] = {"logits": logits, "aux_logits": aux if train else ()}
        if self.panoptic:
            out["heatmap"], out["offset"] = self.panoptic_head(fused)
        return out

    def forward_features(self, e: jax.Array, train: bool = False) -> dict[str, Any]:
        """Encoder + semantic head on an already embedded input ``e [B, H, W, rem_features[-1]]``
        (bypasses REM; used for the SegFormer parity test). Returns ``features`` (the 4 stage
        outputs) and ``logits``."""
        feats = self.encoder(e.astype(self.dtype), train)
        logits, _, _ = self.decoder(feats, train, False)
        return {"features": feats, "logits": logits}


def get_model(
    variant: str,
    num_classes: int,
    panoptic: bool = False,
    dtype: Dtype | str = jnp.float32,
    remat: bool = False,
    **overrides,
) -> RangeFormer:
    """Build a :class:`RangeFormer` from a :data:`VARIANTS` entry.

    ``dtype`` is the compute dtype (jnp dtype or "float32"/"bfloat16"); params stay float32.
    ``remat=True`` also sets ``query_chunk`` to :data:`DEFAULT_REMAT_QUERY_CHUNK` unless given.
    ``overrides`` replace any other :class:`RangeFormer` attribute (e.g. ``axis_name``,
    ``drop_path_rate``, ``sr_ratios``).
    """
    if variant not in VARIANTS:
        raise ValueError(f"get_model: unknown variant {variant!r}; choose from {sorted(VARIANTS)}")
    if not isinstance(num_classes, int) or num_classes < 1:
        raise ValueError(f"get_model: num_classes must be a positive int, got {num_classes!r}")
    if isinstance(dtype, str):
        if dtype not in _DTYPES:
            raise ValueError(f"get_model: unknown dtype {dtype!r}; choose from {sorted(_DTYPES)}")
        dtype = _DTYPES[dtype]
    fields = set(RangeFormer.__dataclass_fields__) - {"parent", "name"}
    bad = sorted(set(overrides) - fields)
    if bad:
        raise ValueError(f"get_model: unknown RangeFormer attribute(s) {bad}")
    kwargs = dict(VARIANTS[variant])
    if remat:
        kwargs["query_chunk"] = DEFAULT_REMAT_QUERY_CHUNK
    kwargs.update(overrides)
    return RangeFormer(
        num_classes=num_classes, panoptic=panoptic, dtype=dtype, remat=remat, **kwargs
    )


def model_from_config(cfg: Mapping[str, Any]) -> RangeFormer:
    """Build from a ``model`` config group (ml_collections ConfigDict or dict) with keys
    ``variant`` (str), ``num_classes`` (int), optional ``panoptic`` (bool), ``dtype`` (str),
    ``remat`` (bool) and ``overrides`` (mapping of extra :class:`RangeFormer` attributes)."""
    cfg = dict(cfg)
    for key in ("variant", "num_classes"):
        if key not in cfg:
            raise ValueError(f"model config: missing key {key!r}")
    known = {"variant", "num_classes", "panoptic", "dtype", "remat", "overrides"}
    bad = sorted(set(cfg) - known)
    if bad:
        raise ValueError(f"model config: unknown key(s) {bad}; allowed {sorted(known)}")
    overrides = dict(cfg.get("overrides") or {})
    for k, v in overrides.items():
        if isinstance(v, list):
            overrides[k] = tuple(v)
    return get_model(
        cfg["variant"],
        int(cfg["num_classes"]),
        panoptic=bool(cfg.get("panoptic", False)),
        dtype=cfg.get("dtype", "float32"),
        remat=bool(cfg.get("remat", False)),
        **overrides,
    )


def count_params(params) -> int:
    """Total number of parameter scalars in a params pytree."""
    return int(sum(p.size for p in jax.tree_util.tree_leaves(params)))
