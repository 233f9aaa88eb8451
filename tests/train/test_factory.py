"""build_training's batches: the context reads the executed actions where a store has them, over several stores."""

import warnings

import pytest
import torch

from worldagen_rl.recipe import load_recipe
from worldagen_rl.train.factory import build_training

TINY = [
    "model.depth=1", "model.width=32", "model.heads=2", "model.kv_heads=2", "model.head_dim=16",
    "model.mlp_width=64", "env.size=32", "data.batch_size=8", "train.threads=1",
]
TASKS = ["robosuite/Lift", "robosuite/Stack"]


def two_stores(make_store, root, collected_without=False):
    """Lift's store with executed actions (the negated labels), Stack's without."""
    make_store(root / "robosuite_Lift", executed=lambda a: -a)
    make_store(root / "robosuite_Stack", env="robosuite/Stack", seed=1,
               extra={"collect": {"seed": 0}} if collected_without else None)


def parts_for(root, *extra):
    cfg = load_recipe(None, [f"out_dir={root}/run", f"data.store={root}", f"env.tasks=[{','.join(TASKS)}]",
                             *TINY, *extra])
    return build_training(cfg)


def _scale(parts):
    scaling = next(t for t in parts.transform if type(t).__name__ == "ActionScaling")
    return scaling._loc_scale(torch.device("cpu"))


def test_each_store_gives_what_it_has_and_the_batch_concatenates(tmp_path, store_factory):
    two_stores(store_factory, tmp_path)
    parts = parts_for(tmp_path)
    batch = parts.next_batch()
    action, executed = batch["unit", "action"], batch["unit", "executed_action"]
    pad = batch["unit", "action_is_pad"]
    lift, stack = slice(0, 4), slice(4, 8)  # batch_size // 2 windows from each store, in task order
    assert torch.equal(executed[stack], action[stack])  # no executed actions: the labels
    loc, scale = _scale(parts)
    # Lift's executed are -labels, scaled like the labels: e + a = -2 loc / scale wherever not padded
    both = (executed[lift] + action[lift])[~pad[lift]]
    assert torch.allclose(both, (-2 * loc / scale).expand_as(both), atol=1e-5)
    assert not torch.allclose(executed[lift][~pad[lift]], action[lift][~pad[lift]])
    out = parts.loss(parts.model(batch))
    assert torch.isfinite(out["loss_arm"])


def test_labels_leave_the_executed_actions_out(tmp_path, store_factory):
    two_stores(store_factory, tmp_path)
    parts = parts_for(tmp_path, "data.context_actions=labels")
    batch = parts.next_batch()
    assert ("unit", "executed_action") not in batch.keys(True)
    scaling = next(t for t in parts.transform if type(t).__name__ == "ActionScaling")
    assert scaling.in_keys == ["action"]
    assert torch.isfinite(parts.loss(parts.model(batch))["loss_arm"])


def test_a_collected_store_without_executed_actions_is_named(tmp_path, store_factory):
    two_stores(store_factory, tmp_path, collected_without=True)
    with pytest.warns(UserWarning, match=r"robosuite_Stack: no 'executed_action' \(collected before it was kept\)"):
        parts_for(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parts_for(tmp_path, "data.context_actions=labels")


def test_a_bad_choice_is_a_recipe_error(tmp_path):
    from worldagen_rl.recipe import RecipeError

    with pytest.raises(RecipeError, match=r"data.context_actions: expected one of \['executed', 'labels'\]"):
        load_recipe(None, [f"data.store={tmp_path}", "data.context_actions=clean"])


@pytest.mark.parametrize("override, message", [
    ("model.heads=3", "recipe: model.kv_heads: must divide heads (3), got 4"),
    ("model.dropout=0.1", None),  # a valid value builds
    ("env.size=30", "recipe: model.patch_size: must divide image_size (30), got 16"),
])
def test_model_config_errors_name_the_recipe_key(override, message):
    from worldagen_rl.recipe import RecipeError
    from worldagen_rl.train.factory import model_config

    cfg = load_recipe(None, [override])
    build = lambda: model_config(cfg, cameras=["image"], state_dim=7, action_dim=7, instruction_dim=8)  # noqa: E731
    if message is None:
        assert build().dropout == 0.1
    else:
        with pytest.raises(RecipeError) as err:
            build()
        assert str(err.value) == message
