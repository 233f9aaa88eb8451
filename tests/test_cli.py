"""The worldagen command's verbs that need no recipe."""

from worldagen_rl.cli import main


def test_envs_lists_every_registered_env(capsys):
    assert main(["envs"]) == 0
    out = capsys.readouterr().out
    for name in ("robosuite/Lift", "robosuite/PickPlace", "gym/FetchPickAndPlace", "gym/FrankaKitchen"):
        assert name in out
    assert "lift the red cube" in out and "agentview" in out


def test_unknown_verb_is_exit_2(capsys):
    assert main(["juggle"]) == 2
    assert "unknown verb 'juggle'" in capsys.readouterr().out


def test_help_lists_the_verbs(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for verb in ("collect", "pretrain", "eval", "ttt", "quickstart", "model-info", "convert", "bench"):
        assert verb in out


def test_model_info_prints_counts(capsys):
    assert main(["model-info", "tiny"]) == 0
    out = capsys.readouterr().out.lower()
    assert "param" in out and "flop" in out


def test_convert_names_a_missing_source(tmp_path, capsys):
    code = main(["convert", str(tmp_path / "nothing"), str(tmp_path / "dest"), "--format", "calvin"])
    out = capsys.readouterr().out.strip()
    assert code in (1, 2) and len(out.splitlines()) == 1 and "nothing" in out


def test_corrupt_checkpoint_is_one_line(tmp_path, capsys):
    import torch

    from worldagen_rl.train.checkpoint import save_checkpoint

    ckpt = save_checkpoint(tmp_path / "run", step=1, model=torch.nn.Linear(2, 2))
    (ckpt / "worldagen.json").write_text("{not json")
    code = main(["eval", f"out_dir={tmp_path}/run", "eval.episodes=1"])
    out = capsys.readouterr().out.strip()
    assert code == 1 and len(out.splitlines()) == 1 and "worldagen.json" in out


def test_verify_reports_a_good_store_and_names_an_altered_file(tmp_path, capsys):
    import json

    import torch
    from tensordict import TensorDict

    from worldagen_rl.data.store import TrajectoryStore

    store = TrajectoryStore.create(tmp_path / "s", env="toy/Reach")
    for T in (3, 4):
        store.add_episode(TensorDict({"action": torch.randn(T, 2)}, [T]))
    store.close()
    assert main(["verify", str(tmp_path / "s")]) == 0
    assert capsys.readouterr().out.strip() == f"{tmp_path / 's'}: 2 episodes, 7 steps, 6 files: sizes and crc32 match"
    record = json.loads((tmp_path / "s" / "episodes" / "ep_000001" / "episode.json").read_text())
    file = tmp_path / "s" / "episodes" / "ep_000001" / record["files"]["action"]["path"]
    raw = bytearray(file.read_bytes())
    raw[3] ^= 0xFF
    file.write_bytes(bytes(raw))
    assert main(["verify", str(tmp_path / "s")]) == 2
    out = capsys.readouterr().out.strip()
    assert out == f"worldagen: {file}: altered (crc32 mismatch; episode 1 of {tmp_path / 's'})"
    assert main(["verify", str(tmp_path / "nothing")]) == 2
    assert "not a trajectory store" in capsys.readouterr().out


def test_convert_options_a_format_cannot_use_are_exit_2(tmp_path, capsys):
    import pytest

    assert main(["convert", str(tmp_path), str(tmp_path / "d"), "--format", "calvin", "--action-key", "foo"]) == 2
    assert capsys.readouterr().out.strip() == (
        "worldagen: --action-key: CALVIN's actions are 'rel_actions' or 'actions', got 'foo'")
    assert main(["convert", str(tmp_path), str(tmp_path / "d"), "--format", "libero", "--action-key", "a"]) == 2
    with pytest.raises(SystemExit) as err:
        main(["convert", str(tmp_path), str(tmp_path / "d"), "--format", "calvin", "--image-size", "0"])
    assert err.value.code == 2 and "expected a positive integer, got 0" in capsys.readouterr().err
