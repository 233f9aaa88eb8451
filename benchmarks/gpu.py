"""The GPU figures in one run of at most 8 minutes: ``python -m benchmarks --gpu [--device cuda]``.

Writes ``benchmarks/results/gpu-<device>-<date>.json`` and a markdown table
beside it (``.md``). Parts, each with its own time budget (:data:`BUDGET_S`),
each guarded: a part (or a variant of one) that fails or runs out of time is
recorded with its one-line error and the others still run.

* ``train``: the paper preset's training step (forward + backward + AdamW,
  frozen ViT-B/16, bf16 autocast on a GPU) with SDPA reading the boolean mask
  and FlexAttention reading a ``BlockMask`` (``attn_implementation``, see
  :mod:`worldagen_rl.models.backbone`), each eager and ``torch.compile``d:
  median step, units/s, MFU (counted training FLOPs per unit x units/s over
  the card's published dense bf16 peak, :mod:`worldagen_rl.train.throughput`;
  an unknown card: no MFU, a note), peak memory (``torch.cuda.max_memory_allocated``).
* ``quickstart_profile``: the quickstart's step split into data, encoder,
  backbone, heads, loss/backward, optimizer (:func:`benchmarks.model.profile_training_step`).
* ``agent_step``: the cached agent step at batch 1 (paper preset, a full
  history of 2 units in the cache) against the uncached forward.
* ``ttt_scene``: one TTT scene: exploration of a shifted Lift on the CPU
  cores (one worker per exploration), adaptation (LoRA, ``loss_obs``) on the
  device; against the paper's 2 minutes per scene.
* ``ddp``: one-GPU DDP training steps under ``torchrun --nproc_per_node=1``
  (``python -m torch.distributed.run``, a subprocess).

``--quick`` shrinks every part to toy sizes (a smoke test of the whole path,
which the tests run on the CPU; ``torch.compile`` then uses the ``eager``
backend, so that no kernel is built on a loaded CPU).
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import re
import signal
import statistics
import subprocess
import sys
import threading
import time
import traceback
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
#: seconds each part may take (their sum stays under 8 minutes with the start-up)
BUDGET_S = {"train": 290, "quickstart_profile": 35, "agent_step": 25, "ttt_scene": 60, "ddp": 45}
#: the training step's variants: (attention implementation, compiled, seconds of the train budget);
#: inductor compiles the paper model's forward and backward in the compiled ones
TRAIN_VARIANTS = (("sdpa", False, 35), ("sdpa", True, 110), ("flex_attention", False, 35), ("flex_attention", True, 110))
#: what the paper reports per TTT scene (LIBERO)
PAPER_SCENE_S = 120.0


class PartTimeout(Exception):
    """A part ran past its time budget."""


@contextlib.contextmanager
def budget(seconds: float):
    """Raise :class:`PartTimeout` in the main thread once ``seconds`` have passed (SIGALRM; elsewhere no limit)."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "setitimer"):
        yield
        return

    outer = signal.getitimer(signal.ITIMER_REAL)[0]  # an enclosing budget's time left (0: none)
    limit = min(seconds, outer) if outer else seconds

    def expire(signum, frame):
        raise PartTimeout(f"ran past its budget of {limit:.0f} s")

    previous = signal.signal(signal.SIGALRM, expire)
    start = time.monotonic()
    signal.setitimer(signal.ITIMER_REAL, limit)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
        if outer:  # the enclosing budget goes on counting
            signal.setitimer(signal.ITIMER_REAL, max(outer - (time.monotonic() - start), 1e-3))


def one_line(err: BaseException) -> str:
    """``Type: first line of the message``."""
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0] if text else ''}".strip()


