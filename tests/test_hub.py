"""The policy on the Hub, offline: what a push uploads, loading a repository from the Hub cache, the card, LeRobot's config.

No test reaches the network: ``HfApi.create_repo`` / ``upload_folder`` are replaced
by a fake that copies the folder it is handed, and downloads read a Hub cache laid
out here (``models--user--repo/snapshots/<sha>/``, ``refs/main``) with ``HF_HUB_OFFLINE=1``.
"""

import dataclasses
import json
import logging
import os
import shutil
import subprocess
import sys
import textwrap
import typing
from pathlib import Path
from types import SimpleNamespace

import huggingface_hub
import pytest
import torch
from huggingface_hub import HfApi, ModelCard

from worldagen_rl import hub
from worldagen_rl.errors import AdapterError, CheckpointError, PolicyFolderError
from worldagen_rl.models.adapters import AdapterManager
from worldagen_rl.policy import LEROBOT_KEYS, MANIFEST, WorldAgenPolicy, folder_manifest

sys.path.insert(0, str(Path(__file__).parent))
from test_policy import make_policy  # noqa: E402

SHA = "0123456789abcdef0123456789abcdef01234567"
FIGURES = {"success": 0.9, "success_low": 0.8, "success_high": 0.95, "episodes": 50}


def tree(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder``: ``{relative path: bytes}``."""
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture
def fake_hub(monkeypatch, tmp_path):
    """``HfApi`` that records each upload (the folder's files, byte for byte, and the call's arguments)."""
    uploads = []

    def create_repo(self, repo_id, **kwargs):
        return SimpleNamespace(repo_id=repo_id)

    def upload_folder(self, *, repo_id, folder_path, **kwargs):
        uploads.append({"repo_id": repo_id, "files": tree(Path(folder_path)), **kwargs})
        return SimpleNamespace(oid=SHA, commit_url=f"https://huggingface.co/{repo_id}/commit/{SHA}")

    monkeypatch.setattr(HfApi, "create_repo", create_repo)
    monkeypatch.setattr(HfApi, "upload_folder", upload_folder)
    return uploads


def hub_cache(cache: Path, repo_id: str, folder: Path, sha: str = SHA) -> Path:
    """``folder`` as the Hub cache holds a repository's snapshot; returns the snapshot folder."""
    repo = cache / f"models--{repo_id.replace('/', '--')}"
    snapshot = shutil.copytree(folder, repo / "snapshots" / sha)
    (repo / "refs").mkdir(parents=True, exist_ok=True)
    (repo / "refs" / "main").write_text(sha)
    return snapshot


@pytest.fixture
def offline(monkeypatch):
    # huggingface_hub reads HF_HUB_OFFLINE once, at import: this process imported it already
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)


def with_adapter(policy: WorldAgenPolicy, folder: Path, name: str = "lift_mass2--0123456789ab") -> Path:
    """An adapter bound to ``policy`` in ``folder/adapters/``, as TTT saves one."""
    manager = AdapterManager(policy.model, rank=2)
    manager.add(name, seed=0)
    file = manager.save(name, folder / "adapters" / f"{name}.safetensors", base_digest=policy.weights_digest)
    manager.remove_all()
    return file


# -- what a push uploads ---------------------------------------------------------------------------------------
def test_a_push_uploads_exactly_the_folder_save_pretrained_writes(tmp_path, fake_hub):
    policy = make_policy()
    info = policy.push_to_hub("user/lift", step=3, figures=FIGURES)
    saved = policy.save_pretrained(tmp_path / "saved", step=3, figures=FIGURES)
    (upload,) = fake_hub
    assert upload["repo_id"] == "user/lift" and info.oid == SHA
    assert upload["files"] == tree(saved)  # byte for byte, nothing added or renamed
    assert upload["delete_patterns"] == "*"  # the repository holds this folder alone afterwards
    # huggingface_hub's own filter would upload every one of them
    kept = list(huggingface_hub.utils.filter_repo_objects(
        upload["files"], ignore_patterns=huggingface_hub.hf_api.DEFAULT_IGNORE_PATTERNS))
    assert kept == list(upload["files"])


def test_a_loaded_folder_is_pushed_as_it_is_on_disk_with_its_adapters_but_not_the_run(tmp_path, fake_hub):
    folder = make_policy().save_pretrained(tmp_path / "ckpt", step=3, figures=FIGURES)
    with_adapter(WorldAgenPolicy.from_pretrained(folder), folder)
    (folder / "training_state").mkdir()
    (folder / "training_state" / "optimizer.safetensors").write_bytes(b"the run's")
    WorldAgenPolicy.from_pretrained(folder).push_to_hub("user/lift")
    expected = {k: v for k, v in tree(folder).items() if not k.startswith("training_state/")}
    assert fake_hub[0]["files"] == expected
    assert "adapters/lift_mass2--0123456789ab.safetensors" in expected
    assert "adapters/lift_mass2--0123456789ab/adapter_config.json" in expected


