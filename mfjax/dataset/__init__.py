"""The trajectory dataset: on-disk format, writer, reader, validation, MetaFold interop.

See `mfjax.dataset.format` for the record fields and the directory layout.
"""

from mfjax.dataset.format import ARRAY_FIELDS, STRING_FIELDS, SplitRule
from mfjax.dataset.interop import export_metafold_h5, import_metafold_raw, read_metafold_h5
from mfjax.dataset.reader import TrajectoryDataset, load_manifest
from mfjax.dataset.synthetic import synthetic_records
from mfjax.dataset.validate import validate_dataset
from mfjax.dataset.writer import ShardWriter, write_dataset

__all__ = [
    "ARRAY_FIELDS", "STRING_FIELDS", "SplitRule", "ShardWriter", "TrajectoryDataset",
    "export_metafold_h5", "import_metafold_raw", "load_manifest", "read_metafold_h5",
    "synthetic_records", "validate_dataset", "write_dataset",
]
