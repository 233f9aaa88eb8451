"""The TTT loop end to end: measure, explore, adapt, measure again, report; the model is left as it was."""

import functools
import importlib.util
import json
from pathlib import Path

import pytest
import torch
from torchrl.envs import SerialEnv

from worldagen_rl.keys import NO_LANGUAGE
from worldagen_rl.models.config import tiny
from worldagen_rl.models.text import LearnedTextEncoder
from worldagen_rl.models.worldagen import WorldAgen
from worldagen_rl.objectives.loss import WorldAgenLoss
from worldagen_rl.transforms import EncodeInstruction, TrajectoryUnits
from worldagen_rl.objectives.world_error import world_model_error
from worldagen_rl.ttt.adapt import observation_loss
from worldagen_rl.models.adapters import AdapterManager
from worldagen_rl.ttt.explore import ExplorationWindows
from worldagen_rl.ttt.hook import TTTHook, check_no_language
from worldagen_rl.ttt.loop import run_scenes
from worldagen_rl.ttt.parts import heldout_windows
from worldagen_rl.ttt.report import write_report
from worldagen_rl.ttt.settings import TTTParts, TTTSettings

_spec = importlib.util.spec_from_file_location("_ttt_toy_env", Path(__file__).parents[1] / "data" / "_toy_env.py")
_toy = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_toy)

SIZE = 32
#: the tiny preset made smaller still, so that a whole loop runs in seconds
SMALL = dict(depth=1, width=32, heads=2, kv_heads=2, head_dim=16, mlp_width=64, encoder_width=32, decoder_width=32)


def _encoder():
    return LearnedTextEncoder([_toy.INSTRUCTION])


def _windows(count):
    # what pretraining applies to a window: the instruction embedding (the toy needs no scaling)
    return ExplorationWindows(TrajectoryUnits(n=1, m=5, num_units=3), count, step_transforms=[EncodeInstruction(_encoder())])


def _heldout_windows(make_env):
    env = make_env(seed=123)
    torch.manual_seed(123)
    steps = env.rollout(40, break_when_any_done=False).unsqueeze(0)
    env.close()
    return _windows(4)(steps)


class Recorder:
    """An evaluation that records which model it met (base or adapted) and measures its world model."""

    def __init__(self, model, heldout):
        self.model, self.heldout, self.calls = model, heldout, []

    def __call__(self, task, scene, seed):
        adapted = any("lora_A" in n for n, _ in self.model.named_parameters())
        self.calls.append((task, scene.values, seed, adapted))
        loss = observation_loss(WorldAgenLoss(self.model), self.heldout)
        return {"success": float(loss < 0.02), "success_low": 0.0, "success_high": 1.0, "episodes": 1,
                "chain_length": 0.0}


def _parts(model, make_env, heldout):
    def explore_env(task, scene, seed, count):
        return SerialEnv(count, [functools.partial(make_env, seed=1000 * seed + k) for k in range(count)]), None

    return TTTParts(
        model=model, make_loss=WorldAgenLoss, windows=_windows, explore_env=explore_env,
        heldout=lambda task, scene, seed: heldout, evaluate=Recorder(model, heldout), tasks=["toy/Reach"],
    )


@pytest.fixture
def toy():
    torch.manual_seed(0)
    model = WorldAgen(tiny(image_size=SIZE, instruction_dim=_encoder().dim, **SMALL)).eval()
    make_env = functools.partial(_toy.ToyReachEnv, size=SIZE, horizon=200, terminate_on_success=False)

    def seeded(seed):
        env = make_env()
        env.set_seed(seed)
        return env

    return model, seeded, _heldout_windows(lambda seed: seeded(seed))


def _settings(**kw):
    base = dict(scenes=[{"mass": 2.0}, {"light": [0.2, 0.5]}], explore="random", frames=24, windows=2, explorations=2, rank=8,
                lr=5e-3, heldout_episodes=1, seeds=[0], grid_frames=2,
                steps=1, val_fraction=0.0)  # one step on every window: the loop's mechanics, not the default
    base.update(kw)
    return TTTSettings(**base)


