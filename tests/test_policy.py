"""WorldAgenPolicy: the folder, its checks, its stacks, and acting the same in a fresh process."""

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

import worldagen_rl
from worldagen_rl.errors import CheckpointError
from worldagen_rl.models import WorldAgen
from worldagen_rl.models.config import tiny
from worldagen_rl.policy import POLICY_FILES, WorldAgenPolicy

SMALL = dict(depth=1, width=32, heads=2, kv_heads=2, head_dim=16, mlp_width=64, encoder_width=32, decoder_width=32)


def make_policy(seed: int = 0, **overrides) -> WorldAgenPolicy:
    torch.manual_seed(seed)
    config = tiny(image_size=32, instruction_dim=4, **{**SMALL, **overrides})
    stats = {
        "observation/state": {"min": -torch.ones(7), "max": torch.ones(7), "mean": torch.full((7,), 0.1),
                              "std": torch.full((7,), 2.0)},
        "action": {"min": -torch.full((7,), 0.5), "max": torch.ones(7), "mean": torch.zeros(7), "std": torch.ones(7)},
    }
    return WorldAgenPolicy(WorldAgen(config).eval(), stats=stats, vocabulary=["lift the cube", "open the door"],
                           recipe={"env": {"name": "robosuite/Lift"}, "train": {"steps": 3, "seed": 0}})


def rollout_actions(policy: WorldAgenPolicy, steps: int = 12) -> list[str]:
    """The actions the policy plays in a seeded toy env, each value exactly (``float.hex``)."""
    from torchrl.envs import Compose, InitTracker, SerialEnv, StepCounter, TransformedEnv

    sys.path.insert(0, str(Path(__file__).parent / "data"))
    from _toy_env import ToyReachEnv

    env = SerialEnv(1, lambda: ToyReachEnv(size=32, horizon=40, terminate_on_success=False))  # batched, as eval's
    env.set_seed(7)
    env = TransformedEnv(env, Compose(InitTracker(), StepCounter(), *policy.env_transforms()))
    with torch.no_grad():
        rollout = env.rollout(steps, policy.executor(), break_when_any_done=False)
    return [v.hex() for v in rollout.get("action").flatten().tolist()]


#: acts with a policy loaded from a folder (argv[1]); prints its actions
ACT = textwrap.dedent("""
    import json, sys
    sys.path.insert(0, sys.argv[2])
    from test_policy import rollout_actions
    from worldagen_rl.policy import WorldAgenPolicy

    print(json.dumps(rollout_actions(WorldAgenPolicy.from_pretrained(sys.argv[1]))))
""")


def _act(policy: WorldAgenPolicy) -> list[str]:
    return rollout_actions(policy)


def test_a_saved_folder_copied_elsewhere_acts_identically_in_a_fresh_process(tmp_path):
    policy = make_policy()
    saved = policy.save_pretrained(tmp_path / "saved")
    copy = shutil.copytree(saved, tmp_path / "elsewhere" / "policy")
    shutil.rmtree(saved)  # nothing of the original is left to read
    here = _act(policy)
    # the fresh process imports this checkout's package, as the other subprocess tests do
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    run = subprocess.run([sys.executable, "-c", ACT, str(copy), str(Path(__file__).parent)],
                         capture_output=True, text=True, cwd=tmp_path, timeout=300, env=env)
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout.strip().splitlines()[-1]) == here  # atol 0: every bit


def test_the_folder_is_readable_and_holds_the_unit_layout(tmp_path):
    policy = make_policy(n=1, m=4, units=2)
    folder = policy.save_pretrained(tmp_path / "p", step=3)
    for name in (*POLICY_FILES, "recipe.yaml", "README.md"):
        assert (folder / name).is_file(), name
    config = json.loads((folder / "config.json").read_text())
    assert {k: config[k] for k in ("n", "m", "units", "causal", "image_size")} == {
        "n": 1, "m": 4, "units": 2, "causal": False, "image_size": 32}
    assert json.loads((folder / "vocabulary.json").read_text())["instructions"] == [
        "lift the cube", "no lang", "open the door"]
    card = (folder / "README.md").read_text()
    assert "robosuite/Lift" in card and "3 steps of 3" in card and "not measured" in card
    loaded = WorldAgenPolicy.from_pretrained(folder)
    assert loaded.recipe["env"]["name"] == "robosuite/Lift" and loaded.folder == folder
    for key in ("observation/state", "action"):
        for stat, value in policy.stats[key].items():
            assert torch.equal(loaded.stats[key][stat], value)


