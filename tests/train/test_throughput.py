"""Units/s and MFU during pretraining: the peak, the counted FLOPs, the logged figures."""

import pytest
import torch

from worldagen_rl.models import tiny
from worldagen_rl.recipe import RecipeError, load_recipe
from worldagen_rl.train.pretrain import pretrain
from worldagen_rl.train.throughput import (
    Throughput,
    cpu_matmul_peak,
    gpu_peak_flops,
    peak_flops,
    train_flops_per_unit,
)

TINY = [
    "model.depth=1", "model.width=32", "model.heads=2", "model.kv_heads=2", "model.head_dim=16",
    "model.mlp_width=64", "env.size=32", "data.batch_size=4", "optim.warmup_steps=2", "train.log_every=1",
    "train.threads=1",
]


@pytest.mark.parametrize("name, card", [
    ("NVIDIA H100 80GB HBM3", "H100 SXM"), ("NVIDIA H100 PCIe", "H100 PCIe"), ("NVIDIA H200", "H200"),
    ("NVIDIA A100-SXM4-80GB", "A100"), ("NVIDIA L4", "L4"), ("NVIDIA GeForce RTX 4090", "RTX 4090"),
    ("NVIDIA L40S", None), ("Tesla T4", None),
])
def test_published_peaks_by_device_name(name, card):
    found = gpu_peak_flops(name)
    assert (found[0] if found else None) == card


def test_cpu_peak_is_a_probe_unless_the_recipe_sets_it():
    value, source = peak_flops("cpu")
    assert value > 0 and "probe" in source
    assert peak_flops("cpu")[0] == value  # measured once
    assert peak_flops("cpu", override=2e12) == (2e12, "train.peak_flops")


def test_measuring_leaves_the_global_generator_alone():
    # the probe is cached per process: had it drawn from the global generator, a run resumed in the
    # same process would sample other windows than the run it resumes (tests/train/test_pretrain_kill.py)
    cpu_matmul_peak.cache_clear()
    state = torch.random.get_rng_state()
    cpu_matmul_peak(seconds=0.01)
    train_flops_per_unit(tiny(depth=1))
    assert torch.equal(torch.random.get_rng_state(), state)


def test_training_flops_count_the_backward():
    from worldagen_rl.models.info import model_info

    config = tiny()
    forward = model_info(config)["forward_flops_per_unit"]
    assert 2 * forward < train_flops_per_unit(config) < 3.5 * forward  # counted: attention's backward costs 2.5x


def test_a_bad_peak_is_refused():
    with pytest.raises(RecipeError, match="train.peak_flops"):
        load_recipe(None, ["train.peak_flops=-1"])


def test_pretraining_logs_units_per_s_and_mfu(tmp_path, synthetic_store):
    cfg = load_recipe(None, [f"out_dir={tmp_path}/run", f"data.store={synthetic_store}", *TINY, "train.steps=2",
                             "train.peak_flops=1e12", "logger.backend=csv"])
    summary = pretrain(cfg, progress=False)
    meter = Throughput(train_flops_per_unit(pretrain_config(cfg)), 1e12)
    assert summary["mfu"] == pytest.approx(meter(summary["units_per_s"], 1.0)["mfu"])
    logged = {p.stem for p in (tmp_path / "run" / "logs").rglob("*.csv")}
    assert {"mfu", "units_per_s"} <= logged, logged


def pretrain_config(cfg):  # the model pretraining builds (its sizes come from the store)
    from worldagen_rl.train.factory import build_training

    return build_training(cfg).model.config
