"""Datasets in and out: LeRobotDataset v3 (read and written with pyarrow and PyAV) imported into the
memory as demonstrations, and the simulator's episodes exported for other tools (docs/data.md)."""

from expres.clients.data.lerobot import DatasetError, LeRobotDataset, LeRobotWriter
from expres.clients.data.mapping import ActionMapping, DatasetMapping, StateMapping
from expres.clients.data.transfer import ImportReport, import_lerobot, record_expert

__all__ = [
    "ActionMapping",
    "DatasetError",
    "DatasetMapping",
    "ImportReport",
    "LeRobotDataset",
    "LeRobotWriter",
    "StateMapping",
    "import_lerobot",
    "record_expert",
]