def test_the_card_gives_the_measured_success_with_its_interval(tmp_path):
    folder = make_policy().save_pretrained(tmp_path / "p", step=3, figures={
        "success": 0.9, "success_low": 0.8, "success_high": 0.95, "episodes": 50})
    assert "90.0% [80.0, 95.0] (Wilson 95%) over 50 episodes" in (folder / "README.md").read_text()


@pytest.mark.parametrize("fault, needle", [
    ("missing_file", "stats.json: no such file"),
    ("extra_tensor", "does not match the model: 1 unexpected (extra.weight)"),
    ("missing_tensor", "does not match the model: 1 missing"),
    ("wrong_shape", "of another shape"),
    ("wrong_config", "config.json: WorldAgenConfig.m: "),
    ("old_layout", "a checkpoint of the layout before policy folders (worldagen.json)"),
])
def test_every_file_is_checked_and_a_fault_is_one_error_naming_it(tmp_path, fault, needle):
    folder = make_policy().save_pretrained(tmp_path / "p")
    weights = folder / "model.safetensors"
    state = load_file(str(weights))
    if fault == "missing_file":
        (folder / "stats.json").unlink()
    elif fault == "extra_tensor":
        save_file({**state, "extra.weight": torch.zeros(1)}, str(weights))
    elif fault == "missing_tensor":
        save_file({k: v for k, v in state.items() if k != sorted(state)[0]}, str(weights))
    elif fault == "wrong_shape":
        name = next(k for k, v in state.items() if v.ndim == 2)
        save_file({**state, name: torch.zeros(3, 3)}, str(weights))
    elif fault == "wrong_config":
        config = json.loads((folder / "config.json").read_text())
        (folder / "config.json").write_text(json.dumps({**config, "m": 0}))
    elif fault == "old_layout":
        (folder / "config.json").unlink()
        (folder / "worldagen.json").write_text("{}")
    with pytest.raises(CheckpointError) as err:
        WorldAgenPolicy.from_pretrained(folder)
    assert needle in str(err.value) and "\n" not in str(err.value)


def test_a_text_encoder_of_another_size_than_the_model_reads_is_refused():
    policy = make_policy()
    with pytest.raises(CheckpointError, match="instruction_dim=4"):
        WorldAgenPolicy(policy.model, stats=policy.stats, vocabulary=["one", "two", "three"])


def test_the_window_pipeline_is_named_and_cuts_the_policys_units():
    policy = make_policy(m=4, units=2)
    pipe = policy.window_transforms(context_actions="labels")
    assert pipe.units.m == 4 and pipe.units.num_units == 2 and pipe.step_transforms[-1] is pipe.encode
    assert [type(t).__name__ for t in pipe.step_transforms] == [
        "ContextActions", "ActionScaling", "StateNormalization", "EncodeInstruction"]


def test_one_unit_grid_per_use_from_the_policy_store_held_out_and_acting():
    import ast

    policy = make_policy(m=4, units=2)
    c = policy.config
    store = policy.window_transforms(random_start=True).units
    heldout = policy.heldout_transforms().units
    for grid in (store, heldout, policy.unit_grid()):
        assert (grid.n, grid.m, grid.num_units, grid.causal) == (c.n, c.m, c.units, c.causal)
    assert store.random_start and not heldout.random_start  # the held-out figure never depends on the RNG
    assert policy.unit_grid(1).num_units == 1 and store.fixed_grid(1).random_start is False
    assert [type(t).__name__ for t in policy.heldout_transforms().step_transforms] == [
        "ContextActions", "ActionScaling", "StateNormalization", "EncodeInstruction"]
    # nothing outside the policy (and the transforms that define them) builds a unit cutter or a unit history
    package = Path(worldagen_rl.__file__).parent
    built = []
    for path in package.rglob("*.py"):
        if path.name == "policy.py" or path.parent.name == "transforms":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", None)) in (
                    "TrajectoryUnits", "UnitHistory"):
                built.append(f"{path.relative_to(package)}:{node.lineno}")
    assert not built, built


