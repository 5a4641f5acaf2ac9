"""RangeFormer `base` model benchmark vs the Hugging Face PyTorch SegFormer (same config, same CPU).

Measured in one run:
  * forward and forward+backward time at 64x512, 64x384 (STR view), 64x2048, batch 1, for our
    encoder + semantic head on a 128-channel embedding (``RangeFormer.forward_features``) and for
    ``transformers.SegformerForSemanticSegmentation`` built with the same configuration
    (num_channels=128, patch 3, strides [1,2,2,2], depths/heads/R of ``base``), ratio printed;
  * FLOPs from XLA's cost analysis of our forward (counted with unchunked attention, see
    ``_forward_flops``), achieved FLOP/s, and that as a fraction of a large float32 matmul's
    FLOP/s measured in the same run (the higher of the first reading and one taken just
    before the size's timings: "mm ref");
  * the same forward and forward+backward under the ``bfloat16_matmul`` compute policy
    (models/options.py: bf16 matmul operands, float32 accumulation and everything else)
    against ours in float32 and the peer under ``torch.autocast("cpu", bfloat16)`` and in
    float32, at every size (the float32 times are the first table's, same run); with the
    host's bf16 x bf16 -> f32 matmul rate and whether its CPU has bf16 dot instructions;
  * train-step memory from the compiled step's ``memory_analysis()`` (temp = activations and
    workspace; batch 1, so this is the per-sample figure plus a small fixed workspace) for
    64x2048 vs 64x384, remat on/off, float32/bfloat16.

Usage:
  python benchmarks/model.py            # all sizes (~5-10 min on 2 cores)
  python benchmarks/model.py --quick    # 64x384 and 64x512 only, memory at both sizes

Times are medians of --reps calls after a warm-up call (benchmarks/common.py).
"""

from __future__ import annotations

import argparse
import os

import numpy as np

try:
    from benchmarks import common
except ModuleNotFoundError:  # run as `python benchmarks/model.py`
    import common

# Peak: a large float32 matmul of this size.
MATMUL_N = 2048
MEMORY_SIZES = ((64, 2048), (64, 384))
DTYPES = ("float32", "bfloat16")


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="skip 64x2048 timings, fewer repeats")
    ap.add_argument("--reps", type=int, default=None, help="timed repeats per measurement")
    ap.add_argument("--threads", type=int, default=os.cpu_count(), help="CPU threads (both)")
    ap.add_argument("--no-torch", action="store_true", help="skip the PyTorch peer")
    ap.add_argument("--no-memory", action="store_true", help="skip the memory analysis")
    ap.add_argument("--no-policy", action="store_true", help="skip the bfloat16_matmul rows")
    ap.add_argument("--memory-only", action="store_true", help="only the memory analysis")
    ap.add_argument("--classes", type=int, default=20)
    args = ap.parse_args(argv)
    if args.threads < 1:
        ap.error("--threads must be >= 1")
    return args


def _forward_flops(fn, *args) -> float:
    """FLOPs of ``fn(*args)`` from XLA's cost analysis of the lowered (unoptimised) module."""
    ca = fn.lower(*args).cost_analysis()
    ca = ca[0] if isinstance(ca, list | tuple) else ca
    return float(ca.get("flops", float("nan")))


def matmul_rate_fn(operand_dtype=None):
    """A function returning the FLOP/s of a MATMUL_N^3 matmul, measured now: float32, or
    with `operand_dtype` operands accumulated in float32 (the bfloat16_matmul policy's)."""
    import jax
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.key(0), (MATMUL_N, MATMUL_N))
    if operand_dtype is not None:
        a = a.astype(operand_dtype)
    mm = jax.jit(lambda a: jnp.matmul(a, a, preferred_element_type=jnp.float32))
    return lambda: 2 * MATMUL_N**3 / common.timed(lambda: mm(a).block_until_ready(), 5).wall


