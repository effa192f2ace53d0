"""Readers (and a writer) of pretraining instances: the original database and a directory format."""

from emma_jax.data.sources.directory import read_directory, write_directory
from emma_jax.data.sources.errors import ErrorPolicy, MissingFeaturesError, SkipReport
from emma_jax.data.sources.instance_db import count_db_rows, read_instance_db
from emma_jax.data.sources.torch_pickle import TorchFileError, load_torch_file

__all__ = [
    "ErrorPolicy",
    "MissingFeaturesError",
    "SkipReport",
    "TorchFileError",
    "count_db_rows",
    "load_torch_file",
    "read_directory",
    "read_instance_db",
    "write_directory",
]