def test_policy_names_the_unit_of_its_world_model_error():
    policy = make_policy(m=4, units=2)
    assert policy.error_unit() == "pixel MSE"
    assert policy.error_unit(weighted=True) == f"loss_obs ({policy.config.obs_weight:g} x pixel MSE)"


def test_history_longer_than_the_context_is_refused():
    with pytest.raises(ValueError, match="expected 0..2 past units, got 3"):
        make_policy().history(3)


def test_an_adapter_is_found_by_name_or_file_and_a_missing_one_is_named(tmp_path):
    from worldagen_rl.models.adapters import AdapterManager

    policy = make_policy()
    folder = policy.save_pretrained(tmp_path / "p")
    loaded = WorldAgenPolicy.from_pretrained(folder)
    manager = AdapterManager(loaded.model, rank=4)
    manager.add("mass_3")
    for p in manager.parameters("mass_3"):
        torch.nn.init.normal_(p)
    manager.save("mass_3", folder / "adapters" / "mass_3.safetensors")
    manager.remove_all()
    base = _act(loaded)

    by_name = WorldAgenPolicy.from_pretrained(folder)
    by_name.load_adapter("mass_3")
    by_file = WorldAgenPolicy.from_pretrained(folder)
    by_file.load_adapter(folder / "adapters" / "mass_3.safetensors")
    assert _act(by_name) == _act(by_file) != base
    with pytest.raises(CheckpointError, match=r"no adapter 'light' in the policy \(it has: mass_3\)"):
        by_name.load_adapter("light")
    # a copy of the folder takes its adapters along
    copy = by_name.save_pretrained(tmp_path / "copy")
    assert (copy / "adapters" / "mass_3.safetensors").is_file()


def _legacy_checkpoint(policy: WorldAgenPolicy, folder: Path) -> Path:
    """``policy`` as a checkpoint of the layout before policy folders: worldagen.json, the recipe as config.json."""
    folder.mkdir(parents=True)
    save_file({k: v.contiguous() for k, v in policy.model.state_dict().items()}, str(folder / "model.safetensors"))
    model = {k: v for k, v in policy.config.to_dict().items() if k != "causal"}  # that file had no causal rule
    stats = {k: {s: v.tolist() for s, v in d.items()} for k, d in policy.stats.items()}
    (folder / "worldagen.json").write_text(json.dumps(
        {"model": model, "vocabulary": policy.vocabulary, "cameras": list(policy.cameras), "stats": stats}))
    recipe = {**policy.recipe, "model": {"causal": policy.config.causal, "m": None, "text_encoder_path": None}}
    (folder / "config.json").write_text(json.dumps(recipe))
    return folder


def test_a_checkpoint_of_the_layout_before_policy_folders_converts_and_acts_the_same(tmp_path):
    policy = make_policy(causal=True)
    legacy = _legacy_checkpoint(policy, tmp_path / "old")
    with pytest.raises(CheckpointError, match="convert it: WorldAgenPolicy.from_legacy_checkpoint"):
        WorldAgenPolicy.from_pretrained(legacy)
    converted = WorldAgenPolicy.from_legacy_checkpoint(legacy).save_pretrained(tmp_path / "new")
    loaded = WorldAgenPolicy.from_pretrained(converted)
    assert loaded.config == policy.config and loaded.vocabulary == policy.vocabulary
    assert loaded.recipe["model"]["m"] == policy.config.m  # that schema's null: the model's own value
    assert rollout_actions(loaded) == rollout_actions(policy)
    (legacy / "worldagen.json").write_text(json.dumps({"model": {}}))
    with pytest.raises(CheckpointError, match="not a checkpoint of the layout before policy folders"):
        WorldAgenPolicy.from_legacy_checkpoint(legacy)


