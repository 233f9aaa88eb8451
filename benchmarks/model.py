"""Model figures: training units/s and MFU, agent-step latency cached and uncached.

Run as ``python benchmarks/model.py [--quick]``. Prints a table and writes
``benchmarks/results/model.json``.

* Training step: forward + backward + AdamW step of ``WorldAgenLoss`` on
  random windows of ``units`` units; units/s = windows/s x units (median of
  timed steps after warm-up).
* MFU: the step's matmul FLOPs (forward and backward, counted by
  ``FlopCounterMode`` on the meta device: every mm / addmm / bmm /
  convolution / attention, 2 per multiply-add) per second, against this
  machine's fp32 matmul rate *at the model's own matrix sizes*: every
  mm / addmm / bmm / convolution the same step issues on the CPU is recorded
  with its shapes and replayed alone, and the rate is their FLOPs over their
  time. MFU < 100% is then the cost of everything that is not a matmul
  (norms, activations, rotary, copies, Python) and of small-matrix
  inefficiency that the replay does not share.
* Feature cache (paper preset, frozen ViT-B): the same step reading the
  frozen encoder's precomputed tokens instead of pixels; the speed-up.
* Quickstart: the same training step at the settings ``worldagen quickstart``
  trains (the tiny preset with 16 resampler tokens and the 3x3 conv stem,
  batch 64: :func:`quickstart_settings`), beside the presets, and its profile
  (:func:`profile_training_step`): the real pretraining pipeline (window
  sampler, training transforms, loss, AdamW) on a synthetic store, each step
  split into data, encoder, backbone, heads, other forward (mask, positions),
  loss/backward and optimizer, timed with a device sync at each boundary,
  median over steps; the table names the part that dominates.
* Agent step: one env (batch 1), history k = 1, 3, 6 (a context of k + 1
  units), the cached step (history already in the cache) and the uncached
  full forward, calls interleaved, median milliseconds; world step off (the
  acting default). Beside them the full forward of the current unit alone:
  one unit of compute, the least an exact cached step can cost, so
  uncached / one unit bounds the cache's speed-up (``speedup_bound``).
  ``benchmarks/cache_bound.py`` asks how far that bound moves with the
  batch and with a compiled forward.

Timings on a shared 2-core machine are noisy: medians, with every ratio
measured in the same run, and beside each wall-clock figure the process's
CPU time (``time.process_time``), which other jobs on the machine do not
inflate as much (per CPU-second figures).
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode

if __package__ in (None, ""):  # run as a script: the repo root holds the benchmarks package
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._standalone import standalone  # noqa: E402
from torch.utils._pytree import tree_map

from worldagen_rl.models import WorldAgen, preset
from worldagen_rl.objectives import WorldAgenLoss

RESULTS = Path(__file__).resolve().parent / "results" / "model.json"
_MATMULS = ("mm", "addmm", "bmm", "convolution", "convolution_backward")


class _MatmulRecorder(TorchDispatchMode):
    """Records the shapes of every matmul-like op issued while active."""

    def __init__(self):
        super().__init__()
        self.ops: dict[tuple, list] = {}

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        if func.overloadpacket.__name__ in _MATMULS:
            spec = lambda t: ("T", tuple(t.shape), t.dtype) if isinstance(t, torch.Tensor) else t  # noqa: E731
            sig = (func, repr(tree_map(spec, args)), repr(tree_map(spec, kwargs)))
            entry = self.ops.setdefault(sig, [func, tree_map(spec, args), tree_map(spec, kwargs), 0])
            entry[3] += 1
        return out


def _materialise(spec):
    if isinstance(spec, tuple) and len(spec) == 3 and spec[0] == "T":
        return torch.randn(spec[1], dtype=spec[2]) if spec[2].is_floating_point else torch.zeros(spec[1], dtype=spec[2])
    return spec


def matmul_rate(ops: dict, repeats: int = 3) -> dict:
    """Replay recorded matmuls alone: their FLOPs, time and rate (FLOP/s)."""
    from torch.utils.flop_counter import FlopCounterMode

    flops, seconds = 0, 0.0
    for func, args, kwargs, count in ops.values():
        is_leaf = lambda x: isinstance(x, tuple) and len(x) == 3 and x[0] == "T"  # noqa: E731
        real_args = tree_map(_materialise, args, is_leaf=is_leaf)
        real_kwargs = tree_map(_materialise, kwargs, is_leaf=is_leaf)
        counter = FlopCounterMode(display=False)
        with counter:
            func(*real_args, **real_kwargs)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            func(*real_args, **real_kwargs)
            times.append(time.perf_counter() - t0)
        flops += counter.get_total_flops() * count
        seconds += statistics.median(times) * count
    return {"flops": flops, "seconds": seconds, "rate": flops / max(seconds, 1e-12)}


def _step_fn(model, loss, optimizer, batch):
    def step():
        out = loss(batch.copy())
        total = sum(out[k] for k in out.keys() if k.startswith("loss_"))
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()

    return step


def _with_features(model, td):
    """The batch with the frozen encoder's features in place of the pixels (a feature cache)."""
    td = td.clone()
    feats = model.image_features({cam: td["unit", "observation", cam] for cam in model.config.cameras})
    for cam, value in feats.items():
        td["unit", "features", cam] = value
        del td["unit", "observation", cam]
    return td