def test_lora_scenes_report_and_leave_the_model_as_it_was(toy, tmp_path):
    model, make_env, heldout = toy
    weights = {k: v.clone() for k, v in model.state_dict().items()}
    parts = _parts(model, make_env, heldout)
    results = run_scenes(parts, _settings(), tmp_path, progress=False)

    assert [r["shift"] for r in results][0] == {"mass": 2.0}
    assert 0.2 <= results[1]["shift"]["light"] <= 0.5  # the scene's sampled value
    # before: the base model; after: the scene's adapter
    assert [c[3] for c in parts.evaluate.calls] == [False, True, False, True]
    for r in results:
        assert r["after"]["world_model_loss"] != r["before"]["world_model_loss"]
        assert r["adaptation"]["windows"] == 2 * 2 and r["adaptation"]["steps"] == 1
        # the step lowers the loss on the windows it was taken on
        assert r["adaptation"]["loss_obs_after"] < r["adaptation"]["loss_obs"][0]
        assert r["explore_s"] > 0 and r["adapt_s"] > 0
        assert Path(r["adapter_file"]).is_file()
        assert (tmp_path / f"frames_{r['scene']}.png").is_file()
    # every scene starts from, and ends at, the pretrained weights
    assert list(model.state_dict()) == list(weights)
    assert all(torch.equal(v, weights[k]) for k, v in model.state_dict().items())

    # a saved adapter gives back the scene's adapted world model exactly
    manager = AdapterManager(model, rank=8)
    manager.load(results[0]["adapter_file"], name="again")
    assert observation_loss(WorldAgenLoss(model), heldout) == results[0]["after"]["world_model_loss"]
    manager.remove_all()

    assert len(json.loads((tmp_path / "ttt_partial.json").read_text())["scenes"]) == 2
    payload = write_report(results, tmp_path, None)
    assert not (tmp_path / "ttt_partial.json").exists()
    saved = json.loads((tmp_path / "ttt.json").read_text())
    assert saved["overall"]["scenes"] == 2 and saved == json.loads(json.dumps(payload))
    table = (tmp_path / "ttt.md").read_text()
    assert "overall (2)" in table and "mass (1 scenes)" in table and "light (1 scenes)" in table
    # the header names the unit the figures are in: loss_obs as the loss weights it, not the pixel MSE
    assert "| loss_obs before (loss_obs (obs_weight x pixel MSE)) |" in table.splitlines()[0]
    write_report(results, tmp_path / "named", None, error_unit=world_model_error(WorldAgenLoss(model), None,
                                                                                  weighted=True).unit)
    header = (tmp_path / "named" / "ttt.md").read_text().splitlines()[0]
    assert f"| loss_obs after (loss_obs ({model.config.obs_weight:g} x pixel MSE)) |" in header
    assert json.loads((tmp_path / "named" / "ttt.json").read_text()) == saved  # the JSON keeps its keys and numbers
    assert set(saved["families"]) == {"mass", "light"}
    assert saved["families"]["mass"]["after"]["world_model_loss"] == results[0]["after"]["world_model_loss"]
    change = results[0]["after"]["world_model_loss"] - results[0]["before"]["world_model_loss"]
    assert saved["families"]["mass"]["loss_obs_change"] == pytest.approx(change, abs=1e-6)
    assert (tmp_path / "ttt_before_after.png").stat().st_size > 0


def test_world_model_only_run_never_rolls_out(toy, tmp_path):
    # ttt.evaluate=false (the ablations): held-out loss_obs before/after, no policy episodes
    model, make_env, heldout = toy
    parts = _parts(model, make_env, heldout)
    results = run_scenes(parts, _settings(scenes=[{"mass": 2.0}], evaluate=False), tmp_path, progress=False)
    assert parts.evaluate.calls == []
    r = results[0]
    assert r["before"]["episodes"] == 0 and r["before"]["success"] is None and r["after"]["success"] is None
    assert r["after"]["world_model_loss"] != r["before"]["world_model_loss"]
    payload = write_report(results, tmp_path, None)
    assert payload["overall"]["after"]["success"] is None and payload["overall"]["after"]["episodes"] == 0
    row = [line for line in (tmp_path / "ttt.md").read_text().splitlines() if line.startswith("| overall")][0]
    assert "| - |" in row
    assert (tmp_path / "ttt_before_after.png").stat().st_size > 0


