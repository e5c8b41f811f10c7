"""Benchmark: 3D conv lowerings, VGG19-FPN + FCOS forward / train step, train-step memory.

Sections (all measured in one run, so the baselines share the machine's state):

1. matmul peaks: a 4096^2 f32 matmul and the same with bf16 operands + f32 accumulation;
2. one 3x3x3 conv (batch 1, C -> C, SAME) per lowering, forward and forward+backward
   (gradients w.r.t. input and kernel), against ``lax`` 3D conv at the shapes of
   /work/shared/perf-notes.md, with relative errors of output and both gradients;
3. VGG19-FPN + FCOS head (paper widths) at 160^3 (``--grid``), 4 input channels: forward time
   (median of ``--repeats``) and a train step (gradient of a stand-in loss, the mean square
   of every head output; the real losses add little compute) for the conv lowerings
   ``lax`` (baseline), ``auto`` (f32) and ``auto`` + mixed precision; GFLOP/s from the conv
   FLOPs counted per layer (2 * MACs) against the matmul peaks;
4. peak memory of the compiled train step (XLA memory_analysis: arguments + outputs + temps)
   with and without per-stage rematerialisation.

The authors' PyTorch model took 15.4 s per 160^3 forward on this kind of CPU (3,794 conv
GFLOP, ~246 GFLOP/s with a 237 GFLOP/s f32 matmul peak; perf-notes). The machine is shared,
so compare within one run; the ratio to the same run's matmul peak travels better.

Prints tables and writes experiments/results/bench_models.json. ``--quick`` shrinks every
shape (grid 64, small convs) for a smoke run of a few minutes.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from tqdm import tqdm

from nerfrpn_jax import files
from nerfrpn_jax.models.backbones import FeatureExtractor
from nerfrpn_jax.models.conv3d import Conv3D, choose_lowering, conv3d

CONV_SHAPES = [(64, 16), (64, 32), (40, 64), (40, 256), (20, 512)]  # (grid side, channels)
CONV_SHAPES_QUICK = [(32, 16), (32, 32), (20, 64), (20, 256), (10, 512)]
LOWERINGS = ("lax", "conv2d", "im2col", "im2col_bf16")
PYTORCH_FORWARD_S = 15.4
PYTORCH_GFLOP = 3794.0
PYTORCH_MATMUL_F32 = 237.0
MODEL_VARIANTS = [("lax", False), ("auto", False), ("auto", True)]  # (lowering, mixed precision)
OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "bench_models.json")


def _time(fn, *args, repeats: int) -> tuple[float, list[float]]:
    """(compile + first run seconds, list of ``repeats`` timed runs)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return first, times


def _rel(a, b) -> float:
    return float(jnp.linalg.norm((a - b).astype(jnp.float32)) / jnp.linalg.norm(b.astype(jnp.float32)))


def matmul_peaks(n: int, repeats: int) -> dict:
    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
    f32 = jax.jit(lambda a, b: a @ b)
    bf16 = jax.jit(lambda a, b: lax.dot(a.astype(jnp.bfloat16), b.astype(jnp.bfloat16),
                                        preferred_element_type=jnp.float32))
    flop = 2.0 * n ** 3
    out = {}
    for name, fn in (("f32", f32), ("bf16_f32acc", bf16)):
        _, times = _time(fn, a, b, repeats=repeats)
        out[name] = flop / min(times) / 1e9
    return out