def guarded(fn, *args, seconds: float, **kwargs) -> dict:
    """``{"status": "ok", "seconds", "figures"}`` or ``{"status": "failed", "error"}``, within ``seconds``."""
    t0 = time.perf_counter()
    try:
        with budget(seconds):
            figures = fn(*args, **kwargs)
        return {"status": "ok", "seconds": round(time.perf_counter() - t0, 1), "figures": figures}
    except Exception as err:  # one part's failure must not hide the others
        traceback.print_exc()
        return {"status": "failed", "seconds": round(time.perf_counter() - t0, 1), "error": one_line(err)}


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def peak_memory_mb(device: torch.device) -> float | None:
    return torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None


def device_slug(device: torch.device) -> str:
    """A file-name form of the device: the card's name on a GPU, else its type.

    Examples:
        >>> device_slug(torch.device("cpu"))
        'cpu'
    """
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else device.type
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")


def _timed_steps(step, device: torch.device, steps: int, warmup: int) -> list[float]:
    for _ in range(warmup):
        step()
    sync(device)
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        step()
        sync(device)
        times.append(time.perf_counter() - t0)
    return times


# -- parts -----------------------------------------------------------------------------------------
def _train_step(forward, td, optimizer, autocast) -> None:
    """One optimiser step on every ``loss_*`` of ``forward(td)`` (a loss module, or DDP over one)."""
    with autocast:
        out = forward(td.copy())
        total = sum(out[k] for k in out.keys() if k.startswith("loss_"))
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    optimizer.step()


def train_variant(config, *, impl: str, compiled: bool, batch: int, steps: int, device: torch.device, bf16: bool,
                  flops_per_unit: float, peak: float | None, compile_backend: str) -> dict:
    """One variant of the training step: its median, units/s, MFU and peak memory."""
    import dataclasses

    from worldagen_rl.models import WorldAgen
    from worldagen_rl.objectives import WorldAgenLoss

    config = dataclasses.replace(config, attn_implementation=impl)
    torch.manual_seed(0)
    model = WorldAgen(config).to(device).train()
    loss = WorldAgenLoss(model)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=1e-4)
    td = model.dummy_input(batch=batch).to(device)
    forward = torch.compile(loss, backend=compile_backend) if compiled else loss
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16)

    def step():
        _train_step(forward, td, optimizer, autocast)

    reset_peak(device)
    t0 = time.perf_counter()
    step()  # the first step: compilation, allocations
    sync(device)
    first_s = time.perf_counter() - t0
    times = _timed_steps(step, device, steps, warmup=1)
    median = statistics.median(times)
    units_per_s = batch * config.units / median
    row = {"attn_implementation": impl, "compiled": compiled, "batch_windows": batch, "steps": steps,
           "first_step_s": first_s, "step_s_median": median, "units_per_s": units_per_s,
           "achieved_flops_per_s": units_per_s * flops_per_unit, "peak_memory_mb": peak_memory_mb(device)}
    if peak:
        row["mfu"] = units_per_s * flops_per_unit / peak
    return row


def train_part(device: torch.device, quick: bool, seconds: float) -> dict:
    """The paper preset's training step, SDPA and FlexAttention, eager and compiled."""
    from worldagen_rl.models import preset
    from worldagen_rl.train.throughput import peak_flops, train_flops_per_unit

    if quick:
        config = preset("tiny", depth=1, image_size=32, decoder_width=32)
        batch, steps = 2, 1
    else:
        config = preset("paper", freeze_encoder=True)
        batch, steps = 16, 5
    bf16 = device.type == "cuda"
    peak, source = peak_flops(device, bf16=bf16)
    flops = train_flops_per_unit(config)
    out = {"preset": "tiny (quick)" if quick else "paper (frozen ViT-B/16)", "bf16": bf16,
           "train_flops_per_unit": flops, "peak_flops": peak, "peak_source": source, "variants": {}}
    if peak is None:
        out["mfu_note"] = f"MFU omitted: {source}"
    for impl, compiled, share in TRAIN_VARIANTS:
        name = impl + ("_compiled" if compiled else "")
        out["variants"][name] = guarded(
            train_variant, config, impl=impl, compiled=compiled, batch=batch, steps=steps, device=device,
            bf16=bf16, flops_per_unit=flops, peak=peak, compile_backend="eager" if quick else "inductor",
            seconds=share,
        )
        torch._dynamo.reset()
    return out


