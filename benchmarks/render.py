"""Env steps per second while a policy acts: rendering every step vs only the frames it reads.

Evaluation's own path (``make_policy_env`` then ``rollout_episodes``), with
an untrained policy of the ``tiny`` preset (the CPU preset) at the recipe's
image size, cameras and unit layout (``n``, ``m``), once with
``render_all=True`` (every step renders) and once with ``render_all=False``
(the chunk executor flags the steps whose frames the policy reads: one in
``m``). Blocks of whole episodes alternate between the two envs, built once
each, so a busy moment of the shared machine falls on both; each figure is
the median over the blocks after a warm-up block, with the ratio of the
medians measured in the same run. Steps per second count the env steps of
the episodes (each runs to the horizon; the reset's settle steps, if any,
are in the time but not in the count). Beside the episode figure,
``env_only`` drives the same env with a chunk executor over random chunks
(no model), which isolates the simulator.

This module measures Lift (``recipes/lift``) in the main environment;
:mod:`benchmarks.libero` measures LIBERO with :func:`eval_rates` in its
venv. Run as ``python -m benchmarks --only render`` or ``python benchmarks/render.py [--quick]``;
writes ``benchmarks/results/render.json``.
"""

from __future__ import annotations

import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torchrl  # noqa: E402,F401  (before robosuite: see worldagen_rl.envs.libero_env)
import torch  # noqa: E402
from tensordict.nn import TensorDictModule  # noqa: E402

from worldagen_rl.models import WorldAgen  # noqa: E402
from worldagen_rl.models.config import tiny  # noqa: E402
from worldagen_rl.policy import WorldAgenPolicy  # noqa: E402
from worldagen_rl.recipe import load_recipe  # noqa: E402
from worldagen_rl.acting.rollout import rollout_episodes  # noqa: E402
from worldagen_rl.acting.policy_env import make_policy_env  # noqa: E402
from worldagen_rl.transforms.multistep import UnitChunkExecutor  # noqa: E402

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results" / "render.json"
RECIPES = HERE.parent / "recipes"
MODES = ("every_step", "only_read")


def recipe_units(recipe: Path) -> dict:
    """The image size, cameras and unit layout a pretraining recipe trains with.

    Examples:
        >>> recipe_units(RECIPES / "libero_10" / "pretrain.yaml")["m"]
        3
    """
    cfg = load_recipe(recipe, [])
    return {"task": cfg.env.name, "size": int(cfg.env.size), "cameras": list(cfg.env.cameras),
            "n": int(cfg.model.n), "m": int(cfg.model.m), "units": int(cfg.model.units), "recipe": str(recipe.relative_to(HERE.parent))}


def tiny_policy(size: int, n: int, m: int, units: int, state_dim: int = 7, action_dim: int = 7) -> WorldAgenPolicy:
    """An untrained policy of the tiny preset over two cameras at ``size`` px."""
    torch.manual_seed(0)
    config = tiny(image_size=size, n=n, m=m, units=units, instruction_dim=4, state_dim=state_dim, action_dim=action_dim)

    def stat(dim):
        return {"min": -torch.ones(dim), "max": torch.ones(dim), "mean": torch.zeros(dim), "std": torch.ones(dim)}

    return WorldAgenPolicy(WorldAgen(config).eval(), stats={"observation/state": stat(state_dim), "action": stat(action_dim)},
                           vocabulary=["an instruction", "another"])


def _random_executor(policy: WorldAgenPolicy, actor: UnitChunkExecutor) -> UnitChunkExecutor:
    """The executor of ``actor``'s clock and render flags over random chunks (no model)."""
    c = policy.config
    g = torch.Generator().manual_seed(0)

    def chunks(step_count):
        return torch.rand(*step_count.shape[:-1], c.m, c.action_dim, generator=g) * 2 - 1

    random = TensorDictModule(chunks, in_keys=["step_count"], out_keys=[("vla_action", "chunk")])
    return UnitChunkExecutor(random, n=c.n, m=c.m, reads=actor.reads)


