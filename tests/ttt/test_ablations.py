"""The TTT ablations: one ``worldagen ttt`` per variant, on the same checkpoint and held-out data; tables pooled."""

import json

import pytest

from worldagen_rl.recipe import load_recipe
from worldagen_rl.ttt import ablations, loop
from worldagen_rl.ttt.ablations import ABLATIONS, run_ablations


def _payload(cfg):
    side = lambda loss: {"world_model_loss": loss, "success": None, "success_low": None, "episodes": 0}  # noqa: E731
    before, after = 0.2, 0.2 - 0.001 * cfg.ttt.rank / 16
    return {"overall": {"scenes": len(cfg.ttt.seeds), "before": side(before), "after": side(after),
                        "loss_obs_change": after - before, "loss_obs_down": len(cfg.ttt.seeds),
                        "explore_s_median": 1.0, "adapt_s_median": 0.5}}


def test_each_variant_is_one_ttt_run_on_the_shared_checkpoint_and_heldout(tmp_path, monkeypatch):
    seen = []

    def fake_run_ttt(cfg, **kw):
        seen.append(cfg)
        return _payload(cfg)

    monkeypatch.setattr(loop, "run_ttt", fake_run_ttt)
    cfg = load_recipe("recipes/lift/ttt_ablations.yaml", [f"out_dir={tmp_path}", "ttt.seeds=[0,1]"])
    results = run_ablations(cfg, groups=["rank", "samples"])

    assert [c.ttt.rank for c in seen[:4]] == [16, 64, 128, 256]
    assert [c.ttt.explorations * c.ttt.windows for c in seen[4:]] == [6, 90, 204, 340]
    root = tmp_path / "ttt_ablations"
    for c in seen:
        assert c.eval.checkpoint == str(tmp_path)  # every variant adapts the same pretrained run
        assert c.ttt.heldout_dir == str(root / "heldout")
        assert c.ttt.scenes == [{"mass": 3.0}] and not c.ttt.evaluate and list(c.ttt.seeds) == [0, 1]
    assert len({c.out_dir for c in seen}) == len(seen)  # one folder each: they resume apart
    assert seen[1].out_dir == str(root / "baseline")  # rank 64 is the recipe's own setting
    saved = json.loads((root / "ablations.json").read_text())
    assert list(saved["rank"]) == list(ABLATIONS["rank"]) and saved == results
    table = (root / "ablations.md").read_text()
    assert "rank256" in table and "samples340" in table and "-8.00%" in table  # rank 256: 0.2 -> 0.184


def test_the_recipes_own_setting_is_one_run_shared_by_the_groups(tmp_path, monkeypatch):
    seen = []
    monkeypatch.setattr(loop, "run_ttt", lambda cfg, **kw: seen.append(cfg.out_dir) or _payload(cfg))
    cfg = load_recipe("recipes/lift/ttt_ablations.yaml", [f"out_dir={tmp_path}", "ttt.ablations=[rank,mode,explore]"])
    results = run_ablations(cfg)
    baseline = str(tmp_path / "ttt_ablations" / "baseline")
    assert seen.count(baseline) == 1 and len(seen) == 3 + 1 + 2 + 1  # rank 16/128/256, full, 2 explorers, baseline
    assert results["mode"]["lora"] is results["rank"]["rank64"] is results["explore"]["random"]
    assert list(results) == ["rank", "mode", "explore"]


def test_unknown_ablation_is_named(tmp_path):
    cfg = load_recipe(None, [f"out_dir={tmp_path}"])
    with pytest.raises(ValueError, match="unknown 'lr'"):
        run_ablations(cfg, groups=["lr"])


def test_ablation_verb_reaches_run_ablations(tmp_path, monkeypatch):
    from worldagen_rl import cli

    calls = []
    monkeypatch.setattr(ablations, "run_ablations", lambda cfg: calls.append((cfg.out_dir, cfg.ttt.scenes)))
    assert cli.main(["ttt-ablations", "recipes/lift/ttt_ablations.yaml", f"out_dir={tmp_path}"]) == 0
    assert calls == [(str(tmp_path), [{"mass": 3.0}])]  # the recipe as resolved once, with the command's overrides


def test_the_recipe_knows_every_ablation_group():
    # the recipe checks ttt.ablations against its own list (it imports no runner): the two agree
    from worldagen_rl.recipe import TTT_ABLATION_GROUPS
    from worldagen_rl.ttt.ablations import ABLATIONS

    assert tuple(ABLATIONS) == TTT_ABLATION_GROUPS


def test_a_recipes_policy_folder_is_the_one_every_variant_adapts(tmp_path):
    cfg = load_recipe(None, [f"out_dir={tmp_path}", f"eval.policy={tmp_path}/shipped"])
    for name in ABLATIONS["rank"]:
        variant = load_recipe(None, ablations.variant_overrides(cfg, "rank", name))
        assert variant.eval.policy == f"{tmp_path}/shipped" and not variant.eval.checkpoint


def test_trigger_and_online_variants_share_the_always_explore_then_adapt_run(tmp_path):
    cfg = load_recipe("recipes/lift/ttt_quickstart.yaml", [f"out_dir={tmp_path}", "eval.policy=somewhere"])
    root = tmp_path / "ttt_ablations"
    folder = lambda group, name: load_recipe(None, ablations.variant_overrides(cfg, group, name)).out_dir
    assert folder("trigger", "always") == folder("online", "explore_then_adapt") == str(root / "baseline")
    assert folder("trigger", "auto") == str(root / "trigger" / "auto")
    online = load_recipe("recipes/lift/ttt_quickstart.yaml", ablations.variant_overrides(cfg, "online", "online"))
    assert online.ttt.online and online.eval.policy == "somewhere" and online.ttt.heldout_dir == str(root / "heldout")
    assert cfg.eval.split == "test" and len(cfg.ttt.scenes) == 5 and list(cfg.ttt.seeds) == [0, 1, 2]  # test scenes