def test_exploration_batch_fed_to_adaptation_is_no_language(toy, tmp_path, monkeypatch):
    model, make_env, heldout = toy
    seen = []
    original = TTTHook.optim_batch

    def spy(self, batch):
        seen.append(batch)
        return original(self, batch)

    monkeypatch.setattr(TTTHook, "optim_batch", spy)
    run_scenes(_parts(model, make_env, heldout), _settings(scenes=[{"mass": 2.0}]), tmp_path, progress=False)
    assert len(seen) == 1
    check_no_language(seen[0])
    assert seen[0]["unit", "language_instruction"] == NO_LANGUAGE
    no_lang = _encoder()([NO_LANGUAGE])[0]
    assert torch.equal(seen[0]["unit", "instruction_embedding"][0, 0], no_lang)


def test_full_fine_tuning_scene_is_undone_exactly(toy, tmp_path):
    model, make_env, heldout = toy
    weights = {k: v.clone() for k, v in model.state_dict().items()}
    results = run_scenes(_parts(model, make_env, heldout), _settings(scenes=[{"mass": 2.0}], mode="full"),
                         tmp_path, progress=False)
    assert results[0]["adapter_file"] is None and results[0]["mode"] == "full"
    assert results[0]["after"]["world_model_loss"] != results[0]["before"]["world_model_loss"]
    assert all(torch.equal(v, weights[k]) for k, v in model.state_dict().items())


def test_an_obs_query_scene_adapts_the_world_models_queries_alone_and_is_undone_exactly(toy, tmp_path):
    model, make_env, heldout = toy
    weights = {k: v.clone() for k, v in model.state_dict().items()}
    results = run_scenes(_parts(model, make_env, heldout), _settings(scenes=[{"mass": 2.0}], mode="obs_query"),
                         tmp_path, progress=False)
    (r,) = results
    assert r["adapter_file"] is None and r["mode"] == "obs_query"
    assert r["adaptation"]["trainable"] == model.obs_query.numel() + model.obs_query_pos.numel()
    assert r["after"]["world_model_loss"] != r["before"]["world_model_loss"]
    assert all(torch.equal(v, weights[k]) for k, v in model.state_dict().items())


def test_a_scene_whose_adaptation_the_guard_refuses_keeps_the_pretrained_policy(toy, tmp_path):
    model, make_env, heldout = toy
    weights = {k: v.clone() for k, v in model.state_dict().items()}
    parts = _parts(model, make_env, heldout)
    # steps far too long (SGD at 1e4 on a gradient clipped to 0.1): the steps on the first exploration's windows
    # raise loss_obs on the second's, the guard's
    settings = _settings(scenes=[{"mass": 2.0}], optimizer="sgd", lr=1e4, steps=2, guard_fraction=0.5)
    (result,) = run_scenes(parts, settings, tmp_path, progress=False)
    adaptation = result["adaptation"]
    assert adaptation["guard_kept"] is False and adaptation["guard_loss"][1] >= adaptation["guard_loss"][0]
    assert adaptation["windows"] == 2 and adaptation["steps"] == 2  # trained on the first exploration's 2 windows
    assert result["after"] == result["before"] and result["adapter_file"] is None
    assert [c[3] for c in parts.evaluate.calls] == [False]  # undone: nothing to measure again
    assert not list(tmp_path.glob("frames_*.png"))
    assert all(torch.equal(v, weights[k]) for k, v in model.state_dict().items())
    payload = write_report([result], tmp_path, None)
    assert payload["overall"]["guard_refused"] == 1
    table = (tmp_path / "ttt.md").read_text()
    assert "no (refused by the guard)" in table and "1 of 1, 1 refused by the guard" in table


def test_no_scenes_is_an_error(toy, tmp_path):
    model, make_env, heldout = toy
    with pytest.raises(ValueError, match="ttt.scenes"):
        run_scenes(_parts(model, make_env, heldout), _settings(scenes=[]), tmp_path, progress=False)
    with pytest.raises(ValueError, match=r"ttt.scenes\[1\]: unknown shift 'obs_noise'"):
        run_scenes(_parts(model, make_env, heldout), _settings(scenes=[{"mass": 2.0}, {"obs_noise": 0.1}]),
                   tmp_path, progress=False)
    assert not any(tmp_path.iterdir())  # nothing was run