def conv_section(shapes, repeats: int) -> list[dict]:
    rows = []
    for side, channels in tqdm(shapes, desc="conv shapes", file=sys.stdout):
        rng = np.random.default_rng(0)
        x = jnp.asarray(rng.normal(size=(1, side, side, side, channels)), jnp.float32)
        k = jnp.asarray(rng.normal(size=(3, 3, 3, channels, channels)) / np.sqrt(27 * channels),
                        jnp.float32)
        r = jnp.asarray(rng.normal(size=x.shape[:4] + (channels,)), jnp.float32)
        flop = 2.0 * side ** 3 * 27 * channels * channels
        fns = {}
        for lowering in LOWERINGS:
            fwd = jax.jit(lambda x, k, lowering=lowering: conv3d(x, k, 1, "SAME", lowering))
            grad = jax.jit(jax.grad(lambda x, k, lowering=lowering:
                                    jnp.sum(r * conv3d(x, k, 1, "SAME", lowering)), (0, 1)))
            fns[lowering] = (fwd, grad)
        ref_y = fns["lax"][0](x, k)
        ref_dx, ref_dk = fns["lax"][1](x, k)
        times = {lw: {"fwd": [], "fwd_bwd": []} for lw in LOWERINGS}
        errors = {}
        for lowering, (fwd, grad) in fns.items():  # compile + accuracy
            y = fwd(x, k)
            dx, dk = grad(x, k)
            errors[lowering] = {"y": _rel(y, ref_y), "dx": _rel(dx, ref_dx), "dk": _rel(dk, ref_dk)}
        for _ in range(repeats):  # interleaved so load drifts hit every lowering alike
            for lowering, (fwd, grad) in fns.items():
                times[lowering]["fwd"] += _time(fwd, x, k, repeats=1)[1]
                times[lowering]["fwd_bwd"] += _time(grad, x, k, repeats=1)[1]
        for lowering in LOWERINGS:
            fwd_s = statistics.median(times[lowering]["fwd"])
            bwd_s = statistics.median(times[lowering]["fwd_bwd"])
            rows.append({
                "side": side, "channels": channels, "lowering": lowering,
                "fwd_s": fwd_s, "fwd_gflops": flop / fwd_s / 1e9,
                "fwd_bwd_s": bwd_s, "fwd_bwd_gflops": 3 * flop / bwd_s / 1e9,
                "rel_err": errors[lowering],
                "auto_f32_pick": choose_lowering(channels, channels, (3, 3, 3), (1, 1, 1)),
                "auto_mixed_pick": choose_lowering(channels, channels, (3, 3, 3), (1, 1, 1),
                                                   mixed_precision=True),
            })
    return rows


class VGGFCOS(nn.Module):
    """VGG19-FPN + FCOS head at paper widths, the model of the PyTorch reference timing."""

    lowering: str = "auto"
    mixed_precision: bool = False
    remat: bool = False

    @nn.compact
    def __call__(self, x, train: bool = False):
        from nerfrpn_jax.models.fcos_head import FCOSHead

        feats = FeatureExtractor("vgg19", fpn_channels=256, lowering=self.lowering,
                                 mixed_precision=self.mixed_precision, remat=self.remat)(x, train)
        return FCOSHead(width=256, lowering=self.lowering, mixed_precision=self.mixed_precision)(feats)


def conv_flops(model: nn.Module, x_shape) -> float:
    """2 * multiply-adds of every `Conv3D` in one forward, from abstract shapes."""
    total = []

    def count(next_fun, args, kwargs, context):
        out = next_fun(*args, **kwargs)
        module = context.module
        if isinstance(module, Conv3D) and context.method_name == "__call__":
            kernel = module.variables["params"]["kernel"]
            total.append(2.0 * np.prod(out.shape[:-1]) * np.prod(kernel.shape))
        return out

    x = jax.ShapeDtypeStruct(x_shape, jnp.float32)
    variables = jax.eval_shape(model.init, jax.random.key(0), x)
    with nn.intercept_methods(count):
        jax.eval_shape(model.apply, variables, x)
    return float(sum(total))


def _stand_in_loss(outputs) -> jax.Array:
    return sum(jnp.mean(o["cls_logits"] ** 2) + jnp.mean(o["box"] ** 2)
               + jnp.mean(o["centerness_logits"] ** 2) for o in outputs)


def _train_step(model):
    def step(variables, x):
        def loss(params):
            outs, updates = model.apply({**variables, "params": params}, x, train=True,
                                        mutable=["batch_stats"])
            return _stand_in_loss(outs), updates

        (value, updates), grads = jax.value_and_grad(loss, has_aux=True)(variables["params"])
        params = jax.tree.map(lambda p, g: p - 1e-3 * g, variables["params"], grads)
        return {"params": params, **updates}, value

    return jax.jit(step, donate_argnums=0)