def _meta_step_flops(config, batch: int, features: bool = False) -> int:
    """Forward + backward matmul FLOPs of one training step (meta device)."""
    from torch.utils.flop_counter import FlopCounterMode

    with torch.device("meta"):
        model = WorldAgen(config)
    loss = WorldAgenLoss(model)
    td = model.dummy_input(batch=batch).to("meta")
    if features:
        td = _with_features(model, td)
    counter = FlopCounterMode(display=False)
    with counter:
        out = loss(td)
        sum(out[k] for k in out.keys() if k.startswith("loss_")).backward()
    return int(counter.get_total_flops())


def quickstart_settings() -> tuple[dict, int]:
    """The model settings and the batch ``worldagen quickstart`` trains with.

    Read from its recipe (``recipes/lift/quickstart.yaml``): the model keys it
    sets away from the schema's defaults, so the benchmarks follow the shipped
    settings when they change.

    Examples:
        >>> quickstart_settings()
        ({'encoder_kernel': 3, 'resampler_tokens': 16}, 64)
    """
    from worldagen_rl.recipe import load_recipe, recipe_dict
    from worldagen_rl.app.jobs import quickstart_recipe

    cfg, default = load_recipe(quickstart_recipe()), load_recipe(None)
    overrides = {k: v for k, v in recipe_dict(cfg.model).items() if v != getattr(default.model, k)}
    return overrides, cfg.data.batch_size


def training_consumption(quick: bool = False) -> dict:
    """What a real optimiser step at the quickstart's settings consumes: windows/s and units/s.

    The data benchmarks (``store``, ``units``) compare their rates with this,
    measured in the same run (same machine, same load). ``quick``: batch 8,
    one timed step (a smoke test, not the figure).
    """
    overrides, batch = quickstart_settings()
    batch = 8 if quick else batch
    row = train_figures("tiny", batch=batch, steps=1 if quick else 5, warmup=1, mfu=False, **overrides)
    return {
        "settings": "quickstart (tiny, " + ", ".join(f"{k}={v}" for k, v in overrides.items()) + ")",
        "batch_windows": batch, "threads": torch.get_num_threads(),
        **{k: row[k] for k in ("step_s_median", "windows_per_s", "units_per_s", "units_per_window")},
    }


def train_figures(name: str, batch: int, steps: int, warmup: int = 2, features: bool = False, mfu: bool = True,
                  **overrides) -> dict:
    config = preset(name, **overrides)
    torch.manual_seed(0)
    model = WorldAgen(config).train()
    loss = WorldAgenLoss(model)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=1e-4)
    td = model.dummy_input(batch=batch)
    if features:
        td = _with_features(model, td)
    step = _step_fn(model, loss, optimizer, td)
    for _ in range(warmup):
        step()
    times, cpu = [], []
    for _ in range(steps):
        t0, c0 = time.perf_counter(), time.process_time()
        step()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    median = statistics.median(times)
    cpu_median = statistics.median(cpu)
    timing = {
        "preset": name, "overrides": overrides, "input": "features" if features else "pixels",
        "batch_windows": batch, "units_per_window": config.units, "step_s_median": median,
        "units_per_s": batch * config.units / median, "step_cpu_s_median": cpu_median,
        "units_per_cpu_s": batch * config.units / cpu_median, "windows_per_s": batch / median,
    }
    if not mfu:
        return timing
    recorder = _MatmulRecorder()
    with recorder:
        step()
    rate = matmul_rate(recorder.ops)
    flops = _meta_step_flops(config, batch, features)
    achieved = flops / median
    return {
        **timing,
        "step_matmul_flops": flops,
        "achieved_flops_per_s": achieved,
        "matmul_rate_at_model_sizes_flops_per_s": rate["rate"],
        "mfu": achieved / rate["rate"],
    }