def test_heldout_windows_are_the_same_whatever_the_rng(toy):
    # pretraining's random_start grid must not make the held-out figure depend on the RNG state
    _, make_env, _ = toy
    env = make_env(seed=5)
    torch.manual_seed(5)
    steps = env.rollout(40, break_when_any_done=False).unsqueeze(0)
    env.close()
    random_grid = TrajectoryUnits(n=1, m=5, num_units=3, random_start=True)
    cuts = []
    for seed in (0, 1):
        torch.manual_seed(seed)
        cuts.append(heldout_windows(random_grid, [EncodeInstruction(_encoder())])(steps.clone()))
    assert cuts[0].shape[0] == 8
    assert torch.equal(cuts[0]["unit", "action"], cuts[1]["unit", "action"])
    torch.manual_seed(0)
    a = ExplorationWindows(random_grid, 8, step_transforms=[EncodeInstruction(_encoder())])(steps.clone())
    torch.manual_seed(1)
    b = ExplorationWindows(random_grid, 8, step_transforms=[EncodeInstruction(_encoder())])(steps.clone())
    assert not torch.equal(a["unit", "action"], b["unit", "action"]), "the random grid would have moved them"


def test_a_second_ttt_run_on_the_same_folder_is_refused(tmp_path):
    import os

    from worldagen_rl.data.store import exclusive_lock
    from worldagen_rl.recipe import load_recipe
    from worldagen_rl.train.checkpoint import CheckpointError
    from worldagen_rl.ttt.loop import run_ttt

    folder = tmp_path / "run" / "ttt"
    folder.mkdir(parents=True)
    held = exclusive_lock(folder, "a TTT run")
    try:
        cfg = load_recipe(None, [f"out_dir={tmp_path}/run", "ttt.scenes=[{mass: 2.0}]"])
        with pytest.raises(CheckpointError, match=rf"^{folder}/.lock: the TTT folder {folder} is being written by "
                                                  rf"another process \(pid {os.getpid()}\)$"):
            run_ttt(cfg, progress=False)
    finally:
        os.close(held)


def test_scene_figures_and_adaptation_loss_go_to_the_logger(toy, tmp_path):
    from worldagen_rl.acting.loggers import make_logger
    from worldagen_rl.recipe import LoggerConfig

    model, make_env, heldout = toy
    logger = make_logger(LoggerConfig(backend="csv", project="worldagen"), tmp_path, "ttt")
    (result,) = run_scenes(_parts(model, make_env, heldout), _settings(scenes=[{"mass": 2.0}]), tmp_path / "ttt",
                           progress=False, logger=logger)
    scalars = tmp_path / "logs" / "ttt" / "scalars" / result["scene"]

    def value(path):
        return float((scalars / path).read_text().strip().split(",")[1])

    for when in ("before", "after"):
        assert value(f"{when}/world_model_loss.csv") == pytest.approx(result[when]["world_model_loss"])
        assert value(f"{when}/success.csv") == result[when]["success"]
    assert value("adapt/loss_obs.csv") == pytest.approx(result["adaptation"]["loss_obs"][0])
    assert value("adapt/loss_obs_after.csv") == pytest.approx(result["adaptation"]["loss_obs_after"])


class Rollouts:
    """The policy's own frames in the scene: records whether the model was adapted when they were taken."""

    def __init__(self, model, windows):
        self.model, self.windows, self.calls = model, windows, []

    def __call__(self, task, scene, seed):
        self.calls.append(any("lora_A" in n for n, _ in self.model.named_parameters()))
        return self.windows


def test_the_rollouts_figure_is_taken_once_before_adapting_and_measured_on_both_sides(toy, tmp_path):
    model, make_env, heldout = toy
    parts = _parts(model, make_env, heldout)
    rollouts = _heldout_windows(lambda seed: make_env(seed + 7))
    parts.rollouts = Rollouts(model, rollouts)
    (result,) = run_scenes(parts, _settings(scenes=[{"mass": 2.0}]), tmp_path, progress=False)
    assert parts.rollouts.calls == [False]  # one collection, by the pretrained model
    before, after = result["before"]["world_model_loss_rollouts"], result["after"]["world_model_loss_rollouts"]
    assert before != after and before != result["before"]["world_model_loss"]
    manager = AdapterManager(model, rank=8)
    manager.load(result["adapter_file"], name="again")
    assert observation_loss(WorldAgenLoss(model), rollouts) == after