def build_ours(num_classes: int, dtype: str = "float32") -> dict:
    """Our `base` model under compute policy `dtype`, its variables and the jitted
    functions that are timed / counted."""
    import jax
    import jax.numpy as jnp

    from rangeformer_jax.models.rangeformer import RangeFormer, get_model

    # HF's LayerNorm eps is torch's 1e-5; use it so that both compute the same function.
    model = get_model("base", num_classes, dtype=dtype, block_epsilon=1e-5)
    rng = {"params": jax.random.key(0), "dropout": jax.random.key(1)}
    variables = jax.jit(lambda x: model.init(rng, x, train=False))(jnp.zeros((1, 16, 64, 6)))
    features = lambda m: lambda v, e: m.apply(v, e, method=RangeFormer.forward_features)["logits"]
    # FLOPs are counted on the same function with unchunked XLA attention: cost analysis
    # counts a while loop's body once, so the CPU path's chunk loop would hide most of the
    # attention (at 64x2048 it reported 594 of 1185 GFLOP).
    unchunked = get_model("base", num_classes, block_epsilon=1e-5, attn_implementation="xla")

    def loss(params, bs, e):
        return jnp.mean(features(model)({"params": params, "batch_stats": bs}, e) ** 2)

    return {
        "variables": variables,
        "fwd": jax.jit(features(model)),
        "count_fwd": jax.jit(features(unchunked)),
        "fwd_bwd": jax.jit(jax.grad(loss)),
    }


class HFPeer:
    """`transformers.SegformerForSemanticSegmentation` with our configuration, torch CPU."""

    def __init__(self, num_classes: int, threads: int):
        import torch
        from transformers import SegformerConfig, SegformerForSemanticSegmentation

        from rangeformer_jax.models import convert

        torch.set_num_threads(threads)
        self.torch = torch
        cfg = SegformerConfig(**convert.segformer_config_kwargs("base", num_classes))
        self.model = SegformerForSemanticSegmentation(cfg).eval()
        n_hf = sum(p.numel() for p in self.model.parameters())
        print(
            f"params: HF SegformerForSemanticSegmentation {n_hf:,}"
            f" (torch {torch.__version__}, threads {torch.get_num_threads()})"
        )

    def bf16_matmul_share(self) -> float:
        """torch's bfloat16 matmul rate over its float32 one on this CPU (512^3, best of 3):
        without bf16 dot instructions its CPU kernels fall back to scalar code."""
        torch = self.torch
        a = torch.randn(512, 512)
        rate = {}
        for dt in (torch.float32, torch.bfloat16):
            b = a.to(dt)
            rate[dt] = 1 / common.timed(lambda b=b: b @ b, 3).wall
        return rate[torch.bfloat16] / rate[torch.float32]

    def _input(self, e: np.ndarray, autocast: bool):
        torch = self.torch
        xt = torch.from_numpy(np.asarray(e).transpose(0, 3, 1, 2).copy())
        return xt, lambda: torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast)

    def forward_fn(self, e: np.ndarray, autocast: bool = False):
        """The forward (eval, no grad) on the NHWC input `e`, in float32 or under
        ``torch.autocast("cpu", torch.bfloat16)`` (PyTorch's CPU mixed precision)."""
        xt, mixed = self._input(e, autocast)

        def torch_fwd():
            with self.torch.no_grad(), mixed():
                return self.model(pixel_values=xt).logits

        return torch_fwd

    def forward_time(self, e: np.ndarray, reps: int, autocast: bool = False) -> float:
        """Forward s of :meth:`forward_fn` (median of `reps` calls after a warm-up)."""
        return common.timed(self.forward_fn(e, autocast), reps).wall

    def times(self, e: np.ndarray, reps: int, autocast: bool = False) -> tuple[float, float]:
        """(forward s, forward+backward s) on the NHWC input `e` (as :meth:`forward_time`)."""
        hf = self.model
        xt, mixed = self._input(e, autocast)

        def torch_fb():
            hf.zero_grad(set_to_none=True)
            with mixed():
                loss = (hf(pixel_values=xt).logits.float() ** 2).mean()
            loss.backward()

        return self.forward_time(e, reps, autocast), common.timed(torch_fb, reps).wall