def feature_cache_figures(name: str = "paper", steps: int = 2, **overrides) -> dict:
    """Training steps from pixels and from the frozen encoder's cached features, interleaved."""
    config = preset(name, freeze_encoder=True, **overrides)
    torch.manual_seed(0)
    model = WorldAgen(config).train()
    loss = WorldAgenLoss(model)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    pixels = model.dummy_input(batch=1)
    fns = {"pixels": _step_fn(model, loss, optimizer, pixels),
           "features": _step_fn(model, loss, optimizer, _with_features(model, pixels))}
    for fn in fns.values():
        fn()
    wall, cpu = {k: [] for k in fns}, {k: [] for k in fns}
    for _ in range(steps):
        for label, fn in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            wall[label].append(time.perf_counter() - t0)
            cpu[label].append(time.process_time() - c0)
    out = {"preset": name, "batch_windows": 1}
    for label in fns:
        out[f"{label}_step_s"] = statistics.median(wall[label])
        out[f"{label}_step_cpu_s"] = statistics.median(cpu[label])
        out[f"{label}_step_matmul_flops"] = _meta_step_flops(config, 1, features=label == "features")
    out["speedup"] = out["pixels_step_s"] / out["features_step_s"]
    out["speedup_cpu"] = out["pixels_step_cpu_s"] / out["features_step_cpu_s"]
    return out


def agent_step_figures(name: str, ks=(1, 3, 6), repeats: int = 10, batch: int = 1, **overrides) -> list[dict]:
    rows = []
    for k in ks:
        config = preset(name, units=k + 1, **overrides)
        torch.manual_seed(0)
        model = WorldAgen(config).eval()
        cached, uncached = model.actor(cache=True), model.actor(cache=False)
        td = _history(model, cached, k, batch=batch)
        saved = dict(cached._entries)

        def run_cached():
            cached._entries = dict(saved)
            cached(td.clone())

        def run_uncached():
            uncached(td.clone())

        # the current unit alone (its episode's first unit): the compute of one unit, which
        # is the least an exact cached step can cost; uncached / this bounds the speed-up
        alone = current_unit_alone(td)

        def run_one_unit():
            uncached(alone.clone())

        fns = (("cached", run_cached), ("uncached", run_uncached), ("one_unit", run_one_unit))
        samples = {label: [] for label, _ in fns}
        cpu_samples = {label: [] for label, _ in fns}
        for _, fn in fns:
            fn()
        # interleaved, so that a change of load on a shared machine hits both alike
        for _ in range(repeats):
            for label, fn in fns:
                t0, c0 = time.perf_counter(), time.process_time()
                fn()
                samples[label].append(time.perf_counter() - t0)
                cpu_samples[label].append(time.process_time() - c0)
        times = {label: statistics.median(v) * 1e3 for label, v in samples.items()}
        cpu = {label: statistics.median(v) * 1e3 for label, v in cpu_samples.items()}
        cached._entries = dict(saved)
        before = dict(cached.stats)
        a = cached(td.clone())["vla_action", "chunk"]
        assert cached.stats["cached"] == before["cached"] + batch, "the timed step was not served from the cache"
        b = uncached(td.clone())["vla_action", "chunk"]
        rows.append({
            "preset": name, "k": k, "batch": batch, "cached_ms": times["cached"], "uncached_ms": times["uncached"],
            "speedup": times["uncached"] / times["cached"], "max_action_diff": float((a - b).abs().max()),
            "cached_cpu_ms": cpu["cached"], "uncached_cpu_ms": cpu["uncached"],
            "speedup_cpu": cpu["uncached"] / cpu["cached"],
            "one_unit_ms": times["one_unit"], "speedup_bound": times["uncached"] / times["one_unit"],
        })
    return rows


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class _Regions:
    """Wall time spent in wrapped methods, with a device sync at both ends (forward only)."""

    def __init__(self, device: torch.device):
        self.device, self.seconds = device, {}

    def wrap(self, owner, attr: str, region: str) -> None:
        inner = getattr(owner, attr)

        def timed(*args, **kwargs):
            _sync(self.device)
            t0 = time.perf_counter()
            out = inner(*args, **kwargs)
            _sync(self.device)
            self.seconds[region] = self.seconds.get(region, 0.0) + time.perf_counter() - t0
            return out

        setattr(owner, attr, timed)