def test_a_push_gives_a_card_from_before_front_matter_its_front_matter_and_can_change_the_license(tmp_path, fake_hub):
    policy = make_policy()
    folder = policy.save_pretrained(tmp_path / "p")
    body = ModelCard.load(folder / "README.md").text
    (folder / "README.md").write_text(body)  # as written before cards had front matter (the card is not sealed)
    loaded = WorldAgenPolicy.from_pretrained(folder)
    loaded.push_to_hub("user/lift")
    loaded.push_to_hub("user/lift", license="apache-2.0")
    old, relicensed = (ModelCard(u["files"]["README.md"].decode()) for u in fake_hub)
    assert old.text == body and old.data.library_name == "worldagen_rl" and old.data.license == "mit"
    assert relicensed.data.license == "apache-2.0" and relicensed.text == body
    assert (folder / "README.md").read_text() == body  # the folder itself is left as it is


@pytest.mark.parametrize("fault", ["no_manifest", "altered"])
def test_a_folder_that_cannot_be_checked_is_not_pushed(tmp_path, fake_hub, fault):
    folder = make_policy().save_pretrained(tmp_path / "p")
    policy = WorldAgenPolicy.from_pretrained(folder)
    if fault == "no_manifest":
        (folder / MANIFEST).unlink()
    else:
        (folder / "stats.json").write_text((folder / "stats.json").read_text() + " ")
    with pytest.raises(PolicyFolderError, match="worldagen manifest" if fault == "no_manifest" else "stats.json"):
        policy.push_to_hub("user/lift")
    assert fake_hub == []


# -- loading by repository id ----------------------------------------------------------------------------------
LOAD = textwrap.dedent("""
    import json, sys
    from worldagen_rl.policy import WorldAgenPolicy

    policy = WorldAgenPolicy.from_pretrained("user/lift")
    print(json.dumps({"source": str(policy.hub_source), "folder": str(policy.folder),
                      "weights": policy.weights_digest}))
""")


def test_a_snapshot_in_the_hub_cache_loads_by_repo_id_offline(tmp_path):
    policy = make_policy()
    folder = policy.save_pretrained(tmp_path / "p")
    snapshot = hub_cache(tmp_path / "cache", "user/lift", folder)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_HUB_CACHE": str(tmp_path / "cache"),
           "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    run = subprocess.run([sys.executable, "-c", LOAD], capture_output=True, text=True, cwd=tmp_path, timeout=300,
                         env=env)
    assert run.returncode == 0, run.stderr
    got = json.loads(run.stdout.strip().splitlines()[-1])
    assert got == {"source": f"user/lift@{SHA}", "folder": str(snapshot),
                   "weights": WorldAgenPolicy.from_pretrained(folder).weights_digest}
    # unpinned: the commit main resolved to is logged
    assert f"main resolved to commit {SHA}; pass revision='{SHA}'" in run.stderr


def test_a_pinned_revision_loads_that_commit_and_logs_nothing(tmp_path, offline, caplog):
    first, second = make_policy(seed=0), make_policy(seed=1)
    other = "f" * 40
    hub_cache(tmp_path / "cache", "user/lift", first.save_pretrained(tmp_path / "a"))
    hub_cache(tmp_path / "cache", "user/lift", second.save_pretrained(tmp_path / "b"), sha=other)  # main: other
    with caplog.at_level(logging.WARNING, logger="worldagen_rl.hub"):
        pinned = WorldAgenPolicy.from_pretrained("user/lift", revision=SHA, cache_dir=tmp_path / "cache")
    assert caplog.records == [] and pinned.hub_source == hub.HubSource("user/lift", SHA)
    assert all(torch.equal(a, b) for a, b in zip(pinned.model.state_dict().values(),
                                                   first.model.state_dict().values()))
    latest = WorldAgenPolicy.from_pretrained("user/lift", cache_dir=tmp_path / "cache")
    assert latest.hub_source.revision == other


def test_a_tampered_snapshot_is_refused_by_the_manifest(tmp_path, offline):
    snapshot = hub_cache(tmp_path / "cache", "user/lift", make_policy().save_pretrained(tmp_path / "p"))
    vocab = json.loads((snapshot / "vocabulary.json").read_text())
    (snapshot / "vocabulary.json").write_text(json.dumps({**vocab, "instructions": ["stack the cubes"]}))
    with pytest.raises(PolicyFolderError) as err:
        WorldAgenPolicy.from_pretrained("user/lift", revision=SHA, cache_dir=tmp_path / "cache")
    assert f"{snapshot / 'vocabulary.json'}: sha256 " in str(err.value) and "\n" not in str(err.value)