def quickstart_profile_part(device: torch.device, quick: bool, seconds: float) -> dict:
    from benchmarks.model import profile_training_step

    if quick:
        tiny = ("model.depth=1", "model.width=32", "model.heads=2", "model.kv_heads=2", "model.head_dim=16",
                "model.mlp_width=64")
        return profile_training_step(batch=2, steps=1, episodes=3, size=32, device=str(device), overrides=tiny)
    return profile_training_step(steps=5, episodes=40, device=str(device), bf16=device.type == "cuda")


def agent_step_part(device: torch.device, quick: bool, seconds: float) -> dict:
    """The cached agent step at batch 1, a full history (units - 1) in the cache, against the uncached forward."""
    from benchmarks.model import _history
    from worldagen_rl.models import WorldAgen, preset

    config = preset("tiny", depth=1, image_size=32, decoder_width=32) if quick else preset("paper", freeze_encoder=True)
    repeats = 2 if quick else 50
    torch.manual_seed(0)
    model = WorldAgen(config).to(device).eval()
    cached, uncached = model.actor(cache=True), model.actor(cache=False)
    k = config.units - 1
    td = _history(model, cached, k, batch=1).to(device)
    saved = dict(cached._entries)

    def run_cached():
        cached._entries = dict(saved)
        cached(td.clone())

    times = {}
    for label, fn in (("cached", run_cached), ("uncached", lambda: uncached(td.clone()))):
        times[label] = statistics.median(_timed_steps(fn, device, repeats, warmup=2)) * 1e3
    cached._entries = dict(saved)
    before = cached.stats["cached"]
    a = cached(td.clone())["vla_action", "chunk"]
    if cached.stats["cached"] != before + 1:
        raise RuntimeError("the timed agent step was not served from the cache")
    b = uncached(td.clone())["vla_action", "chunk"]
    row = {"preset": "tiny (quick)" if quick else "paper", "k": k, "batch": 1, "cached_ms": times["cached"],
           "uncached_ms": times["uncached"], "speedup": times["uncached"] / times["cached"],
           "max_action_diff": float((a - b).abs().max()), "repeats": repeats}
    if device.type == "cuda":  # what waits for the device in one cached call (the actor reads one tensor back)
        import warnings

        cached._entries = dict(saved)
        sync(device)
        torch.cuda.set_sync_debug_mode("warn")
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                cached(td.clone())
        finally:
            torch.cuda.set_sync_debug_mode("default")
        row["syncs_per_cached_call"] = sum("synchroniz" in str(w.message) for w in caught)
    return row


def ttt_scene_part(device: torch.device, quick: bool, seconds: float) -> dict:
    """One TTT scene: explore a shifted Lift on the CPU cores, adapt a LoRA adapter on ``device``."""
    from torchrl.envs import ParallelEnv, SerialEnv

    from benchmarks.model import quickstart_settings
    from benchmarks.ttt import INSTRUCTION, shifted_lift, timed_exploration
    from worldagen_rl.models import WorldAgen, tiny
    from worldagen_rl.models.text import LearnedTextEncoder
    from worldagen_rl.objectives import WorldAgenLoss
    from worldagen_rl.recipe import TTTConfig
    from worldagen_rl.models import AdapterManager
    from worldagen_rl.ttt import TTTHook

    os.environ.setdefault("MUJOCO_GL", "egl")
    ttt = TTTConfig()
    size, frames, explorations, windows = (32, 24, 2, 2) if quick else (64, ttt.frames, ttt.explorations, ttt.windows)
    encoder = LearnedTextEncoder([INSTRUCTION])
    makers = shifted_lift(size, explorations)
    workers = "serial"
    env = None
    if not quick:
        try:
            env = ParallelEnv(explorations, makers)
            env.reset()
            workers = f"{explorations} processes"
        except Exception as err:  # noqa: BLE001  (fall back to one process, and say so)
            print(f"ttt_scene: ParallelEnv failed ({one_line(err)}); exploring in one process", file=sys.stderr)
            env = None
    if env is None:
        env = SerialEnv(explorations, makers)
        env.reset()
    try:
        units, explore_s, cut_s = timed_exploration(env, frames, windows, encoder, device=device)
    finally:
        if not env.is_closed:
            env.close()
    overrides, _ = quickstart_settings()
    model = WorldAgen(tiny(image_size=size, instruction_dim=encoder.dim, **overrides)).to(device).eval()
    manager = AdapterManager(model, rank=ttt.rank, alpha=ttt.alpha)
    manager.add("scene", seed=0)
    hook = TTTHook(model, mode="lora", adapters=manager)
    sync(device)
    t0 = time.perf_counter()
    hook.run_steps(WorldAgenLoss(model), units, steps=ttt.steps)
    sync(device)
    adapt_s = time.perf_counter() - t0
    scene_s = explore_s + cut_s + adapt_s
    return {"model": "tiny (quickstart settings)", "frames": frames * explorations, "windows": int(units.shape[0]),
            "explore_workers": workers, "explore_s": explore_s, "cut_s": cut_s, "adapt_s": adapt_s,
            "adapt_steps": ttt.steps, "scene_s": scene_s, "paper_scene_s": PAPER_SCENE_S,
            "under_paper": scene_s <= PAPER_SCENE_S}