def test_figures_before_ttt_are_shared_by_runs_of_the_same_policy_and_scenes(toy, tmp_path):
    model, make_env, heldout = toy
    first = _parts(model, make_env, heldout)
    first.before_dir, first.before_key = tmp_path / "before", "k1"
    (a,) = run_scenes(first, _settings(scenes=[{"mass": 2.0}]), tmp_path / "a", progress=False)
    assert [c[3] for c in first.evaluate.calls] == [False, True]
    # another run (other TTT settings) of the same key reads them and evaluates only after adapting
    second = _parts(model, make_env, heldout)
    second.before_dir, second.before_key = tmp_path / "before", "k1"
    second.rollouts = Rollouts(model, heldout)
    (b,) = run_scenes(second, _settings(scenes=[{"mass": 2.0}], lr=1e-3, trigger="never"), tmp_path / "b",
                      progress=False)
    assert second.evaluate.calls == [] and second.rollouts.calls == []  # nothing measured: never adapts
    assert json.dumps(b["before"]) == json.dumps(b["after"]) == json.dumps(a["before"])
    # another key (other evaluation settings) measures again
    third = _parts(model, make_env, heldout)
    third.before_dir, third.before_key = tmp_path / "before", "k2"
    run_scenes(third, _settings(scenes=[{"mass": 2.0}], trigger="never"), tmp_path / "c", progress=False)
    assert [c[3] for c in third.evaluate.calls] == [False]
    assert sorted(p.name for p in (tmp_path / "before").iterdir()) == [
        "Reach-0-mass2-seed0-k1.json", "Reach-0-mass2-seed0-k2.json"]


def test_a_scene_adapted_by_one_run_is_shared_with_runs_of_the_same_adaptation_settings(toy, tmp_path):
    # ttt.trigger=auto where always already adapted: the same policy, scene and adaptation settings
    model, make_env, heldout = toy
    explored = []

    def counting(parts):
        explore_env = parts.explore_env
        parts.explore_env = lambda *a: (explored.append(a[1]), explore_env(*a))[1]
        parts.before_dir, parts.before_key = tmp_path / "heldout" / "before", "k1"
        return parts

    first = counting(_parts(model, make_env, heldout))
    (a,) = run_scenes(first, _settings(scenes=[{"mass": 2.0}]), tmp_path / "a", progress=False)
    assert len(explored) == 1
    # settings that do not change the adaptation (its grid, which seeds run after it): read, not explored again
    second = counting(_parts(model, make_env, heldout))
    second.rollouts = Rollouts(model, heldout)
    (b,) = run_scenes(second, _settings(scenes=[{"mass": 2.0}], grid_frames=3, detect_units=2), tmp_path / "b",
                      progress=False)
    assert len(explored) == 1 and [c[3] for c in second.evaluate.calls] == [] and second.rollouts.calls == []
    assert json.dumps(b["after"]) == json.dumps(a["after"]) and b["adaptation"] == a["adaptation"]
    assert b["adapter_file"] == a["adapter_file"]
    # another learning rate adapts again, and so does another key of the figures before
    third = counting(_parts(model, make_env, heldout))
    (c,) = run_scenes(third, _settings(scenes=[{"mass": 2.0}], lr=1e-3), tmp_path / "c", progress=False)
    assert len(explored) == 2 and c["after"]["world_model_loss"] != a["after"]["world_model_loss"]
    fourth = counting(_parts(model, make_env, heldout))
    fourth.before_key = "k2"
    run_scenes(fourth, _settings(scenes=[{"mass": 2.0}]), tmp_path / "d", progress=False)
    assert len(explored) == 3
    assert len(list((tmp_path / "heldout" / "adapted").iterdir())) == 3


# ------------------------------------------------------- identity: what made each kept result
def _header(path):
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        return f.metadata()