def embedding(size):
    """The batch-1 [1, H, W, 128] input every timing of `size` uses."""
    import jax

    return jax.random.normal(jax.random.key(1), (1, *size, 128))


def our_times(ours: dict, e, reps: int) -> tuple[float, float]:
    """(forward s, forward+backward s) of our compiled functions on `e`."""
    import jax

    v = ours["variables"]
    compiled = ours["fwd"].lower(v, e).compile()
    t_f = common.timed(lambda: compiled(v, e).block_until_ready(), reps).wall
    g = ours["fwd_bwd"].lower(v["params"], v["batch_stats"], e).compile()
    t_fb = common.timed(
        lambda: jax.block_until_ready(g(v["params"], v["batch_stats"], e)), reps
    ).wall
    return t_f, t_fb


def speed_row(ours: dict, hf: HFPeer | None, size, reps: int, peak: float, rate_fn) -> dict:
    """Time one size; print its row; the times (ours, HF: forward, forward+backward) and
    the share of the matmul rate. The host's speed drifts within minutes, so the matmul
    rate is measured again just before the size's timings and the higher of that and the
    first reading `peak` is the row's reference (the conservative choice for our share)."""
    h, w = size
    v = ours["variables"]
    e = embedding(size)
    flops = _forward_flops(ours["count_fwd"], v, e)
    ref = max(peak, rate_fn())
    t_f, t_fb = our_times(ours, e, reps)
    hf_f, hf_fb = hf.times(e, reps) if hf is not None else (float("nan"), float("nan"))
    rate = flops / t_f
    print(
        f"{h}x{w:<5} | {t_f * 1e3:7.0f}ms {hf_f * 1e3:6.0f}ms {hf_f / t_f:6.2f}x | "
        f"{t_fb * 1e3:7.0f}ms {hf_fb * 1e3:6.0f}ms {hf_fb / t_fb:6.2f}x | "
        f"{flops / 1e9:6.1f} {rate / 1e9:8.1f} {ref / 1e9:7.1f} {rate / ref:5.0%}"
    )
    return {"ours": (t_f, t_fb), "hf": (hf_f, hf_fb), "share": rate / ref}


def speed_table(ours: dict, hf: HFPeer | None, sizes, reps: int, peak: float, rate_fn) -> dict:
    """The time table and its targets; {size: speed_row's times}."""
    print("\n== time, batch 1 (ours: encoder + semantic head on the 128-ch embedding) ==")
    print(
        f"{'size':>8} | {'fwd ours':>9} {'fwd HF':>8} {'HF/ours':>7} | {'f+b ours':>9} "
        f"{'f+b HF':>8} {'HF/ours':>7} | {'GFLOP':>6} {'GFLOP/s':>8} {'mm ref':>7} {'of mm':>6}"
    )
    rows = {size: speed_row(ours, hf, size, reps, peak, rate_fn) for size in sizes}
    if not rows:
        return rows
    f_min = min(r["hf"][0] / r["ours"][0] for r in rows.values())
    fb_min = min(r["hf"][1] / r["ours"][1] for r in rows.values())
    r_min = min(r["share"] for r in rows.values())
    v = common.verdict
    print(f"target: forward >= 2x the peer at every size: {v(f_min >= 2)} (lowest {f_min:.2f}x)")
    print(f"target: forward >= 70% of the matmul rate: {v(r_min >= 0.7)} (lowest {r_min:.0%})")
    print(f"target: forward+backward >= the peer: {v(fb_min >= 1)} (lowest {fb_min:.2f}x)")
    return rows