def ddp_part(device: torch.device, quick: bool, seconds: float) -> dict:
    """DDP training steps in a ``torchrun --nproc_per_node=1`` subprocess."""
    payload = {"device": str(device), "quick": quick}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=1", "--standalone",
           "-m", "benchmarks.gpu", "--ddp-child", json.dumps(payload)]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=max(1.0, seconds - 2), env=env)
    lines = [line for line in proc.stdout.strip().splitlines() if line.startswith("{")]
    if proc.returncode or not lines:
        last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        raise RuntimeError(f"torchrun exit {proc.returncode}: {last}")
    return {**json.loads(lines[-1]), "wall_s_with_startup": time.perf_counter() - t0}


def ddp_child(payload: dict) -> dict:
    """Inside torchrun: one process group of one, DDP over the loss, a few timed steps."""
    import torch.distributed as dist

    from worldagen_rl.models import WorldAgen, preset
    from worldagen_rl.objectives import WorldAgenLoss

    device = torch.device(payload["device"])
    quick = payload["quick"]
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    try:
        if device.type == "cuda":
            device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
            torch.cuda.set_device(device)
        config = preset("tiny", depth=1, image_size=32, decoder_width=32) if quick else preset("paper", freeze_encoder=True)
        batch, steps = (2, 1) if quick else (16, 5)
        torch.manual_seed(0)
        model = WorldAgen(config).to(device).train()
        ddp = torch.nn.parallel.DistributedDataParallel(
            WorldAgenLoss(model), device_ids=[device.index] if device.type == "cuda" else None)
        optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
        td = model.dummy_input(batch=batch).to(device)
        autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda")

        def step():
            _train_step(ddp, td, optimizer, autocast)

        times = _timed_steps(step, device, steps, warmup=1)
        median = statistics.median(times)
        return {"world_size": dist.get_world_size(), "backend": dist.get_backend(),
                "preset": "tiny (quick)" if quick else "paper (frozen ViT-B/16)", "batch_windows": batch,
                "step_s_median": median, "units_per_s": batch * config.units / median}
    finally:
        dist.destroy_process_group()


PARTS = {"train": train_part, "quickstart_profile": quickstart_profile_part, "agent_step": agent_step_part,
         "ttt_scene": ttt_scene_part, "ddp": ddp_part}


