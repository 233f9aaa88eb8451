"""benchmarks/model.py at toy sizes: figures are produced and well formed (no timing asserted)."""

import math

from benchmarks.model import agent_step_figures, train_figures

SMALL = dict(image_size=32, depth=1, decoder_width=32)


def test_train_figures_are_well_formed():
    row = train_figures("tiny", batch=2, steps=1, warmup=0, **SMALL)
    for key in ("units_per_s", "achieved_flops_per_s", "matmul_rate_at_model_sizes_flops_per_s", "mfu"):
        assert math.isfinite(row[key]) and row[key] > 0, key
    assert row["step_matmul_flops"] > 0 and row["input"] == "pixels"


def test_agent_step_figures_are_well_formed():
    rows = agent_step_figures("tiny", ks=(1, 2), repeats=1, **SMALL)
    assert [r["k"] for r in rows] == [1, 2]
    for r in rows:
        assert r["cached_ms"] > 0 and r["uncached_ms"] > 0 and r["one_unit_ms"] > 0
        assert math.isclose(r["speedup_bound"], r["uncached_ms"] / r["one_unit_ms"])
        assert r["max_action_diff"] < 1e-5


def test_the_quickstart_profile_splits_the_step():
    from benchmarks.model import PROFILE_PARTS, print_profile, profile_training_step

    tiny = ("model.depth=1", "model.width=32", "model.heads=2", "model.kv_heads=2", "model.head_dim=16",
            "model.mlp_width=64")
    profile = profile_training_step(batch=2, steps=1, episodes=3, size=32, overrides=tiny)
    assert set(profile["seconds"]) == set(PROFILE_PARTS) == set(profile["share"])
    assert all(profile["seconds"][p] > 0 for p in PROFILE_PARTS if p != "other_forward")
    assert math.isclose(sum(profile["share"].values()), 1.0)
    assert profile["dominant"] == max(profile["seconds"], key=profile["seconds"].get)
    assert profile["batch_windows"] == 2 and profile["settings"] == "quickstart"
    print_profile(profile)