def policy_table(num_classes: int, hf: HFPeer | None, rows: dict, reps: int, peak: float):
    """Ours under bfloat16_matmul against ours in float32 and the peer under bf16 autocast
    and in float32 (the float32 times: `rows`, the first table's), and the targets."""
    import jax.numpy as jnp

    from rangeformer_jax.models import options

    bf16_rate = matmul_rate_fn(jnp.bfloat16)()
    print("\n== bfloat16_matmul policy (bf16 operands, f32 accumulation), batch 1 ==")
    print(
        f"bf16 x bf16 -> f32 matmul {MATMUL_N}^3: {bf16_rate / 1e9:.1f} GFLOP/s "
        f"({bf16_rate / peak:.2f}x float32); bf16 dot instructions "
        f"({'/'.join(sorted(options.BF16_DOT_FLAGS))}) in /proc/cpuinfo: "
        f"{'yes' if options.cpu_has_bf16_dot() else 'no'}; cpu_auto = "
        f"{options.resolve_policy('cpu_auto')}"
    )
    ours = build_ours(num_classes, "bfloat16_matmul")
    torch_share = hf.bf16_matmul_share() if hf is not None else float("nan")
    # Below this share a full autocast forward takes minutes: not timed (reported so).
    autocast_ok = torch_share >= 0.25
    if hf is not None:
        print(
            f"torch bf16 matmul 512^3: {torch_share:.3f}x its float32 rate"
            + ("" if autocast_ok else "; the peer's autocast rows are not timed on this CPU")
        )
    print(
        f"{'size':>8} | {'mixed':>7} {'f32':>7} {'f32/mx':>6} {'HF ac':>7} {'ac/mx':>6} "
        f"{'HF f32':>7} {'HF/mx':>6} (forward) | {'mixed':>7} {'f32':>7} {'f32/mx':>6} "
        f"{'HF ac':>7} {'ac/mx':>6} {'HF f32':>7} {'HF/mx':>6} (forward+backward)"
    )
    ratios = []
    for size, row in rows.items():
        e = embedding(size)
        mixed = our_times(ours, e, reps)
        ac = hf.times(e, reps, autocast=True) if autocast_ok else (float("nan"),) * 2
        ms = lambda t: "      -" if np.isnan(t) else f"{t * 1e3:5.0f}ms"
        x = lambda r: "     -" if np.isnan(r) else f"{r:5.2f}x"
        cells = []
        for i in (0, 1):
            f32, hf32 = row["ours"][i], row["hf"][i]
            cells.append(
                f"{ms(mixed[i])} {ms(f32)} {x(f32 / mixed[i])} {ms(ac[i])} {x(ac[i] / mixed[i])} "
                f"{ms(hf32)} {x(hf32 / mixed[i])}"
            )
        print(f"{size[0]}x{size[1]:<5} | {cells[0]} | {cells[1]}")
        ratios.append((row["ours"][0] / mixed[0], ac[0] / mixed[0], row["ours"][1] / mixed[1]))
    if not ratios:
        return
    low = [min(r[i] for r in ratios) for i in range(3)]
    if not autocast_ok:
        low[1] = float("nan")
    for what, x, want in (
        ("forward >= 1.3x ours in float32 at every size", low[0], 1.3),
        ("forward >= 1.5x the peer's bf16 autocast at every size", low[1], 1.5),
        ("forward+backward >= 1.3x ours in float32", low[2], 1.3),
    ):
        if np.isnan(x):
            print(f"target: {what}: not measured (see above)")
        else:
            print(f"target: {what}: {common.verdict(x >= want)} (lowest {x:.2f}x)")


def make_step(m, tx):
    """The jitted AdamW step of model `m`: CE on the main and auxiliary heads."""
    import jax
    import jax.numpy as jnp
    import optax

    def step(params, bs, opt_state, x, y, rng):
        def f(p):
            out, upd = m.apply(
                {"params": p, "batch_stats": bs},
                x,
                train=True,
                rngs={"dropout": rng},
                mutable=["batch_stats"],
            )
            ce = lambda lg: -jnp.mean(jnp.take_along_axis(jax.nn.log_softmax(lg), y[..., None], -1))
            return ce(out["logits"]) + sum(ce(a) for a in out["aux_logits"]), upd

        (l, upd), grads = jax.value_and_grad(f, has_aux=True)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), upd["batch_stats"], opt_state, l

    return jax.jit(step, donate_argnums=(0, 1, 2))