def synthetic_demos(path: Path, episodes: int, steps: int, size: int = 64) -> Path:
    """A store shaped like the quickstart's Lift demonstrations (two cameras, state, actions)."""
    from tensordict import TensorDict

    from worldagen_rl.data.store import TrajectoryStore

    g = torch.Generator().manual_seed(0)
    store = TrajectoryStore.create(path, env="robosuite/Lift", cameras=["image", "wrist_image"], image_size=size)
    for e in range(episodes):
        action = torch.rand(steps, 7, generator=g) * 2 - 1
        image = torch.randint(0, 256, (steps, 3, size, size), dtype=torch.uint8, generator=g)
        episode = TensorDict({
            ("observation", "image"): image, ("observation", "wrist_image"): image.flip(-1),
            ("observation", "state"): torch.cumsum(action, 0) * 0.01, "action": action,
            "success": torch.zeros(steps, 1, dtype=torch.bool),
        }, batch_size=[steps])
        episode.set_non_tensor("language_instruction", "lift the red cube")
        store.add_episode(episode, seed=e, success=True)
    store.close()
    return path


#: the parts of a profiled training step, in the order they run
PROFILE_PARTS = ("data", "encoder", "backbone", "heads", "other_forward", "loss_backward", "optimizer")


def profile_training_step(batch: int | None = None, steps: int = 5, *, device: str = "cpu", bf16: bool = False,
                          episodes: int = 40, size: int = 64, overrides: tuple[str, ...] = ()) -> dict:
    """The quickstart's training step split into its parts (seconds, median over ``steps``).

    The step is pretraining's own (``build_training``: window sampler, training
    transforms, ``WorldAgenLoss``, AdamW) at the quickstart's recipe settings
    on a synthetic store. ``encoder`` is every token embedding (images, state,
    actions, instruction), ``heads`` the action and world heads,
    ``other_forward`` the rest of the model's forward (mask, positions),
    ``loss_backward`` the loss terms outside the model and the backward pass.
    """
    import shutil
    import tempfile

    from worldagen_rl.recipe import load_recipe
    from worldagen_rl.train.factory import build_training
    from worldagen_rl.app.jobs import quickstart_recipe

    root = Path(tempfile.mkdtemp(prefix="profile_"))
    try:
        store = synthetic_demos(root / "demos", episodes, 40, size)
        args = [f"out_dir={root / 'run'}", f"data.store={store}", "logger.backend=", f"env.size={size}",
                f"train.device={device}", *overrides] + ([f"data.batch_size={batch}"] if batch else [])
        cfg = load_recipe(quickstart_recipe(), args)
        torch.manual_seed(0)
        parts = build_training(cfg)
        dev = torch.device(device)
        model, loss = parts.model.to(dev).train(), parts.loss
        params = [p for p in model.parameters() if p.requires_grad]
        optimizer = torch.optim.AdamW(params, lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
        regions = _Regions(dev)
        regions.wrap(model, "run", "forward")
        regions.wrap(model, "embed", "encoder")
        regions.wrap(model.backbone, "forward", "backbone")
        for head in ("decode_actions", "decode_observations"):
            regions.wrap(model, head, "heads")
        if model.config.vector_dim:
            regions.wrap(model.vector_head, "forward", "heads")
        autocast = torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16)
        samples = []
        for i in range(steps + 1):  # the first step warms up (allocations, lazy inits)
            regions.seconds = {}
            _sync(dev)
            t0 = time.perf_counter()
            td = parts.next_batch().to(dev)
            _sync(dev)
            t1 = time.perf_counter()
            with autocast:
                out = loss(td)
                total = sum(out[k] for k in out.keys() if k.startswith("loss_"))
            _sync(dev)
            t2 = time.perf_counter()
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(params, cfg.optim.clip_grad)
            _sync(dev)
            t3 = time.perf_counter()
            optimizer.step()
            _sync(dev)
            t4 = time.perf_counter()
            r = regions.seconds
            inner = r.get("encoder", 0.0) + r.get("backbone", 0.0) + r.get("heads", 0.0)
            sample = {"data": t1 - t0, "encoder": r.get("encoder", 0.0), "backbone": r.get("backbone", 0.0),
                      "heads": r.get("heads", 0.0), "other_forward": r["forward"] - inner,
                      "loss_backward": (t2 - t1 - r["forward"]) + (t3 - t2), "optimizer": t4 - t3}
            if i:
                samples.append(sample)
        median = {part: statistics.median(s[part] for s in samples) for part in PROFILE_PARTS}
        step_s = sum(median.values())
        dominant = max(median, key=median.get)
        return {
            "settings": "quickstart", "device": device, "bf16": bf16, "batch_windows": cfg.data.batch_size,
            "units_per_window": cfg.model.units, "steps": steps, "threads": torch.get_num_threads(),
            "seconds": median, "share": {part: v / step_s for part, v in median.items()},
            "step_s": step_s, "units_per_s": cfg.data.batch_size * cfg.model.units / step_s, "dominant": dominant,
        }
    finally:
        shutil.rmtree(root, ignore_errors=True)


