"""Small shared pieces: input validation, atomic file output, configuration, runs of flags, tensor helpers."""

from torchtrack.core.checks import InputError, check_shape, check_finite, known_keys
from torchtrack.core.io import read_json_object, atomic_dir, atomic_write_bytes, atomic_write_json, atomic_save_npz
from torchtrack.core.config import load_config, apply_overrides, merge_config
from torchtrack.core.runs import true_runs
from torchtrack.core.tensors import index_dtype, small_sum

__all__ = [
    "InputError", "check_shape", "check_finite",
    "read_json_object", "atomic_dir", "atomic_write_bytes", "atomic_write_json", "atomic_save_npz",
    "load_config", "apply_overrides", "merge_config", "true_runs", "small_sum", "index_dtype",
]