def eval_rates(task: str, *, size: int, cameras, n: int, m: int, units: int, horizon: int, episodes: int,
               repeats: int, extra: list[str] | None = None, env_only_steps: int = 0) -> dict:
    """Steps per second of whole evaluation episodes in ``task``, rendering every step and only what is read.

    Args:
        task: a registered env name.

    Keyword Args:
        size, cameras: the env's images (``cameras`` ``[]``: the env's defaults).
        n, m, units: the policy's unit layout.
        horizon: env steps per episode (the recipe's ``env.horizon``).
        episodes: episodes per block.
        repeats: measured blocks per mode (after one warm-up block).
        extra: more recipe overrides.
        env_only_steps: steps per block of the random-chunk executor (0: not measured).
    """
    policy = tiny_policy(size, n, m, units)
    cfg = load_recipe(None, [f"env.name={task}", f"env.size={size}", f"env.horizon={horizon}", "eval.workers=1",
                             f"env.cameras=[{','.join(cameras)}]", *(extra or [])])
    built, pairs = {}, {}
    try:
        for mode in MODES:
            t0 = time.perf_counter()
            pairs[mode] = make_policy_env(cfg, policy, task, seed=0, render_all=mode == "every_step")
            built[mode] = round(time.perf_counter() - t0, 1)
        rates = {mode: [] for mode in MODES}
        env_rates = {mode: [] for mode in MODES}
        steps = episodes * horizon
        for block in range(repeats + 1):
            for mode in (MODES if block % 2 == 0 else MODES[::-1]):
                env, actor = pairs[mode]
                start = time.perf_counter()
                with torch.no_grad():
                    rollout_episodes(env, actor, episodes, frames_per_batch=steps, progress=False)
                rate = steps / (time.perf_counter() - start)
                if env_only_steps:
                    driver = _random_executor(policy, actor)
                    start = time.perf_counter()
                    env.rollout(env_only_steps, driver, break_when_any_done=False)
                    env_rate = env_only_steps / (time.perf_counter() - start)
                if block:  # the first block warms up (numba, GL contexts, the model's first calls)
                    rates[mode].append(round(rate, 2))
                    if env_only_steps:
                        env_rates[mode].append(round(env_rate, 2))
    finally:
        for env, _ in pairs.values():
            env.close()
    out = {"task": task, "size": size, "cameras": list(cameras), "n": n, "m": m, "units": units, "horizon": horizon,
           "episodes_per_block": episodes, "policy": "tiny preset, untrained", "build_s": built}
    for mode in MODES:
        out[mode] = {"steps_per_s": statistics.median(rates[mode]), "blocks": rates[mode]}
        if env_only_steps:
            out[mode]["env_only_steps_per_s"] = statistics.median(env_rates[mode])
            out[mode]["env_only_blocks"] = env_rates[mode]
    out["ratio"] = round(out["only_read"]["steps_per_s"] / out["every_step"]["steps_per_s"], 2)
    if env_only_steps:
        out["env_only_ratio"] = round(out["only_read"]["env_only_steps_per_s"] / out["every_step"]["env_only_steps_per_s"], 2)
    return out


def run(quick: bool = False) -> dict:
    """Lift's evaluation steps per second, both ways, at ``recipes/lift``'s units and cameras."""
    torch.set_num_threads(1)
    units = recipe_units(RECIPES / "lift" / "pretrain.yaml")
    horizon, episodes, repeats = (30, 1, 2) if quick else (60, 2, 3)
    load_start = os.getloadavg()
    lift = eval_rates(units["task"], size=units["size"], cameras=units["cameras"], n=units["n"], m=units["m"],
                      units=units["units"], horizon=horizon, episodes=episodes, repeats=repeats,
                      env_only_steps=horizon)
    lift["recipe"] = units["recipe"]
    return {"quick": quick, "lift": lift, "load_average_start": load_start, "load_average_end": os.getloadavg(),
            "cpu_count": os.cpu_count()}


def print_table(results: dict) -> None:
    for name, row in results.items():
        if not isinstance(row, dict) or "ratio" not in row:
            continue
        for mode in MODES:
            extra = f", env only {row[mode]['env_only_steps_per_s']:.1f}" if "env_only_steps_per_s" in row[mode] else ""
            print(f"{row['task']:24s} m={row['m']} {row['size']} px {mode:10s} {row[mode]['steps_per_s']:6.1f} steps/s "
                  f"(blocks {row[mode]['blocks']}){extra}")
        print(f"{row['task']:24s} only what is read / every step: {row['ratio']:.2f}")


if __name__ == "__main__":
    from benchmarks._standalone import standalone

    sys.exit(standalone(__doc__, run, print_table, RESULTS))