def current_unit_alone(td):
    """The last unit of a UnitHistory-like view as its episode's first: one unit of compute."""
    alone = td.clone()
    alone["unit"] = td["unit"][:, -1:].clone()
    alone["unit", "is_first"][:] = True
    return alone


def _history(model, actor, k: int, batch: int = 1):
    """A [batch, k+1] UnitHistory-like view whose first k units are in ``actor``'s cache."""
    c = model.config
    td = model.dummy_input(batch=batch, units=k + 1, seed=1).to(next(model.parameters()).device)
    td["unit", "is_first"][:, 0] = True
    td["unit", "action_is_pad"][:, 0, c.n :] = True
    for j in range(k):
        part = td.clone()
        part["unit"] = td["unit"][:, : j + 1].clone()
        part["unit", "action"][:, j] = 0
        chunk = actor(part)["vla_action", "chunk"]
        executed = chunk.clone()
        if j == 0:
            executed[:, c.n :] = 0
        td["unit", "action"][:, j] = executed
    td["unit", "action"][:, k] = 0
    return td


def run(quick: bool = False) -> dict:
    """All figures; ``quick`` runs the tiny preset at small sizes only.

    Training runs at 1 and 2 threads (on a machine shared with other jobs a
    second thread can be slower than one); acting at 1 thread (one env: its
    matrices are too small to share).
    """
    default_threads = torch.get_num_threads()
    results = {"train": [], "agent_step": []}
    quickstart, quickstart_batch = quickstart_settings()
    for threads in (1, 2):
        torch.set_num_threads(threads)
        row = train_figures("tiny", batch=16 if quick else 64, steps=3 if quick or threads == 2 else 6)
        row["threads"] = threads
        results["train"].append(row)
        print("train", json.dumps(row), flush=True)
        # the model users run: the quickstart's settings at its batch
        row = train_figures("tiny", batch=8 if quick else quickstart_batch, steps=1 if quick else 4,
                            warmup=1, **quickstart)
        row.update(threads=threads, settings="quickstart")
        results["train"].append(row)
        print("train", json.dumps(row), flush=True)
    torch.set_num_threads(default_threads)
    results["quickstart_profile"] = profile_training_step(batch=8 if quick else None, steps=2 if quick else 5,
                                                          episodes=8 if quick else 40)
    print("quickstart_profile", json.dumps(results["quickstart_profile"]), flush=True)
    torch.set_num_threads(1)
    results["agent_step"] += agent_step_figures("tiny", repeats=5 if quick else 200)
    for row in agent_step_figures("tiny", ks=(3,) if quick else (1, 3, 6), repeats=5 if quick else 200, **quickstart):
        results["agent_step"].append({**row, "settings": "quickstart"})
    if not quick:
        torch.set_num_threads(1)  # one thread: on a shared machine a second one mostly waits
        row = train_figures("paper", batch=1, steps=1, warmup=1, freeze_encoder=True)
        row["threads"] = 1
        results["train"].append(row)
        print("train", json.dumps(row), flush=True)
        results["feature_cache"] = feature_cache_figures("paper")
        print("feature_cache", json.dumps(results["feature_cache"]), flush=True)
        results["agent_step"] += agent_step_figures("paper", repeats=2, freeze_encoder=True)
    torch.set_num_threads(default_threads)
    tiny_train = max((r for r in results["train"] if r["preset"] == "tiny" and "settings" not in r),
                     key=lambda r: r["units_per_s"])
    k3 = next(r for r in results["agent_step"]
              if r["preset"] == "tiny" and r["k"] == 3 and r["batch"] == 1 and "settings" not in r)
    results["targets"] = {
        "tiny_mfu_ge_0.15": tiny_train["mfu"] >= 0.15,
        "tiny_cached_k3_le_10ms": k3["cached_ms"] <= 10.0,
        "tiny_cached_k3_speedup_ge_2": k3["speedup"] >= 2.0,
    }
    try:
        results["load_average"] = list(__import__("os").getloadavg())
    except OSError:
        pass
    return results


