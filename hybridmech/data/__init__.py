"""The dataset layer, the only door to HDF5: ``schema`` (format constants, layout, checksums),
``writer`` (laying a file out, crash-safe writes, finishing a run), ``reader`` (``open_dataset``
and its typed accessors) and ``verify`` (physics checks against the embedded models)."""

from hybridmech.data.reader import Dataset, open_dataset

__all__ = ["Dataset", "open_dataset"]
