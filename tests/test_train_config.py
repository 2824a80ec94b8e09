"""TrainConfig (warpmb.config): one place per field, flat names, and settings hashes pinned to the stored ones.

The literals below were computed before TrainConfig moved from warpmb.train to warpmb.config and held
its model's fields in a ModelConfig (2026-12-22): job ids, stored records and checkpoints' ``train``
dicts depend on them, so they must not change.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import pytest

from warpmb import storage
from warpmb.config import MODEL_KEYS, ModelConfig, TrainConfig, paper_model, paper_train_config

SMALL = dict(updates=12_000, log_every=100, checkpoint_every=6_000)  # the small scale's overrides (seed 0)

CARTPOLE_DET_SMALL = {
    "task": "cartpole-swingup", "model_type": "det", "hidden_layers": 2, "hidden_units": 128, "activation": "swish",
    "dt": 0.01, "learning_rate": 0.0005, "batch_size": 256, "horizon": 20, "ensemble_size": 5, "input_noise": 0.0,
    "updates": 12000, "schedule": False, "standardize": False, "seed": 0, "levels": None, "s_min": 0.001,
    "s_max": 1.0, "checkpoint_every": 6000, "log_every": 100,
}


def test_the_paper_det_cartpole_config_keeps_its_dict_and_hash():
    cfg = paper_train_config("cartpole-swingup", "det", seed=0, **SMALL)
    assert cfg.to_dict() == CARTPOLE_DET_SMALL and list(cfg.to_dict()) == list(CARTPOLE_DET_SMALL)
    assert storage.settings_hash(cfg.to_dict()) == "c955467e04e31899"


@pytest.mark.parametrize("task,kind,overrides,digest", [
    ("walker-walk", "stoch", dict(SMALL, seed=1, window_offsets="first"), "2d8ee6a0de951702"),
    ("walker-walk", "det", dict(updates=30, log_every=5, checkpoint_every=15, seed=2, hidden_layers=2, hidden_units=32,
                                batch_size=32, levels=(0, 1), window_offsets="first"), "16d2d8d1b4d79ae7"),
    ("finger-spin", "stoch", dict(nll_beta=0.5, updates=100), "9cb028f1865595f7"),
    ("walker-walk", "det", dict(dt=0.025, horizon=2, window_offsets="first"), "87a0ed640655e522"),
])
def test_other_configs_keep_their_hashes(task, kind, overrides, digest):
    assert storage.settings_hash(paper_train_config(task, kind, **overrides).to_dict()) == digest


def test_window_offsets_enter_the_settings_only_where_they_change_the_windows():
    # m = 1 (cartpole: 0.01 s model step on 0.01 s data): both choices are the same training, the old hash
    for offsets in ("all", "first"):
        d = paper_train_config("cartpole-swingup", "det", seed=0, window_offsets=offsets, **SMALL).to_dict()
        assert "window_offsets" not in d and storage.settings_hash(d) == "c955467e04e31899"
    # m = 5 (walker stoch: 0.025 s on 0.005 s data): 'first' is what stored runs did, 'all' is new
    first = paper_train_config("walker-walk", "stoch", seed=1, window_offsets="first", **SMALL)
    every = paper_train_config("walker-walk", "stoch", seed=1, **SMALL)
    assert every.window_offsets == "all"  # the default
    assert "window_offsets" not in first.to_dict() and every.to_dict()["window_offsets"] == "all"
    assert {k: v for k, v in every.to_dict().items() if k != "window_offsets"} == first.to_dict()
    assert storage.settings_hash(every.to_dict()) != "2d8ee6a0de951702"
    assert every.resume_settings()["window_offsets"] == "all"  # a 'first' checkpoint is not continued as 'all'
    with pytest.raises(ValueError, match="--window-offsets 'some' is not known; allowed: all, first"):
        first.replace(window_offsets="some")


def test_each_model_field_is_declared_once_and_named_flat():
    train_fields = {f.name for f in dataclasses.fields(TrainConfig)}
    model_fields = {f.name for f in dataclasses.fields(ModelConfig)}
    assert not train_fields & model_fields and set(MODEL_KEYS.values()) <= model_fields
    cfg = paper_train_config("walker-walk", "det", horizon=3, hidden_units=64, updates=10, seed=4)
    assert cfg.model == paper_model("walker", "det").replace(multistep_horizon=3, hidden_units=64)
    assert (cfg.horizon, cfg.dt, cfg.hidden_units, cfg.updates, cfg.seed) == (3, 0.01, 64, 10, 4)
    moved = cfg.replace(horizon=5, learning_rate=1e-3, checkpoint_every=5, log_every=5)
    assert (moved.model.multistep_horizon, moved.model.learning_rate, moved.checkpoint_every) == (5, 1e-3, 5)
    assert moved.model.hidden_units == 64 and cfg.horizon == 3  # frozen: replace makes a copy
    for bad in (lambda: cfg.replace(horizn=2), lambda: paper_train_config("walker-walk", "det", horizn=2)):
        with pytest.raises(ValueError, match="unknown training setting.s. horizn; known: .*horizon"):
            bad()
    with pytest.raises(ValueError, match="--horizon 0 is not allowed"):
        cfg.replace(horizon=0)
    with pytest.raises(ValueError, match="--hidden-units 4 is not allowed; it must be in"):
        ModelConfig("deterministic", 2, 4, "relu", 0.01, 1e-3, 8, 1)


def test_checkpoints_load_without_the_trainer():
    code = ("import sys, warpmb.checkpoints as c; assert callable(c.load_checkpoint); "
            "assert 'warpmb.train' not in sys.modules, 'the trainer was imported'")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
