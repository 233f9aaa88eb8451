"""Attention implementations side by side: eager, SDPA with the boolean mask, FlexAttention.

Run as ``python benchmarks/attention.py [--quick]``. Prints a table and
writes ``benchmarks/results/attention.json``.

The same tiny model (same weights) built with each
``WorldAgenConfig.attn_implementation`` (see
:func:`worldagen_rl.models.backbone.attention_inputs`: SDPA reads the boolean
mixed unidirectional mask as it is, eager an additive float mask,
FlexAttention a ``BlockMask`` made by ``create_block_mask`` from the same
boolean mask), timed interleaved in one run, one thread:

* the attention op alone at the training shapes (mask prebuilt), and the
  cost of building each implementation's mask from the boolean one;
* a forward pass (``no_grad``) and a training step (forward + backward +
  AdamW) at batch 16;
* the agent step, cached and uncached, at history k = 2 (one env);
* the largest output difference from SDPA (predictions and action chunk);
* FlexAttention: the first call's wall time (``torch.compile`` of the
  kernel), and the op without ``torch.compile`` (the unfused reference
  path, which materialises the scores); an implementation that fails (FlexAttention has no backward on
  the CPU) is reported with its error, and the others still run.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._standalone import standalone  # noqa: E402

from benchmarks.growth import agent_steps, interleaved, load_average, training_step  # noqa: E402
from worldagen_rl.models import WorldAgen, tiny  # noqa: E402
from worldagen_rl.models.backbone import attention_inputs  # noqa: E402
from worldagen_rl.models.config import ATTN_IMPLEMENTATIONS  # noqa: E402
from worldagen_rl.models.mask import UnitLayout, batch_mask  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "attention.json"
PRED = (("unit", "pred", "action"), ("unit", "pred", "image"))


def _error(err: Exception) -> str:
    return f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"


def _inductor_cache_warm() -> bool:
    """Whether torch.compile's on-disk cache holds earlier compilations (the first flex call is then shorter)."""
    from torch._inductor.runtime.runtime_utils import cache_dir

    path = Path(cache_dir())
    return path.is_dir() and any(path.iterdir())


def attention_op(impl: str, batch: int, config) -> dict:
    """The attention op alone at the model's training shapes, and the cost of building its mask."""
    from torch.nn.attention.flex_attention import flex_attention

    model_layout = UnitLayout.from_config(config)
    is_pad = torch.zeros(batch, config.units, dtype=torch.bool)
    is_pad[0, 0] = True  # a padded history slot: the mask differs per row, as in training
    mask = batch_mask(model_layout, config.units, mode=config.mask, is_pad=is_pad)
    length = mask.shape[-1]
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(batch, config.heads, length, config.head_dim, generator=g) for _ in range(3))
    prepared = attention_inputs(mask, impl)
    if impl == "sdpa":
        def op():
            return torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=prepared)
    elif impl == "eager":
        def op():
            scores = q @ k.transpose(-1, -2) * config.head_dim**-0.5 + prepared
            return torch.softmax(scores, -1) @ v
    else:
        compiled = torch.compile(flex_attention)

        def op():
            return compiled(q, k, v, block_mask=prepared)
    out = {"op": op, "mask": lambda: attention_inputs(mask, impl), "length": length,
           "reference": lambda: torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=mask)}
    if impl == "flex_attention":
        import warnings

        def uncompiled():  # the unfused reference path: materialises the scores, warns once
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return flex_attention(q, k, v, block_mask=prepared)

        out["op_uncompiled"] = uncompiled
    return out