# -- identity: the manifest, the statistics, the adapters' binding, the envs it was trained on -----------------------
def _flip_last_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[-1] ^= 0x01  # inside the last tensor's bytes: shapes and header still check
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("fault, file", [
    ("flipped_bit", "model.safetensors"),
    ("vocabulary_from_elsewhere", "vocabulary.json"),
    ("stats_from_elsewhere", "stats.json"),
    ("trained_on_edited", "trained_on.json"),
])
def test_a_file_that_does_not_match_the_manifest_is_one_error_naming_it(tmp_path, fault, file):
    from worldagen_rl.errors import PolicyFolderError

    folder = make_policy().save_pretrained(tmp_path / "p")
    manifest = json.loads((folder / "manifest.json").read_text())["files"]
    assert set(manifest) == {*POLICY_FILES, "trained_on.json"}  # neither the card nor the recipe
    elsewhere = WorldAgenPolicy(make_policy().model, stats={k: {s: v + 0.5 for s, v in d.items()}
                                                            for k, d in make_policy().stats.items()},
                                vocabulary=["open the door", "stack"]).save_pretrained(tmp_path / "other")
    if fault == "flipped_bit":
        _flip_last_byte(folder / file)
    elif fault == "trained_on_edited":
        (folder / file).write_text(json.dumps({"envs": ["gym/FetchPush"]}))
    else:
        shutil.copy(elsewhere / file, folder / file)
    with pytest.raises(PolicyFolderError) as err:
        WorldAgenPolicy.from_pretrained(folder)
    assert str(folder / file) in str(err.value) and "manifest.json" in str(err.value)
    assert "\n" not in str(err.value) and err.value.exit_code == 2


def test_the_card_the_recipe_and_adapters_may_change_and_a_saved_folder_loads_without_a_notice(tmp_path):
    import warnings

    folder = make_policy().save_pretrained(tmp_path / "p")
    (folder / "README.md").write_text("# edited card")
    (folder / "recipe.yaml").write_text((folder / "recipe.yaml").read_text() + "# a note\n")
    (folder / "adapters").mkdir()
    (folder / "notes.txt").write_text("not the policy's: unlisted, unread")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loaded = WorldAgenPolicy.from_pretrained(folder)
    assert loaded.trained_on == ["robosuite/Lift"]
    assert loaded.weights_digest == json.loads((folder / "manifest.json").read_text())["files"]["model.safetensors"]


def test_a_folder_without_a_manifest_loads_with_one_notice_and_worldagen_manifest_migrates_it(tmp_path, capsys):
    import warnings

    from worldagen_rl.cli import main
    from worldagen_rl.errors import PolicyFolderError

    folder = make_policy().save_pretrained(tmp_path / "p")
    (folder / "manifest.json").unlink()
    (folder / "trained_on.json").unlink()  # as every folder written before manifests
    with pytest.warns(UserWarning) as notices:
        legacy = WorldAgenPolicy.from_pretrained(folder)
    assert len(notices) == 1 and "\n" not in str(notices[0].message)
    assert "no manifest.json" in str(notices[0].message) and "worldagen manifest" in str(notices[0].message)
    assert legacy.trained_on == ["robosuite/Lift"]  # from recipe.yaml
    assert main(["manifest", str(folder)]) == 0
    assert "manifest.json written" in capsys.readouterr().out
    assert json.loads((folder / "trained_on.json").read_text()) == {"envs": ["robosuite/Lift"]}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert WorldAgenPolicy.from_pretrained(folder).trained_on == ["robosuite/Lift"]
    sealed = (folder / "manifest.json").read_bytes()
    assert main(["manifest", str(folder)]) == 0 and (folder / "manifest.json").read_bytes() == sealed
    assert "left as it is" in capsys.readouterr().out
    _flip_last_byte(folder / "model.safetensors")
    with pytest.raises(PolicyFolderError, match="model.safetensors"):
        WorldAgenPolicy.from_pretrained(folder)
    assert main(["manifest", str(folder)]) == 2  # a migration never seals a folder that does not check
    assert "model.safetensors" in capsys.readouterr().out


