"""The benchmark suite runs at --quick sizes and writes well-formed figures (no timing assertions)."""

import json
import math
import numbers
from pathlib import Path

import pytest
import torch

from benchmarks.__main__ import BENCHMARKS, QUICK, main, selection


def _numbers(value):
    if isinstance(value, dict):
        for sub in value.values():
            yield from _numbers(sub)
    elif isinstance(value, list):
        for sub in value:
            yield from _numbers(sub)
    elif isinstance(value, numbers.Number) and not isinstance(value, bool):
        yield value


@pytest.mark.slow
@pytest.mark.timeout(1800)
@pytest.mark.parametrize("name", ["units", "model", "cache_bound", "sliding_cache", "store", "growth", "attention",
                                  "control", "memory"])
def test_quick_benchmark_writes_figures(tmp_path, name, capsys):
    out = tmp_path / "results.json"
    published = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / f"{name}.json"
    before = published.read_bytes() if published.exists() else None
    assert main(["--quick", "--only", name, "--out", str(out)]) == 0
    results = json.loads(out.read_text())
    assert results["quick"] is True and results["machine"]["torch"]
    entry = results["benchmarks"][name]
    assert entry["status"] == "ok", entry
    figures = list(_numbers(entry["figures"]))
    assert figures and all(math.isfinite(v) for v in figures)
    assert "figure" in capsys.readouterr().out
    if name in ("store", "units"):  # the data rate over the training step's, measured in the same run
        training = entry["figures"]["training"]
        assert training["settings"].startswith("quickstart") and training["windows_per_s"] > 0
        rate, per = (training["units_per_s"], "units_per_s") if name == "units" else (training["windows_per_s"], "windows_per_s")
        rows = entry["figures"]["rows" if name == "units" else "windows"]
        assert all(r["over_training"] == round(r[per] / rate, 1) for r in rows)
        assert isinstance(entry["figures"]["over_training_ge_5"], bool)
    after = published.read_bytes() if published.exists() else None
    assert after == before, "a quick run overwrote the published full-size figures"


def test_quick_runs_a_subset_and_only_runs_what_it_names():
    assert set(QUICK) < set(BENCHMARKS) and {"growth", "attention", "control", "memory"} <= set(QUICK)
    assert selection(None, quick=False) == list(BENCHMARKS)
    assert selection(None, quick=True) == list(QUICK)
    assert selection(["envs", "memory"], quick=True) == ["envs", "memory"]


def test_unknown_benchmark_is_refused():
    with pytest.raises(SystemExit):
        main(["--only", "nothing"])
    assert "units" in BENCHMARKS


def _finite_numbers(value) -> list:
    found = list(_numbers(value))
    assert found and all(math.isfinite(v) for v in found), value
    return found