def run(quick: bool = False) -> dict:
    """Every implementation; ``quick`` uses batch 4 and few repeats."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    batch = 4 if quick else 16
    repeats, act_repeats = (2, 3) if quick else (5, 15)
    config = {impl: tiny(attn_implementation=impl) for impl in ATTN_IMPLEMENTATIONS}
    results = {"preset": "tiny", "threads": 1, "batch": batch, "units": config["sdpa"].units,
               "load_average_start": load_average(), "inductor_cache_warm": _inductor_cache_warm(),
               "implementations": {}}
    rows = results["implementations"]
    try:
        fns, ref = {}, {}
        for impl in ATTN_IMPLEMENTATIONS:
            row = rows[impl] = {"errors": {}}
            # the first call of each: FlexAttention compiles its kernel here
            op = attention_op(impl, batch, config[impl])
            row["sequence_length"] = op["length"]
            fns[impl, "mask"] = op["mask"]
            # torch.compile of FlexAttention on a CPU can fail to build its C++ kernel at some
            # shapes (torch 2.14's inductor): that is a figure too, reported with its error
            try:
                t0 = time.perf_counter()
                out = op["op"]()
                row["op_first_call_s"] = time.perf_counter() - t0
                row["op_max_diff"] = float((out - op["reference"]()).abs().max())
                fns[impl, "op"] = op["op"]
            except Exception as err:
                row["errors"]["op"] = _error(err)
            if "op_uncompiled" in op:
                row["op_uncompiled_max_diff"] = float((op["op_uncompiled"]() - op["reference"]()).abs().max())
                fns[impl, "op_uncompiled"] = op["op_uncompiled"]

            torch.manual_seed(0)
            model = WorldAgen(config[impl]).eval()
            td = ref.setdefault("td", model.dummy_input(batch=batch, seed=3))  # one batch for all
            try:
                t0 = time.perf_counter()
                with torch.no_grad():
                    pred = model(td.clone())
                row["forward_first_call_s"] = time.perf_counter() - t0
                if impl == "sdpa":
                    ref["pred"] = pred
                row["forward_max_diff"] = max(float((pred[k] - ref["pred"][k]).abs().max()) for k in PRED)

                def forward(model=model, td=td):
                    with torch.no_grad():
                        model(td.clone())

                fns[impl, "forward"] = forward
            except Exception as err:
                row["errors"]["forward"] = _error(err)
            acting = agent_steps(config[impl])
            try:
                chunk = acting["cached"]()
                row["agent_max_diff"] = float((chunk - ref["chunk"]).abs().max()) if "chunk" in ref else 0.0
                ref.setdefault("chunk", chunk)
                row["agent_cached_vs_uncached_diff"] = acting["check"]()
                fns[impl, "cached"], fns[impl, "uncached"] = acting["cached"], acting["uncached"]
            except Exception as err:
                row["errors"]["agent_step"] = _error(err)
        timed = interleaved({k: f for k, f in fns.items() if k[1] not in ("cached", "uncached")}, repeats)
        # the agent step is shorter and noisier: more repeats, still interleaved
        timed.update(interleaved({k: f for k, f in fns.items() if k[1] in ("cached", "uncached")}, act_repeats))
        # training last: a failed FlexAttention backward (none on the CPU) leaves that process's later
        # FlexAttention calls on the unfused path (measured: ~10x slower), so nothing is timed after it
        # but the implementations whose step ran
        train = {}
        for impl in ATTN_IMPLEMENTATIONS:
            step = training_step(config[impl], batch)
            try:
                step()
                train[impl, "train"] = step
            except Exception as err:  # FlexAttention on the CPU: NotImplementedError
                rows[impl]["errors"]["train"] = _error(err)
        timed.update(interleaved(train, repeats, warmup=0))
        for (impl, what), t in timed.items():
            rows[impl][f"{what}_ms"] = t["s"] * 1e3
            rows[impl][f"{what}_cpu_ms"] = t["cpu_s"] * 1e3
        for impl, row in rows.items():
            for what in ("op", "forward", "train", "cached", "uncached"):
                if f"{what}_ms" in row and f"{what}_ms" in rows["sdpa"]:
                    row[f"{what}_vs_sdpa"] = row[f"{what}_ms"] / rows["sdpa"][f"{what}_ms"]
    finally:
        torch.set_num_threads(threads)
    results["load_average_end"] = load_average()
    return results


def print_table(results: dict) -> None:
    cols = (("op", "attn op ms"), ("mask", "mask ms"), ("forward", "forward ms"), ("train", "train ms"),
            ("cached", "cached ms"), ("uncached", "uncached ms"))
    print(f"tiny preset, batch {results['batch']}, {results['units']} units, 1 thread; "
          "in brackets: time / SDPA's time")
    print(f"{'impl':<15}" + "".join(f"{label:>18}" for _, label in cols) + f"{'max |diff|':>12}{'1st call s':>12}")
    for impl, row in results["implementations"].items():
        cells = []
        for what, _ in cols:
            if f"{what}_ms" in row:
                ratio = row.get(f"{what}_vs_sdpa")
                cells.append(f"{row[f'{what}_ms']:>10.2f}" + (f" ({ratio:4.2f})" if ratio is not None else " " * 7))
            else:
                cells.append(f"{'failed':>17}")
        diff = max(row.get(k, 0.0) for k in ("op_max_diff", "forward_max_diff", "agent_max_diff"))
        first = f"{row['op_first_call_s']:>12.2f}" if "op_first_call_s" in row else f"{'-':>12}"
        print(f"{impl:<15}" + "".join(f"{c:>18}" for c in cells) + f"{diff:>12.1e}{first}")
    flex = results["implementations"].get("flex_attention", {})
    if "op_uncompiled_ms" in flex and "op_ms" in flex:
        print(f"flex_attention op without torch.compile (unfused): {flex['op_uncompiled_ms']:.2f} ms "
              f"({flex['op_uncompiled_ms'] / flex['op_ms']:.1f}x the compiled op)")
    for impl, row in results["implementations"].items():
        for what, err in row["errors"].items():
            print(f"{impl} {what}: {err}")
    print(f"1st call: torch.compile's on-disk cache {'warm' if results.get('inductor_cache_warm') else 'cold'}; "
          f"load average: {results['load_average_start']} -> {results['load_average_end']}")


def main(argv=None) -> int:
    return standalone(__doc__, run, print_table, RESULTS, argv)

if __name__ == "__main__":
    raise SystemExit(main())