def test_a_checkpoint_carries_the_manifest_of_its_policy_files(tmp_path):
    """Pretraining writes each checkpoint through save_checkpoint(files=policy.metadata_files(...))."""
    import warnings

    from worldagen_rl.errors import PolicyFolderError
    from worldagen_rl.train.checkpoint import save_checkpoint

    policy = make_policy()
    ckpt = save_checkpoint(tmp_path / "run", step=3, model=policy.model, recipe={"env": {"name": "robosuite/Lift"}},
                           files={**policy.metadata_files(step=3), "eval.json": {"step": 3, "success": 0.5}})
    listed = json.loads((ckpt / "manifest.json").read_text())["files"]
    assert set(listed) == {*POLICY_FILES, "trained_on.json", "recipe.json", "eval.json"}  # not training_state/
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert WorldAgenPolicy.from_pretrained(ckpt).trained_on == ["robosuite/Lift"]
    shutil.rmtree(ckpt / "training_state")  # handed on without the optimiser: still the whole policy
    WorldAgenPolicy.from_pretrained(ckpt)
    (ckpt / "stats.json").write_text((ckpt / "stats.json").read_text().replace("0.1", "0.2", 1))
    with pytest.raises(PolicyFolderError, match="stats.json"):
        WorldAgenPolicy.from_pretrained(ckpt)


@pytest.mark.parametrize("key, stat, value, needle", [
    ("action", "std", float("nan"), "action.std[2]: nan; expected finite numbers"),
    ("observation/state", "mean", float("inf"), "observation/state.mean[2]: inf; expected finite numbers"),
    ("action", "min", None, "action.min: 6 values, but config.json has action_dim=7"),
    ("observation/state", "max", None, "observation/state.max: 6 values, but config.json has state_dim=7"),
    ("action", "mean", "x", "action.mean: expected a list of numbers"),
])
def test_stats_that_are_not_finite_or_not_the_models_sizes_are_one_line_naming_file_and_key(tmp_path, key, stat,
                                                                                           value, needle):
    from worldagen_rl.errors import PolicyFolderError
    from worldagen_rl.policy import folder_manifest

    folder = make_policy().save_pretrained(tmp_path / "p")
    stats = json.loads((folder / "stats.json").read_text())
    if value is None:
        stats[key][stat] = stats[key][stat][:6]
    elif isinstance(value, str):
        stats[key][stat] = [value] * 7
    else:
        stats[key][stat][2] = value
    (folder / "stats.json").write_text(json.dumps(stats))  # json writes NaN and Infinity, and reads them back
    (folder / "manifest.json").write_text(json.dumps(folder_manifest(folder)))  # as a folder saved so
    with pytest.raises(PolicyFolderError) as err:
        WorldAgenPolicy.from_pretrained(folder)
    assert str(err.value) == f"{folder / 'stats.json'}: {needle}" and err.value.exit_code == 2


def test_an_adapter_made_on_another_policy_of_the_same_shapes_is_refused(tmp_path):
    from worldagen_rl.errors import AdapterError
    from worldagen_rl.models.adapters import AdapterManager

    mine = WorldAgenPolicy.from_pretrained(make_policy(seed=0).save_pretrained(tmp_path / "mine"))
    other = WorldAgenPolicy.from_pretrained(make_policy(seed=1).save_pretrained(tmp_path / "other"))
    manager = AdapterManager(other.model, rank=4)
    manager.add("mass_3", seed=0)
    manager.save("mass_3", other.folder / "adapters" / "mass_3--0123456789ab.safetensors",
                 base_digest=other.weights_digest)
    manager.remove_all()
    other.load_adapter("mass_3--0123456789ab")  # on its own policy it fits
    foreign = tmp_path / "mine" / "adapters"
    shutil.copytree(other.folder / "adapters", foreign)  # a whole adapters/ folder from the other policy
    with pytest.raises(AdapterError) as err:
        mine.load_adapter("mass_3--0123456789ab")
    assert str(foreign / "mass_3--0123456789ab.safetensors") in str(err.value) and "\n" not in str(err.value)
    assert f"sha256 {other.weights_digest[:12]}, not this one ({mine.weights_digest[:12]})" in str(err.value)