def _init(model, x):
    """Parameters of the right shapes filled on the host (the init itself is not timed)."""
    rng = np.random.default_rng(0)
    shapes = jax.eval_shape(model.init, jax.random.key(0), x)

    def fill(path, leaf):
        name = path[-1].key
        if name == "kernel":
            return jnp.asarray(rng.normal(size=leaf.shape) * np.sqrt(2.0 / np.prod(leaf.shape[:-1])),
                               jnp.float32)
        return jnp.full(leaf.shape, 1.0 if name in ("scale", "var") else 0.0, leaf.dtype)

    return jax.tree_util.tree_map_with_path(fill, shapes)


def model_section(grid: int, repeats: int, train_repeats: int) -> dict:
    x_shape = (1, grid, grid, grid, 4)
    x = jnp.asarray(np.random.default_rng(1).random(x_shape), jnp.float32)
    flop = conv_flops(VGGFCOS(lowering="lax"), x_shape)
    results = {"grid": grid, "conv_gflop_forward": flop / 1e9, "variants": []}
    reference = None
    for lowering, mixed in tqdm(MODEL_VARIANTS, desc="model variants", file=sys.stdout):
        model = VGGFCOS(lowering=lowering, mixed_precision=mixed)
        variables = _init(model, x)
        fwd = jax.jit(lambda v, x: model.apply(v, x))
        first, times = _time(fwd, variables, x, repeats=repeats)
        outs = fwd(variables, x)
        if reference is None:
            reference = outs
        err = max(_rel(o[key], ref[key]) for o, ref in zip(outs, reference)
                  for key in ("cls_logits", "box", "centerness_logits"))
        step = _train_step(model)
        step_first, step_times = _time(step, _init(model, x), x, repeats=0)
        for _ in range(train_repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(step(_init(model, x), x))
            step_times.append(time.perf_counter() - t0)
        fwd_s = statistics.median(times)
        step_s = statistics.median(step_times) if step_times else step_first
        results["variants"].append({
            "lowering": lowering, "mixed_precision": mixed,
            "forward_compile_and_first_s": first, "forward_s": fwd_s, "forward_all_s": times,
            "forward_gflops": flop / fwd_s / 1e9,
            "train_step_s": step_s, "train_step_all_s": step_times or [step_first],
            "train_step_timed_without_compile": bool(step_times),
            "train_step_gflops": 3 * flop / step_s / 1e9,
            "max_rel_err_vs_lax": err,
        })
    return results


def memory_section(grid: int) -> list[dict]:
    x = jax.ShapeDtypeStruct((1, grid, grid, grid, 4), jnp.float32)
    rows = []
    for (lowering, mixed), remat in tqdm([(v, r) for v in MODEL_VARIANTS[1:] for r in (False, True)],
                                         desc="train-step memory", file=sys.stdout):
        model = VGGFCOS(lowering=lowering, mixed_precision=mixed, remat=remat)
        variables = jax.eval_shape(model.init, jax.random.key(0), x)
        mem = _train_step(model).lower(variables, x).compile().memory_analysis()
        peak = (mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes
                - mem.alias_size_in_bytes)
        rows.append({"lowering": lowering, "mixed_precision": mixed, "remat": remat,
                     "arguments_gib": mem.argument_size_in_bytes / 2 ** 30,
                     "temps_gib": mem.temp_size_in_bytes / 2 ** 30, "peak_gib": peak / 2 ** 30})
    return rows


def _print_tables(report: dict) -> None:
    peaks = report["matmul_gflops"]
    print(f"\ndevice: {report['device']}; matmul 4096^2: f32 {peaks['start']['f32']:.0f}, "
          f"bf16->f32 {peaks['start']['bf16_f32acc']:.0f} GFLOP/s (end of run: "
          f"{peaks['end']['f32']:.0f} / {peaks['end']['bf16_f32acc']:.0f})")
    if "conv" in report:
        print("\n| grid^3 x C | lowering | fwd GFLOP/s | fwd+bwd GFLOP/s | rel err y / dx / dk | auto f32 / mixed |")
        print("|---|---|---|---|---|---|")
    for r in report.get("conv", []):
        e = r["rel_err"]
        print(f"| {r['side']}^3 x {r['channels']} | {r['lowering']} | {r['fwd_gflops']:.1f} | "
              f"{r['fwd_bwd_gflops']:.1f} | {e['y']:.1e} / {e['dx']:.1e} / {e['dk']:.1e} | "
              f"{r['auto_f32_pick']} / {r['auto_mixed_pick']} |")
    if "model" in report:
        m = report["model"]
        f32_peak = peaks["start"]["f32"]
        print(f"\nVGG19-FPN + FCOS head, {m['grid']}^3 x 4, batch 1: {m['conv_gflop_forward']:.0f} conv GFLOP "
              f"per forward. PyTorch (perf-notes): {PYTORCH_FORWARD_S} s at 160^3, "
              f"{PYTORCH_GFLOP / PYTORCH_FORWARD_S:.0f} GFLOP/s = "
              f"{PYTORCH_GFLOP / PYTORCH_FORWARD_S / PYTORCH_MATMUL_F32:.2f} x its f32 matmul peak")
        print("| lowering | mixed | forward s | fwd GFLOP/s | x f32 matmul | train step s | step GFLOP/s | max rel err |")
        print("|---|---|---|---|---|---|---|---|")
        for v in m["variants"]:
            print(f"| {v['lowering']} | {v['mixed_precision']} | {v['forward_s']:.2f} | "
                  f"{v['forward_gflops']:.0f} | {v['forward_gflops'] / f32_peak:.2f} | "
                  f"{v['train_step_s']:.2f} | {v['train_step_gflops']:.0f} | {v['max_rel_err_vs_lax']:.1e} |")
    if "memory" in report:
        print(f"\nTrain-step memory (XLA memory_analysis), VGG19-FCOS {report['memory_grid']}^3 batch 1:")
        print("| lowering | mixed | remat | arguments GiB | temps GiB | peak GiB |")
        print("|---|---|---|---|---|---|")
        for r in report["memory"]:
            print(f"| {r['lowering']} | {r['mixed_precision']} | {r['remat']} | {r['arguments_gib']:.2f} | "
                  f"{r['temps_gib']:.2f} | {r['peak_gib']:.2f} |")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small shapes, one repeat (smoke run)")
    parser.add_argument("--grid", type=int, default=None, help="model grid side (default 160; quick 64)")
    parser.add_argument("--repeats", type=int, default=None, help="timed repeats (default 3; quick 1)")
    parser.add_argument("--train-repeats", type=int, default=None,
                        help="timed train steps per variant after the compiling one (default 2; quick 1)")
    parser.add_argument("--sections", default="conv,model,memory", help="comma list of conv,model,memory")
    parser.add_argument("--out", default=OUT)
    args = parser.parse_args(argv)
    grid = args.grid or (64 if args.quick else 160)
    repeats = args.repeats or (1 if args.quick else 3)
    sections = set(args.sections.split(","))
    report = {
        "device": f"{jax.devices()[0].device_kind} ({jax.default_backend()}), {os.cpu_count()} cores, "
                  f"{platform.processor() or platform.machine()}",
        "jax": jax.__version__, "quick": args.quick, "load_average_start": os.getloadavg(),
        "matmul_gflops": {"start": matmul_peaks(2048 if args.quick else 4096, repeats)},
    }
    if "conv" in sections:
        report["conv"] = conv_section(CONV_SHAPES_QUICK if args.quick else CONV_SHAPES, repeats)
    if "model" in sections:
        train_repeats = args.train_repeats if args.train_repeats is not None else (1 if args.quick else 2)
        report["model"] = model_section(grid, repeats, train_repeats)
    if "memory" in sections:
        report["memory_grid"] = grid
        report["memory"] = memory_section(grid)
    report["matmul_gflops"]["end"] = matmul_peaks(2048 if args.quick else 4096, repeats)
    report["load_average_end"] = os.getloadavg()
    _print_tables(report)
    files.write_json(args.out, report)
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