def test_a_repository_neither_on_the_hub_nor_in_its_cache_is_one_line(tmp_path, offline):
    with pytest.raises(CheckpointError) as err:
        WorldAgenPolicy.from_pretrained("user/nothing", cache_dir=tmp_path / "cache")
    assert str(err.value).startswith("user/nothing: no policy folder at revision main") and "\n" not in str(err.value)
    with pytest.raises(CheckpointError, match="revision='abc' is for a Hub repository id"):
        WorldAgenPolicy.from_pretrained(tmp_path, revision="abc")


def test_a_local_folder_named_like_a_repo_id_is_the_folder(tmp_path, monkeypatch, offline):
    make_policy().save_pretrained(tmp_path / "user" / "lift")
    monkeypatch.chdir(tmp_path)
    policy = WorldAgenPolicy.from_pretrained("user/lift")
    assert policy.hub_source is None and policy.folder == Path("user/lift")


# -- the card --------------------------------------------------------------------------------------------------
def test_the_card_has_the_hubs_front_matter(tmp_path):
    policy = make_policy()
    policy.recipe["data"] = {"store": "runs/lift/demos"}
    folder = policy.save_pretrained(tmp_path / "p", step=3, figures=FIGURES)
    card = ModelCard.load(folder / "README.md")
    assert (card.data.library_name, card.data.pipeline_tag, card.data.license) == ("worldagen_rl", "robotics", "mit")
    assert card.data.tags == ["robotics", "world-model", "worldagen", "robosuite-lift"]
    assert card.data.datasets == ["runs/lift/demos"]
    (result,) = card.data.eval_results
    assert (result.metric_type, result.metric_value, result.dataset_type) == ("success_rate", 0.9, "robosuite/Lift")
    assert "90.0% [80.0, 95.0] (Wilson 95%) over 50 episodes" in card.text  # the body as before
    relicensed = ModelCard.load(policy.save_pretrained(tmp_path / "q", license="apache-2.0") / "README.md")
    assert relicensed.data.license == "apache-2.0" and relicensed.data.eval_results is None


# -- config.json: LeRobot's type and features ------------------------------------------------------------------
SCHEMA = json.loads((Path(__file__).parent / "lerobot_policy_config.json").read_text())


def _check_against_lerobot(config: dict, folder: Path) -> None:
    """LeRobot itself reads our config.json: a ``PreTrainedConfig`` of type ``worldagen`` with our fields."""
    import draccus
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.configs.types import FeatureType, PolicyFeature

    from worldagen_rl.models.config import WorldAgenConfig

    hints = typing.get_type_hints(WorldAgenConfig)
    ours = [(f.name, hints[f.name], dataclasses.field(default=None)) for f in dataclasses.fields(WorldAgenConfig)]
    methods = {name: property(lambda self: None) for name in ("observation_delta_indices", "action_delta_indices",
                                                               "reward_delta_indices")}
    methods |= {"get_optimizer_preset": lambda self: None, "get_scheduler_preset": lambda self: None,
                "validate_features": lambda self: None}
    cls = dataclasses.make_dataclass("WorldAgenLeRobotConfig", ours, bases=(PreTrainedConfig,), namespace=methods)
    if "worldagen" not in PreTrainedConfig.get_known_choices():
        PreTrainedConfig.register_subclass("worldagen")(cls)
    with draccus.config_type("json"):
        parsed = PreTrainedConfig.from_pretrained(folder)
    assert parsed.type == "worldagen"
    expected = {k: PolicyFeature(type=FeatureType(v["type"]), shape=tuple(v["shape"]))
                for k, v in config["input_features"].items()}
    assert parsed.input_features == expected and parsed.robot_state_feature is not None
    assert parsed.action_feature == PolicyFeature(type=FeatureType.ACTION, shape=(7,))
    assert set(parsed.image_features) == {"observation.images.image", "observation.images.wrist_image"}


def _check_against_schema(config: dict) -> None:
    """The committed copy of LeRobot's schema (``tests/lerobot_policy_config.json``: its source is in it)."""
    assert isinstance(config["type"], str) and config["type"]
    keys = SCHEMA["keys"]
    for group, allowed in (("input_features", None), ("output_features", {keys["ACTION"]})):
        for key, feature in config[group].items():
            assert sorted(feature) == sorted(SCHEMA["feature_fields"]), key
            assert feature["type"] in SCHEMA["feature_types"], key
            assert isinstance(feature["shape"], list) and all(isinstance(s, int) and s > 0 for s in feature["shape"])
            if allowed is not None:
                assert key in allowed
            else:
                assert key in (keys["OBS_STATE"], keys["OBS_ENV_STATE"]) or key.startswith(keys["OBS_IMAGES"] + ".")
    # our other keys do not take any of LeRobot's base fields for another meaning
    assert set(config) & set(SCHEMA["config_fields"]) == {"input_features", "output_features"}