def test_an_adapter_from_before_bindings_loads_with_one_notice(tmp_path):
    from worldagen_rl.models.adapters import AdapterManager

    policy = WorldAgenPolicy.from_pretrained(make_policy().save_pretrained(tmp_path / "p"))
    manager = AdapterManager(policy.model, rank=4)
    manager.add("mass_3", seed=0)
    manager.save("mass_3", policy.folder / "adapters" / "mass_3.safetensors")  # no base_digest: as before
    manager.remove_all()
    with pytest.warns(UserWarning, match="from before bindings") as notices:
        policy.load_adapter("mass_3")
    assert len(notices) == 1 and "\n" not in str(notices[0].message)


def test_an_adapter_name_is_a_full_stem_or_a_scene_with_one_adapter(tmp_path):
    policy = WorldAgenPolicy.from_pretrained(make_policy().save_pretrained(tmp_path / "p"))
    adapters = policy.folder / "adapters"
    adapters.mkdir()
    names = ["lift_mass2--0123456789ab", "lift_mass2--ba9876543210", "stack--aaaaaaaaaaaa", "door", "door--bbbbbbbbbbbb"]
    for name in names:
        (adapters / f"{name}.safetensors").write_bytes(b"")
    assert policy.adapter_file("stack") == adapters / "stack--aaaaaaaaaaaa.safetensors"  # the scene's only one
    assert policy.adapter_file("lift_mass2--ba9876543210") == adapters / "lift_mass2--ba9876543210.safetensors"
    assert policy.adapter_file("door") == adapters / "door.safetensors"  # an exact stem wins over its scene
    with pytest.raises(CheckpointError) as err:
        policy.adapter_file("lift_mass2")
    message = str(err.value)
    assert "2 adapters of the scene 'lift_mass2'" in message and "give the full name" in message
    assert "lift_mass2--0123456789ab, lift_mass2--ba9876543210" in message and "\n" not in message
    with pytest.raises(CheckpointError, match=r"no adapter 'push' in the policy \(it has: door, door--bbbbbbbbbbbb"):
        policy.adapter_file("push")
    # the out_dir's adapters are looked in after the policy's own
    extra = tmp_path / "out" / "ttt" / "adapters"
    extra.mkdir(parents=True)
    (extra / "push--cccccccccccc.safetensors").write_bytes(b"")
    assert policy.adapter_file("push", also=[extra]) == extra / "push--cccccccccccc.safetensors"


def test_an_unbatched_env_is_played_as_a_batch_of_one():
    """``env.rollout(T, policy.executor())`` on a plain env, as TorchRL users write it (the README's snippet)."""
    from torchrl.envs import Compose, InitTracker, StepCounter, TransformedEnv

    sys.path.insert(0, str(Path(__file__).parent / "data"))
    from _toy_env import ToyReachEnv

    policy = make_policy()
    env = ToyReachEnv(size=32, horizon=40, terminate_on_success=False)
    env.set_seed(7)
    env = TransformedEnv(env, Compose(InitTracker(), StepCounter(), *policy.env_transforms()))
    with torch.no_grad():
        rollout = env.rollout(12, policy.executor(), break_when_any_done=False)
    assert rollout.batch_size == (12,) and rollout.get("action").shape == (12, 7)
    assert [v.hex() for v in rollout.get("action").flatten().tolist()] == rollout_actions(policy)  # as batched
