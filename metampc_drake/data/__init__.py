"""The shipped data: checkpoints, datasets, the paper's track and reference numbers (files in this
folder; ``SOURCES.md`` says where each comes from).  No imports beyond the standard library: the
command line reads these names before numpy loads."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

#: shipped checkpoints, per system and method (files in ``metampc_drake/data``)
SHIPPED = {"mountain-car": {"mmpc": "mountain_car_mmpc.pt"},
           "race-car": {m: f"race_car_{m}.pt" for m in ("mmpc", "mmpc-gp", "alpaca")},
           "cart-pole": {m: f"cart_pole_{m}.pt" for m in ("mmpc", "mmpc-gp", "alpaca")}}
#: the shipped mountain-car meta-training dataset
SHIPPED_DATASET = "mountain_car_tasks.npz"
#: the shipped cart-pole task datasets (the third system): 7 training and 3 held-out tasks
CART_POLE_DATASETS = {"train": "cart_pole_tasks.npz", "test": "cart_pole_test_tasks.npz"}


def data_path(name: str) -> Path:
    """The path of the shipped data file ``name``."""
    return Path(str(resources.files(__name__) / name))