def print_table(results: dict) -> None:
    print(f"{'model':<11}{'input':>9}{'thr':>4}{'batch':>6}{'units/s':>10}{'units/CPU-s':>12}{'GFLOP/s':>10}"
          f"{'matmul GFLOP/s':>16}{'MFU':>7}")
    for r in results["train"]:
        print(f"{r.get('settings', r['preset']):<11}{r['input']:>9}{r['threads']:>4}{r['batch_windows']:>6}{r['units_per_s']:>10.1f}"
              f"{r['units_per_cpu_s']:>12.1f}{r['achieved_flops_per_s'] / 1e9:>10.1f}"
              f"{r['matmul_rate_at_model_sizes_flops_per_s'] / 1e9:>16.1f}{r['mfu']:>7.1%}")
    if "quickstart_profile" in results:
        print_profile(results["quickstart_profile"])
    print(f"\n{'model':<11}{'k':>3}{'batch':>6}{'cached ms':>11}{'uncached ms':>13}{'speed-up':>10}{'CPU ms c/u':>16}"
          f"{'CPU speed-up':>14}{'1 unit ms':>11}{'bound':>7}{'max |diff|':>12}")
    for r in results["agent_step"]:
        print(f"{r.get('settings', r['preset']):<11}{r['k']:>3}{r['batch']:>6}{r['cached_ms']:>11.2f}{r['uncached_ms']:>13.2f}{r['speedup']:>10.2f}"
              f"{r['cached_cpu_ms']:>8.2f}/{r['uncached_cpu_ms']:<7.2f}{r['speedup_cpu']:>14.2f}"
              f"{r['one_unit_ms']:>11.2f}{r['speedup_bound']:>7.2f}{r['max_action_diff']:>12.2e}")
    if "feature_cache" in results:
        fc = results["feature_cache"]
        print(f"\npaper training step, cached features vs pixels: {fc['speedup']:.2f}x wall "
              f"({fc['pixels_step_s']:.1f} s -> {fc['features_step_s']:.1f} s), {fc['speedup_cpu']:.2f}x CPU time")
    print("\ntargets:", results["targets"], " load average:", results.get("load_average"))


def print_profile(profile: dict) -> None:
    """The profiled step's parts: median seconds and share, the dominant part named."""
    print(f"\nquickstart training step profile ({profile['device']}, batch {profile['batch_windows']}, "
          f"{profile['threads']} threads, median of {profile['steps']} steps: {profile['step_s']:.3f} s, "
          f"{profile['units_per_s']:.0f} units/s)")
    print(f"{'part':<15}{'seconds':>10}{'share':>8}")
    for part in PROFILE_PARTS:
        mark = "  <- dominates" if part == profile["dominant"] else ""
        print(f"{part:<15}{profile['seconds'][part]:>10.4f}{profile['share'][part]:>8.1%}{mark}")


def main(argv=None) -> int:
    return standalone(__doc__, run, print_table, RESULTS, argv)

if __name__ == "__main__":
    raise SystemExit(main())
