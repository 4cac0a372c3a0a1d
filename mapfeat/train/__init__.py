"""Training the paper's driving model from the feature store (docs/train.md).

torch is imported lazily: ``import mapfeat.train`` is cheap, the names below load their
modules on first use.
"""

from __future__ import annotations

import importlib

__all__ = [
    "TrainConfig",
    "DataConfig",
    "SplitConfig",
    "ModelConfig",
    "ObjectiveConfig",
    "TrainerConfig",
    "load_config",
    "dump_config",
    "DEMO_OVERRIDES",
    "QUICK_OVERRIDES",
    "DriveletDataset",
    "split_drives",
    "build_model",
    "DrivingModel",
    "Discriminator",
    "Objective",
    "RouteMapRenderer",
    "train",
    "load_run",
    "predict",
]

_EXPORTS: dict[str, str] = {
    "TrainConfig": "mapfeat.train.config",
    "DataConfig": "mapfeat.train.config",
    "SplitConfig": "mapfeat.train.config",
    "ModelConfig": "mapfeat.train.config",
    "ObjectiveConfig": "mapfeat.train.config",
    "TrainerConfig": "mapfeat.train.config",
    "load_config": "mapfeat.train.config",
    "dump_config": "mapfeat.train.config",
    "DEMO_OVERRIDES": "mapfeat.train.config",
    "QUICK_OVERRIDES": "mapfeat.train.config",
    "DriveletDataset": "mapfeat.train.data",
    "split_drives": "mapfeat.train.data",
    "build_model": "mapfeat.train.model",
    "DrivingModel": "mapfeat.train.model",
    "Discriminator": "mapfeat.train.model",
    "Objective": "mapfeat.train.objective",
    "RouteMapRenderer": "mapfeat.train.routemap",
    "train": "mapfeat.train.trainer",
    "load_run": "mapfeat.train.trainer",
    "predict": "mapfeat.train.trainer",
}


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'mapfeat.train' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