def test_adapters_are_named_by_scene_and_settings_bound_to_the_policy_and_never_overwritten(toy, tmp_path):
    from worldagen_rl.errors import AdapterError
    from worldagen_rl.io import sha256_file, tensor_digest

    model, make_env, heldout = toy
    digest = tensor_digest(model.state_dict())

    def run(out, **kw):
        parts = _parts(model, make_env, heldout)
        parts.adapter_dir = tmp_path / "policy" / "adapters"  # as `worldagen ttt` does: the policy's own folder
        (result,) = run_scenes(parts, _settings(scenes=[{"mass": 2.0}], **kw), tmp_path / out, progress=False)
        return result

    first = run("a")
    kept = Path(first["adapter_file"]).read_bytes()
    second = run("b", lr=1e-3)  # another run, other settings, the same policy and scene
    files = sorted((tmp_path / "policy" / "adapters").glob("*.safetensors"))
    assert [p.name for p in files] == sorted(Path(r["adapter_file"]).name for r in (first, second))
    for r in (first, second):
        name = Path(r["adapter_file"]).stem
        scene, key = name.split("--")
        assert scene == r["scene"] and len(key) == 12 and int(key, 16) >= 0
        assert sha256_file(r["adapter_file"]) == r["adapter_sha256"]
        assert _header(r["adapter_file"])["base_policy_sha256"] == digest and _header(r["adapter_file"])["name"] == name
        # the scene file and ttt.json record the adapter the scene made
        saved = json.loads((tmp_path / ("a" if r is first else "b") / "scenes" / f"{r['scene']}.json").read_text())
        assert saved["result"]["adapter_file"] == r["adapter_file"] and saved["result"]["adapter_sha256"] == r["adapter_sha256"]
    assert Path(first["adapter_file"]).read_bytes() == kept, "the first run's adapter is left as it was"

    # the same settings again (another out_dir): the same adapter, kept as it is
    again = run("c")
    assert again["adapter_file"] == first["adapter_file"] and Path(first["adapter_file"]).read_bytes() == kept
    # a file of that name holding another adapter is a different run's: refused in one line, left alone
    Path(first["adapter_file"]).write_bytes(Path(second["adapter_file"]).read_bytes())
    with pytest.raises(AdapterError, match=r"a finished adapter of other weights .* never overwritten") as info:
        run("d")
    assert "\n" not in str(info.value) and Path(first["adapter_file"]).name in str(info.value)
    assert Path(first["adapter_file"]).read_bytes() == Path(second["adapter_file"]).read_bytes()
    assert not list((tmp_path / "policy" / "adapters").glob(".*")) and not (tmp_path / "d" / "scenes").exists()


def _retrained(model):
    """The same architecture with other weights: the policy folder retrained in place."""
    other = WorldAgen(model.config).eval()
    with torch.no_grad():
        for p, q in zip(other.parameters(), model.parameters()):
            p.copy_(q + 1e-3)
    return other


def test_a_scene_finished_by_another_policy_is_refused_and_kept_figures_are_keyed_on_the_weights(toy, tmp_path):
    from worldagen_rl.recipe import RecipeError

    model, make_env, heldout = toy
    parts = _parts(model, make_env, heldout)
    parts.before_dir = tmp_path / "heldout" / "before"  # as ttt_parts: before/ and adapted/ of a shared heldout_dir
    settings = _settings(scenes=[{"mass": 2.0}])
    (a,) = run_scenes(parts, settings, tmp_path / "a", progress=False)

    other = _retrained(model)
    b_parts = _parts(other, make_env, heldout)
    b_parts.before_dir = tmp_path / "heldout" / "before"
    with pytest.raises(RecipeError, match=r"finished by the policy with weights sha256 [0-9a-f]{12}, this run's "
                                          r"policy is [0-9a-f]{12}; use another out_dir"):
        run_scenes(b_parts, settings, tmp_path / "a", progress=False)
    assert b_parts.evaluate.calls == []
    # in another out_dir, policy B's figures are its own: nothing of A's adaptation is reused
    explored = []
    explore_env = b_parts.explore_env
    b_parts.explore_env = lambda *args: (explored.append(args), explore_env(*args))[1]
    (b,) = run_scenes(b_parts, settings, tmp_path / "b", progress=False)
    assert len(explored) == 1 and b["after"]["world_model_loss"] != a["after"]["world_model_loss"]
    assert len(list((tmp_path / "heldout" / "adapted").iterdir())) == 2
    assert b["adapter_file"] != a["adapter_file"]