def test_config_json_carries_lerobots_type_and_feature_layout(tmp_path):
    policy = make_policy(vector_dim=5)
    folder = policy.save_pretrained(tmp_path / "p")
    config = json.loads((folder / "config.json").read_text())
    assert config["type"] == "worldagen"
    assert config["input_features"] == {
        "observation.state": {"type": "STATE", "shape": [7]},
        "observation.environment_state": {"type": "ENV", "shape": [5]},
        "observation.images.image": {"type": "VISUAL", "shape": [3, 32, 32]},
        "observation.images.wrist_image": {"type": "VISUAL", "shape": [3, 32, 32]}}
    assert config["output_features"] == {"action": {"type": "ACTION", "shape": [7]}}
    try:
        import lerobot.configs.policies  # noqa: F401
    except ImportError:
        _check_against_schema(config)
        print("checked against the committed schema (lerobot is not importable here)")
    else:
        _check_against_schema(config)  # the copy still says what lerobot says
        _check_against_lerobot(config, folder)
        print("checked against lerobot's PreTrainedConfig")


def test_a_folder_from_before_lerobots_keys_loads_unchanged(tmp_path, recwarn):
    folder = make_policy().save_pretrained(tmp_path / "p")
    config = json.loads((folder / "config.json").read_text())
    (folder / "config.json").write_text(json.dumps({k: v for k, v in config.items() if k not in LEROBOT_KEYS}, indent=1))
    (folder / MANIFEST).write_text(json.dumps(folder_manifest(folder), indent=1))  # as that folder was sealed
    before = tree(folder)
    policy = WorldAgenPolicy.from_pretrained(folder)
    assert tree(folder) == before and not [w for w in recwarn if "manifest" in str(w.message)]
    assert policy.config == WorldAgenPolicy.from_pretrained(tmp_path / "p").config
    # its digests are its own: the weights' (what results and adapters are keyed on) did not move
    assert policy.weights_digest == json.loads((folder / MANIFEST).read_text())["files"]["model.safetensors"]


def test_a_lerobot_layout_that_disagrees_with_the_model_is_refused(tmp_path):
    folder = make_policy().save_pretrained(tmp_path / "p")
    config = json.loads((folder / "config.json").read_text())
    config["output_features"]["action"]["shape"] = [4]
    (folder / "config.json").write_text(json.dumps(config))
    (folder / MANIFEST).write_text(json.dumps(folder_manifest(folder)))
    with pytest.raises(CheckpointError, match=r"config.json: output_features: .*\[4\].* the model's fields give"):
        WorldAgenPolicy.from_pretrained(folder)


# -- adapters --------------------------------------------------------------------------------------------------
def test_an_adapter_of_a_policy_from_the_hub_is_pushed_alone_naming_its_base(tmp_path, offline, fake_hub):
    snapshot = hub_cache(tmp_path / "cache", "user/lift", make_policy().save_pretrained(tmp_path / "p"))
    policy = WorldAgenPolicy.from_pretrained("user/lift", revision=SHA, cache_dir=tmp_path / "cache")
    with_adapter(policy, snapshot)
    policy.push_adapter_to_hub("lift_mass2", "user/lift-mass2")
    files = fake_hub[0]["files"]
    assert sorted(files) == ["README.md", "adapter_config.json", "adapter_model.safetensors",
                             "lift_mass2--0123456789ab.safetensors"]
    assert files["lift_mass2--0123456789ab.safetensors"] == (
        snapshot / "adapters" / "lift_mass2--0123456789ab.safetensors").read_bytes()
    assert json.loads(files["adapter_config.json"])["base_model_name_or_path"] == "user/lift"
    card = ModelCard(files["README.md"].decode())
    assert card.data.base_model == "user/lift" and card.data.base_policy_sha256 == policy.weights_digest
    assert f"base policy: user/lift at commit {SHA}" in card.text


def test_an_adapter_of_another_policy_is_not_pushed(tmp_path, fake_hub):
    folder = make_policy().save_pretrained(tmp_path / "p")
    with_adapter(make_policy(seed=1), folder)  # bound to other weights
    with pytest.raises(AdapterError, match="made on the policy with weights sha256"):
        WorldAgenPolicy.from_pretrained(folder).push_adapter_to_hub("lift_mass2", "user/x")
    assert fake_hub == []