def step_memory(variables, num_classes: int) -> dict:
    """{(h, w, dtype, remat): temp GB} of the compiled batch-1 step; prints the table."""
    import jax
    import jax.numpy as jnp
    import optax

    from rangeformer_jax.models.rangeformer import get_model

    print("\n== train-step memory per sample (compiled memory_analysis, batch 1, AdamW) ==")
    tx = optax.adamw(1e-3)
    opt_state = jax.eval_shape(tx.init, variables["params"])
    shapes = jax.eval_shape(lambda: variables)
    results = {}
    print(f"{'size':>8} {'dtype':>8} {'remat':>5} | {'temp GB':>8} {'total GB':>9}")
    for h, w in MEMORY_SIZES:
        for dtype in DTYPES:
            for remat in (False, True):
                m = get_model("base", num_classes, dtype=dtype, remat=remat)
                x = jax.ShapeDtypeStruct((1, h, w, 6), jnp.float32)
                y = jax.ShapeDtypeStruct((1, h, w), jnp.int32)
                args = (shapes["params"], shapes["batch_stats"], opt_state, x, y, jax.random.key(0))
                ma = make_step(m, tx).lower(*args).compile().memory_analysis()
                temp = ma.temp_size_in_bytes / 2**30
                total = (
                    ma.temp_size_in_bytes
                    + ma.argument_size_in_bytes
                    + ma.output_size_in_bytes
                    - ma.alias_size_in_bytes
                ) / 2**30
                results[(h, w, dtype, remat)] = temp
                print(f"{h}x{w:<5} {dtype:>8} {str(remat):>5} | {temp:8.2f} {total:9.2f}")
    return results


def memory_targets(results: dict) -> None:
    import jax

    ratios = {
        (d, r): results[(64, 384, d, r)] / results[(64, 2048, d, r)]
        for d in DTYPES
        for r in (False, True)
    }
    for (dtype, remat), r in ratios.items():
        print(f"STR 64x384 / full 64x2048 ({dtype}, remat={remat}): {r:.0%}")
    worst = max(ratios.values())
    full = results[(64, 2048, "bfloat16", True)]
    print(
        f"target: STR step memory <= 25% of full width: {common.verdict(worst <= 0.25)}"
        f" (highest {worst:.0%})"
    )
    if jax.default_backend() == "cpu":
        # XLA's CPU compiler computes bf16 in f32 (the converted copies stay live) and its
        # schedule keeps the recomputed activations alive (remat does not lower temp here).
        print(
            f"bfloat16 + remat at 64x2048 on cpu: {full:.2f} GB; the per-sample target is "
            "checked for a GPU target in the gpu_memory section (benchmarks/gpu_memory.py)"
        )
    else:
        print(
            f"target: bfloat16 + remat <= 2.5 GB per 64x2048 sample on {jax.default_backend()}: "
            f"{common.verdict(full <= 2.5)} ({full:.2f} GB)"
        )


def main(argv=None) -> None:
    args = parse_args(argv)
    # Before jax is imported: XLA reads its flags once.
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "")
        + f" --xla_cpu_multi_thread_eigen=true intra_op_parallelism_threads={args.threads}"
    ).strip()
    import jax

    from rangeformer_jax.models.rangeformer import count_params

    reps = args.reps or (2 if args.quick else 3)
    sizes = [(64, 512), (64, 384)] + ([] if args.quick else [(64, 2048)])
    K = args.classes
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, threads={args.threads}")
    rate_fn = matmul_rate_fn()
    peak = rate_fn()
    print(f"float32 matmul {MATMUL_N}^3: {peak / 1e9:.1f} GFLOP/s")
    ours = build_ours(K)
    print(f"params: ours {count_params(ours['variables']['params']):,} (base, {K} classes)")
    hf = None if (args.no_torch or args.memory_only) else HFPeer(K, args.threads)
    rows = speed_table(ours, hf, [] if args.memory_only else sizes, reps, peak, rate_fn)
    if not args.no_policy:
        policy_table(K, hf, rows, reps, peak)
    if not args.no_memory:
        memory_targets(step_memory(ours["variables"], K))


if __name__ == "__main__":
    main()