# -- the run ---------------------------------------------------------------------------------------
def run(device: str = "cuda", quick: bool = False, only: list[str] | None = None) -> dict:
    """Every part on ``device``, each within its budget; the figures as a dict."""
    from benchmarks.__main__ import machine

    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"--device {device}: torch sees no CUDA device")
    results = {"machine": machine(), "device": str(dev), "device_name": device_slug(dev), "quick": quick,
               "date": datetime.date.today().isoformat(), "budget_s": dict(BUDGET_S), "parts": {}}
    for name, part in PARTS.items():
        if only and name not in only:
            continue
        print(f"[gpu] {name} (budget {BUDGET_S[name]:.0f} s)", flush=True)
        results["parts"][name] = guarded(part, dev, quick, BUDGET_S[name], seconds=BUDGET_S[name])
    return results


def _rows(results: dict) -> list[tuple[str, str, str]]:
    rows = []

    def fmt(v):
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    for name, part in results["parts"].items():
        if part["status"] != "ok":
            rows.append((name, "failed", part["error"]))
            continue
        figures = part["figures"]
        if name == "train":
            for variant, entry in figures["variants"].items():
                if entry["status"] != "ok":
                    rows.append((f"train {variant}", "failed", entry["error"]))
                    continue
                f = entry["figures"]
                mfu = f"{f['mfu']:.1%}" if "mfu" in f else figures.get("mfu_note", "no MFU")
                mem = f"{f['peak_memory_mb']:.0f} MiB" if f["peak_memory_mb"] is not None else "n/a (CPU)"
                rows.append((f"train {variant}", f"{f['step_s_median'] * 1e3:.1f} ms/step",
                             f"{f['units_per_s']:.0f} units/s, MFU {mfu}, peak memory {mem}, first step {f['first_step_s']:.1f} s"))
        elif name == "quickstart_profile":
            parts = ", ".join(f"{k} {v:.0%}" for k, v in figures["share"].items())
            rows.append((name, f"{figures['step_s'] * 1e3:.1f} ms/step", f"dominant: {figures['dominant']}; {parts}"))
        elif name == "agent_step":
            rows.append((name, f"{figures['cached_ms']:.2f} ms cached",
                         f"uncached {figures['uncached_ms']:.2f} ms ({figures['speedup']:.1f}x), k={figures['k']}, batch 1"))
        elif name == "ttt_scene":
            rows.append((name, f"{figures['scene_s']:.1f} s",
                         f"explore {figures['explore_s']:.1f} s ({figures['explore_workers']}), adapt "
                         f"{figures['adapt_s']:.2f} s; paper {figures['paper_scene_s']:.0f} s"))
        else:
            rows.append((name, f"{figures['step_s_median'] * 1e3:.1f} ms/step",
                         ", ".join(f"{k}={fmt(v)}" for k, v in figures.items() if k != "step_s_median")))
    return rows


def markdown(results: dict) -> str:
    """The figures as a markdown table (one row per part or training variant)."""
    head = (f"GPU figures on {results['device_name']} ({results['date']}"
            f"{', quick sizes' if results['quick'] else ''})\n\n")
    lines = ["| part | figure | detail |", "|---|---|---|"]
    lines += [f"| {a} | {b} | {c.replace('|', '/')} |" for a, b, c in _rows(results)]
    return head + "\n".join(lines) + "\n"


def write(results: dict, out: str | Path | None = None) -> Path:
    """The JSON (default ``benchmarks/results/gpu-<device>-<date>.json``) and its ``.md`` beside it."""
    path = Path(out) if out else HERE / "results" / f"gpu-{results['device_name']}-{results['date']}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=2, default=str))
    path.with_suffix(".md").write_text(markdown(results))
    return path


def main(argv: list[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--only", nargs="*", default=None, help=f"a subset of {', '.join(PARTS)}")
    parser.add_argument("--out", default=None)
    parser.add_argument("--ddp-child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.ddp_child is not None:
        print(json.dumps(ddp_child(json.loads(args.ddp_child))))
        return 0
    results = run(args.device, quick=args.quick, only=args.only)
    path = write(results, args.out)
    print(markdown(results))
    print(f"wrote {path} and {path.with_suffix('.md').name}")
    return 1 if any(p["status"] != "ok" for p in results["parts"].values()) else 0


if __name__ == "__main__":
    sys.exit(main())