@pytest.fixture
def one_thread():
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_growth_axes_tables_and_plot(tmp_path, one_thread):
    from benchmarks import growth

    base = {"units": 2, "image_size": 32, "batch": 2}
    rows = {axis: growth.axis_figures(axis, values, base, train_repeats=1, act_repeats=1)
            for axis, values in (("units", (1, 2)), ("image_size", (32, 64)), ("batch", (1, 2)), ("envs", (1, 2)))}
    for axis, table in rows.items():
        assert [r[axis] for r in table] == sorted(r[axis] for r in table) and len(table) == 2
        for row in table:
            _finite_numbers(row)
        first = table[0]
        for key in [k for k in first if k.endswith("_ratio")]:
            assert first[key] == 1.0, (axis, key)
        if axis != "envs":  # FLOPs are counted, not timed: training cost must grow along every axis
            assert table[1]["train_flops"] > table[0]["train_flops"], axis
            assert table[0]["units_per_s"] > 0
        if axis != "batch":
            assert {"cached_ms", "uncached_ms", "speedup", "k"} <= set(first)
            assert all(r["max_action_diff"] < 1e-4 for r in table), "cached and uncached steps disagree"
    assert [r["k"] for r in rows["units"]] == [0, 1]
    assert rows["envs"][1]["cached_flops"] > rows["envs"][0]["cached_flops"]
    results = {"load_average_start": growth.load_average(), **rows}
    png = growth.plot(results, tmp_path / "growth.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    growth.print_table({**results, "load_average_end": None})


@pytest.mark.slow
def test_attention_implementations_agree_and_report_failures(capsys):
    import torch

    from benchmarks import attention

    results = attention.run(quick=True)
    rows = results["implementations"]
    assert set(rows) == {"sdpa", "eager", "flex_attention"}
    for impl, row in rows.items():
        _finite_numbers({k: v for k, v in row.items() if k != "errors"})
        # sdpa and eager always run; FlexAttention's compiled CPU kernel may fail to build at some
        # shapes (torch 2.14's inductor), and then each stage that failed must say why
        for stage, keys in (("op", ("op_max_diff", "op_ms")), ("forward", ("forward_max_diff", "forward_ms"))):
            if impl == "flex_attention" and stage in row["errors"]:
                assert row["errors"][stage] and not set(keys) & set(row), (impl, stage)
                continue
            assert set(keys) <= set(row), (impl, stage)
            assert row[keys[0]] < 1e-4, (impl, stage)
        assert row["agent_max_diff"] < 1e-4, impl
        assert {"cached_ms", "uncached_ms", "mask_ms"} <= set(row), impl
    assert "train_ms" in rows["sdpa"] and "train_ms" in rows["eager"]
    assert "op_uncompiled_ms" in rows["flex_attention"] and rows["flex_attention"]["op_uncompiled_max_diff"] < 1e-4
    assert isinstance(results["inductor_cache_warm"], bool)
    if not torch.cuda.is_available():  # torch has no FlexAttention backward on the CPU
        assert "backward" in rows["flex_attention"]["errors"]["train"]
        assert "train_ms" not in rows["flex_attention"]
    attention.print_table(results)
    assert "flex_attention" in capsys.readouterr().out


def test_control_rate_through_the_eval_path(monkeypatch):
    from benchmarks import control

    monkeypatch.setenv("MUJOCO_GL", "egl")
    row = control.control_figures(steps=11, world_step=False, warmup=2)
    _finite_numbers(row)
    assert row["steps"] == 11 and row["cameras"] == ["image", "wrist_image"] and row["image_size"] == 64
    # the unit clock: a query at the episode start, after unit 0's n=1 action, then every m=5 steps
    assert row["actor_queries"] == 3
    assert row["closed_loop_hz"] < row["policy_hz"]
    assert row["env_ms_per_step"] > 0 and isinstance(row["meets_15hz"], bool)
    median = control._median_row([row, dict(row, closed_loop_hz=row["closed_loop_hz"] * 3)])
    assert median["repeats"] == 2 and len(median["closed_loop_hz_each"]) == 2
    assert median["closed_loop_hz"] == pytest.approx(2 * row["closed_loop_hz"])


def test_memory_is_measured_in_a_fresh_process():
    from benchmarks import memory
    from worldagen_rl.models import WorldAgen, tiny

    row = memory.subprocess_json("benchmarks.memory", {"preset": "tiny", "what": "train", "batch": 2, "overrides": {}})
    _finite_numbers({k: v for k, v in row.items() if k != "overrides"})
    assert row["parameters"] == WorldAgen(tiny()).num_parameters()
    assert row["peak_rss_mb"] >= row["rss_after_imports_mb"] > 0
    assert row["peak_rss_above_imports_mb"] == pytest.approx(row["peak_rss_mb"] - row["rss_after_imports_mb"])
    with pytest.raises(RuntimeError, match="exit 1.*KeyError: 'preset'"):  # the child's error reaches the caller
        memory.subprocess_json("benchmarks.memory", {"what": "train"})


def test_a_quick_standalone_run_leaves_the_published_figures_alone(tmp_path, capsys):
    from benchmarks._standalone import standalone

    published = tmp_path / "figures.json"
    published.write_text('{"full": true}')
    assert standalone("x", lambda quick: {"quick": quick}, lambda r: None, published, ["--quick"]) == 0
    written = Path(capsys.readouterr().out.split("wrote ")[-1].strip())
    assert published.read_text() == '{"full": true}'
    assert written.name == "figures.json" and written != published and json.loads(written.read_text()) == {"quick": True}
    assert standalone("x", lambda quick: {"quick": quick}, lambda r: None, published, []) == 0
    assert json.loads(published.read_text()) == {"quick": False}


def test_the_training_consumption_is_the_quickstart_step(one_thread):
    from benchmarks.model import quickstart_settings, training_consumption
    from worldagen_rl.recipe import load_recipe
    from worldagen_rl.app.jobs import quickstart_recipe

    overrides, batch = quickstart_settings()
    shipped = load_recipe(quickstart_recipe())  # the quickstart's recipe, not a copy of its settings
    assert batch == shipped.data.batch_size == 64 and all(getattr(shipped.model, k) == v for k, v in overrides.items())
    assert overrides == {"resampler_tokens": 16, "encoder_kernel": 3}
    row = training_consumption(quick=True)
    _finite_numbers(row)
    assert row["units_per_s"] == pytest.approx(row["windows_per_s"] * row["units_per_window"])
    assert row["windows_per_s"] == pytest.approx(row["batch_windows"] / row["step_s_median"])


def test_a_part_past_its_budget_is_recorded_and_the_enclosing_budget_goes_on():
    import time

    from benchmarks import gpu

    def sleeper(seconds):
        time.sleep(seconds)
        return {"slept": seconds}

    def outer():
        inner = gpu.guarded(sleeper, 0.01, seconds=5)  # ends well before its budget
        late = gpu.guarded(sleeper, 5, seconds=0.2)
        return {"inner": inner, "late": late}

    row = gpu.guarded(outer, seconds=3)
    assert row["status"] == "ok" and row["figures"]["inner"]["figures"] == {"slept": 0.01}
    assert row["figures"]["late"]["status"] == "failed"
    assert row["figures"]["late"]["error"] == "PartTimeout: ran past its budget of 0 s"
    assert gpu.guarded(sleeper, 5, seconds=0.3)["error"].startswith("PartTimeout")  # the outer limit was restored
    assert sum(gpu.BUDGET_S.values()) <= 8 * 60 - 20  # the whole run fits in 8 minutes with the start-up
    assert sum(seconds for _, _, seconds in gpu.TRAIN_VARIANTS) <= gpu.BUDGET_S["train"]


def test_ttt_timed_exploration_cuts_every_exploration_into_windows():
    # the one timed exploration that benchmarks/ttt.py and the GPU run's ttt_scene part both measure
    import functools
    import sys

    from torchrl.envs import SerialEnv

    from benchmarks.ttt import timed_exploration
    from worldagen_rl.envs.runtime import close_env

    sys.path.insert(0, str(Path(__file__).parent / "ttt"))
    import _toy_ttt

    env = SerialEnv(2, [functools.partial(_toy_ttt.make_env, seed=k) for k in range(2)])
    try:
        env.reset()
        units, explore_s, cut_s = timed_exploration(env, 24, 3, _toy_ttt.encoder())
    finally:
        close_env(env)  # the collector closed it already
    assert units.shape[0] == 2 * 3 and units.device.type == "cpu"
    assert explore_s > 0 and cut_s > 0


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_ttt_scene_part_on_the_cpu():
    import torch

    from benchmarks import gpu

    row = gpu.ttt_scene_part(torch.device("cpu"), quick=True, seconds=240)
    assert row["windows"] == 2 * 2 and row["explore_workers"] == "serial"
    assert row["scene_s"] == pytest.approx(row["explore_s"] + row["cut_s"] + row["adapt_s"])


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_the_gpu_path_on_the_cpu_writes_every_figure(tmp_path, monkeypatch):
    from benchmarks import gpu

    monkeypatch.setenv("MUJOCO_GL", "egl")
    out = tmp_path / "gpu.json"
    assert main(["--gpu", "--device", "cpu", "--quick", "--out", str(out)]) == 0
    results = json.loads(out.read_text())
    assert results["device"] == "cpu" and results["quick"] is True and set(results["parts"]) == set(gpu.PARTS)
    parts = {name: part["figures"] for name, part in results["parts"].items()}
    assert all(part["status"] == "ok" for part in results["parts"].values()), results["parts"]
    train = parts["train"]
    assert set(train["variants"]) == {"sdpa", "sdpa_compiled", "flex_attention", "flex_attention_compiled"}
    for name, entry in train["variants"].items():
        if name.startswith("flex_attention"):  # torch has no FlexAttention backward on the CPU: recorded, one line
            # (compiled, dynamo may also run past the variant's budget on a loaded CPU first)
            assert entry["status"] == "failed" and "\n" not in entry["error"]
            assert "backward" in entry["error"] or "PartTimeout" in entry["error"], entry
            continue
        row = entry["figures"]
        assert {"step_s_median", "units_per_s", "mfu", "peak_memory_mb", "first_step_s"} <= set(row), name
        _finite_numbers({k: v for k, v in row.items() if k != "peak_memory_mb"})
    assert train["peak_flops"] > 0 and "probe" in train["peak_source"]
    assert set(parts["quickstart_profile"]["seconds"]) == set(__import__("benchmarks.model").model.PROFILE_PARTS)
    assert {"cached_ms", "uncached_ms", "speedup"} <= set(parts["agent_step"])
    assert parts["agent_step"]["max_action_diff"] < 1e-4
    ttt = parts["ttt_scene"]
    assert ttt["scene_s"] >= ttt["explore_s"] + ttt["adapt_s"] and ttt["paper_scene_s"] == 120
    assert parts["ddp"]["world_size"] == 1 and parts["ddp"]["backend"] == "gloo" and parts["ddp"]["units_per_s"] > 0
    table = out.with_suffix(".md").read_text()
    assert table.count("\n| ") == len(train["variants"]) + len(gpu.PARTS) - 1 + 1  # a row per variant and part
    assert "dominant" in table and "| train flex_attention | failed | NotImplementedError: FlexAttention" in table


def test_a_suite_run_writes_the_host_file_with_every_benchmark(tmp_path, monkeypatch):
    import importlib
    import socket
    import types

    import benchmarks.__main__ as suite

    real = importlib.import_module
    ran = []

    def fake(name, *args, **kwargs):
        short = name.rpartition(".")[2]
        if not name.startswith("benchmarks.") or short not in BENCHMARKS:
            return real(name, *args, **kwargs)
        if short == "envs":
            raise ImportError("no simulator here")  # a benchmark that cannot be imported
        module = types.ModuleType(name)

        def run(quick):
            ran.append(short)
            if short == "soak":
                raise RuntimeError("soak failed\nwith a traceback")
            return {"figure": 1.0, "quick": quick}

        module.run = run
        if short == "model":  # a module that writes its published JSON only when run alone
            module.RESULTS = tmp_path / "published" / "model.json"
        return module

    monkeypatch.setattr(importlib, "import_module", fake)
    monkeypatch.setattr(suite, "HERE", tmp_path)
    assert main([]) == 1  # two failed, every other one ran
    results = json.loads((tmp_path / "results" / f"{socket.gethostname()}-{results_date()}.json").read_text())
    assert list(results["benchmarks"]) == list(BENCHMARKS) and results["complete"] is True
    assert results["benchmarks"]["envs"] == {"status": "failed", "error": "ImportError: no simulator here"}
    assert results["benchmarks"]["soak"] == {"status": "failed", "error": "RuntimeError: soak failed"}
    assert all(results["benchmarks"][n]["figures"] == {"figure": 1.0, "quick": False} for n in ran if n != "soak")
    assert ran == [n for n in BENCHMARKS if n != "envs"]
    # the full-size run re-measures the published figures of every module that has them
    assert json.loads((tmp_path / "published" / "model.json").read_text()) == {"figure": 1.0, "quick": False}
    (tmp_path / "published" / "model.json").write_text("{}")
    out = tmp_path / "quick.json"
    assert main(["--quick", "--out", str(out)]) == 1
    assert list(json.loads(out.read_text())["benchmarks"]) == list(QUICK)
    assert (tmp_path / "published" / "model.json").read_text() == "{}"  # a quick run leaves them alone


def test_the_libero_section_is_skipped_with_its_reason_outside_the_libero_venv(tmp_path, capsys):
    from worldagen_rl.envs.libero_env import libero_available

    if libero_available():
        pytest.skip("LIBERO is importable here: the section runs (benchmarks/libero.py)")
    out = tmp_path / "results.json"
    assert main(["--only", "libero", "--out", str(out)]) == 0
    entry = json.loads(out.read_text())["benchmarks"]["libero"]
    assert entry["status"] == "skipped" and "LIBERO venv" in entry["reason"]
    assert "libero  skipped (LIBERO is not importable here" in capsys.readouterr().out
    assert "libero" not in QUICK


def results_date():
    import datetime

    return datetime.date.today().isoformat()


@pytest.mark.slow
def test_sliding_cache_plays_both_arms_on_the_same_scenes_and_compares_every_plan(tmp_path):
    from benchmarks.sliding_cache import policy_figures
    from worldagen_rl.models import WorldAgen, tiny
    from worldagen_rl.policy import WorldAgenPolicy
    from worldagen_rl.recipe import load_recipe, recipe_dict

    torch.manual_seed(0)
    config = tiny(depth=1, width=32, heads=2, kv_heads=2, head_dim=16, mlp_width=64, image_size=32,
                  action_dim=7, state_dim=7, instruction_dim=3)
    stats = {k: {s: torch.zeros(7) for s in ("min", "max", "mean", "std")} for k in ("observation/state", "action")}
    recipe = recipe_dict(load_recipe(None, ["env.size=32", "env.horizon=20"]))
    folder = WorldAgenPolicy(WorldAgen(config), stats=stats, vocabulary=["reach"], recipe=recipe).save_pretrained(tmp_path / "p")
    split = policy_figures(folder, {"validation": 2}, progress=False)["splits"]["validation"]
    assert [len(v) for v in split["outcomes"].values()] == [2, 2] and split["first_seed"] == 100_000
    # 20 steps of 5-action units, each planned by both actors (the collector's last batch may run on past them)
    assert split["planning_steps"] >= 2 * 4
    assert 0 <= split["arm_action_diff_median"] <= split["arm_action_diff_max"] < 2
    won = sum(a and not e for e, a in zip(split["outcomes"]["exact"], split["outcomes"]["approximate"]))
    assert split["approximate_won"] == won and 0 <= split["mcnemar_p"] <= 1


def test_a_sliding_cache_run_without_policies_keeps_the_published_policy_figures(tmp_path, monkeypatch):
    import benchmarks.sliding_cache as sliding

    published = tmp_path / "sliding_cache.json"
    published.write_text(json.dumps({"timing": {"exact_ms": 1.0}, "policies": [{"policy": "p", "splits": {}}],
                                     "runs": [{"command": "python benchmarks/sliding_cache.py --policy p"}]}))
    monkeypatch.setattr(sliding, "timing_figures", lambda **kw: {"exact_ms": 2.0})
    monkeypatch.setattr(sliding, "quickstart_settings", lambda: ({}, 64))
    got = sliding.run(quick=False, results_file=published)
    assert got["timing"] == {"exact_ms": 2.0}  # re-measured
    assert got["policies"] == [{"policy": "p", "splits": {}}] and got["runs"][0]["command"].endswith("--policy p")
    assert "not by this one" in got["policies_kept_from"]
    # given policies, or at the quick size, nothing is carried over
    assert "policies_kept_from" not in sliding.run(quick=True, results_file=published)
    assert sliding.run(quick=False, results_file=tmp_path / "none.json")["policies"] == []


def test_the_ray_benchmark_is_skipped_without_ray_and_its_estimate_comes_from_measured_costs(monkeypatch):
    import importlib.util

    from benchmarks import ray_eval

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "ray" else real(name, *a))
    assert "ray extra" in ray_eval.skip_reason()
    figures = {"local_episode_s": 2.0, "horizon": 40, "ray_shard_s": {"ray_1": {"load": 0.5, "play": 9.0},
               "ray_2": {"load": 0.5, "play": 9.0}}, "ray_init_s": 6.0, "cold_wall_s": {"ray_2": 30.0},
               "wall_s": {"ray_2": 10.0}}
    est = ray_eval.estimate(figures)
    assert est["label"].startswith("ESTIMATE") and est["start_s"] == 26.0
    study = est["lift_study"]  # the committed wm_lift cells: 18, each as long as its own seconds say
    assert study["cells"] == 18 and study["machines_100_s"] == study["machines_10_s"] == round(26.0 + study["cell_s_max"])
    # 10 machines are 20 CPUs: the 50 LIBERO shards take 3 rounds
    libero = est["libero_suite_500"]
    shard = 0.5 + 10 * libero["episode_s"]
    assert abs(libero["machines_10_s"] - (26.0 + 3 * shard)) <= 2  # episode_s is rounded to 0.1 s
