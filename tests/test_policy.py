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


def test_history_longer_than_the_context_is_refused():
    with pytest.raises(ValueError, match="expected 0..2 past units, got 3"):
        make_policy().history(3)


def test_an_adapter_is_found_by_name_or_file_and_a_missing_one_is_named(tmp_path):
    from worldagen_rl.ttt.adapters import AdapterManager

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
