"""The dataset layer is the one door to HDF5: every accessor of ``Dataset`` and of the training
loaders' ``Bulk`` reader hands out numpy arrays and plain values, never an h5py object, so no
caller can read around the checksums or hold a handle across a fork."""

import inspect

import h5py
import numpy as np

from hybridmech.data import open_dataset
from hybridmech.data.reader import Bulk, CheckedChannel, Dataset, bulk_reader


def _h5py_objects(value, path="value", seen=None) -> list[str]:
    """Where in ``value`` (dicts, lists, tuples, dataclass-like objects one level deep) an h5py object sits."""
    if isinstance(value, h5py.HLObject | h5py.AttributeManager) or type(value).__module__.startswith("h5py"):
        return [path]
    if isinstance(value, dict):
        return [p for k, v in value.items() for p in _h5py_objects(v, f"{path}[{k!r}]")]
    if isinstance(value, list | tuple):
        return [p for i, v in enumerate(value) for p in _h5py_objects(v, f"{path}[{i}]")]
    if hasattr(value, "__dict__") and not isinstance(value, type | np.ndarray) and type(value).__module__.startswith("hybridmech"):
        return [p for k, v in vars(value).items() if not k.startswith("_") for p in _h5py_objects(v, f"{path}.{k}")]
    return []


def _public(cls) -> list[str]:
    return sorted(name for name in dir(cls) if not name.startswith("_"))


def test_every_dataset_accessor_returns_arrays_and_plain_values(dof6):
    with open_dataset(dof6) as ds:
        model = ds.config_model(0)
        calls = {  # every public method, with arguments; a new accessor must be added here
            "actuator_indices": (model,),
            "channel": ("q",),
            "check_data": (),
            "config_attrs": (0,),
            "config_home": (0,),
            "config_mjcf": (0,),
            "config_model": (0,),
            "episode": (0,),
            "episodes_per_config": (),
            "read": ("q", 0),
            "split": ("train",),
            "stats": ("q",),
        }
        methods = [n for n in _public(Dataset) if callable(getattr(Dataset, n)) and n != "close"]
        assert sorted(calls) == methods, "every public method of Dataset is checked here"
        found = []
        for name in _public(ds):
            if name == "close":
                continue
            value = getattr(ds, name)
            value = value(*calls[name]) if name in calls else value
            if isinstance(value, CheckedChannel):
                assert isinstance(value[0:3], np.ndarray) and isinstance(np.asarray(value), np.ndarray)
                assert not hasattr(value, "id") and not hasattr(value, "file")  # no way through to the h5py dataset
                value = (value.shape, value.dtype, value.ndim)
            found += _h5py_objects(value, f"Dataset.{name}")
        assert not found, found


def test_the_training_reader_returns_arrays(dof6):
    reader = bulk_reader(dof6)
    assert isinstance(reader.episode("q_exact", 0), np.ndarray) and "q_exact" in reader
    public = [n for n in _public(Bulk) if callable(getattr(Bulk, n))]
    assert public == ["check", "episode"]
    found = [p for name in _public(reader) if not callable(getattr(reader, name)) for p in _h5py_objects(getattr(reader, name), f"Bulk.{name}")]
    assert not found, found
    assert inspect.signature(bulk_reader).return_annotation in ("Bulk", Bulk)