def test_a_kept_scene_depends_on_what_it_reads_and_nothing_more(toy, tmp_path):
    from worldagen_rl.recipe import RecipeError, load_recipe
    from worldagen_rl.ttt.identity import read_scene, recipe_values

    model, make_env, heldout = toy
    parts = _parts(model, make_env, heldout)
    parts.recipe = recipe_values(load_recipe(None, ["eval.episodes=3"]))
    settings = _settings(scenes=[{"mass": 2.0}])
    (result,) = run_scenes(parts, settings, tmp_path, progress=False)
    file = tmp_path / "scenes" / f"{result['scene']}.json"
    identity = json.loads(file.read_text())["identity"]
    assert identity["recipe"]["eval.episodes"] == 3 and "eval.workers" not in identity["recipe"]

    def read(*overrides, **ttt):
        return read_scene(file, _settings(scenes=[{"mass": 2.0}], **ttt), policy=identity["policy"],
                          recipe=recipe_values(load_recipe(None, ["eval.episodes=3", *overrides])))

    # settings the scene never reads: kept
    assert read("eval.workers=4", "eval.videos=0", "eval.policy=elsewhere", grid_frames=3, seeds=[0, 1]) == result
    assert read("train.steps=7", "optim.lr=0.5", "data.batch_size=2") == result
    # settings it does read: refused, naming the setting
    with pytest.raises(RecipeError, match=r"finished with eval\.episodes=3, this run asks eval\.episodes=5"):
        read("eval.episodes=5")
    with pytest.raises(RecipeError, match=r"finished with env\.size=64, this run asks env\.size=32"):
        read("env.size=32")
    with pytest.raises(RecipeError, match=r"finished with ttt\.rank=8, this run asks ttt\.rank=4"):
        read(rank=4)
    # a run that never adapts reads nothing of the adaptation's settings
    (never,) = run_scenes(parts, _settings(scenes=[{"mass": 2.0}], trigger="never"), tmp_path / "never",
                          progress=False)
    file = tmp_path / "never" / "scenes" / f"{never['scene']}.json"
    assert read(trigger="never", lr=0.1, rank=4, explorations=9) == never


def _policy_folder(tmp_path):
    folder = tmp_path / "policy"
    folder.mkdir()
    (folder / "model.safetensors").write_bytes(b"")  # never read: the checks come before the policy loads
    return folder


def test_ttt_checks_it_can_write_the_policys_adapters_before_any_work(tmp_path):
    from worldagen_rl.recipe import RecipeError, load_recipe
    from worldagen_rl.ttt.loop import run_ttt

    policy = _policy_folder(tmp_path)
    (policy / "adapters").write_text("")  # a file where the adapters go
    cfg = load_recipe(None, [f"out_dir={tmp_path}/run", f"eval.policy={policy}", "ttt.scenes=[{mass: 2.0}]"])
    with pytest.raises(RecipeError) as info:
        run_ttt(cfg, progress=False)
    assert str(info.value) == f"the policy's adapters: {policy}/adapters: {policy}/adapters is a file, expected a folder"
    assert info.value.exit_code == 2 and not (tmp_path / "run").exists(), "nothing written"
    # out_dir is checked as well
    (tmp_path / "taken").write_text("")
    cfg = load_recipe(None, [f"out_dir={tmp_path}/taken/run", f"eval.policy={policy}", "ttt.scenes=[{mass: 2.0}]"])
    with pytest.raises(RecipeError, match=r"out_dir: .*taken is a file, expected a folder"):
        run_ttt(cfg, progress=False)


@pytest.mark.skipif(not hasattr(__import__("os"), "geteuid") or __import__("os").geteuid() == 0,
                    reason="root writes in any folder")
def test_ttt_refuses_a_read_only_policy_folder_before_any_work(tmp_path):
    from worldagen_rl.recipe import RecipeError, load_recipe
    from worldagen_rl.ttt.loop import run_ttt

    policy = _policy_folder(tmp_path)
    policy.chmod(0o555)
    try:
        cfg = load_recipe(None, [f"out_dir={tmp_path}/run", f"eval.policy={policy}", "ttt.scenes=[{mass: 2.0}]"])
        with pytest.raises(RecipeError, match=r"cannot write in .*policy \(permission denied\)"):
            run_ttt(cfg, progress=False)
        assert not (tmp_path / "run").exists()
    finally:
        policy.chmod(0o755)
