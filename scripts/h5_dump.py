#!/usr/bin/env python3
"""Read an HDF5 file with h5py and print, as JSON, every dataset's shape, dtype and (for
numeric data) float64 sum, plus scalar values. tests/python_crosscheck.rs compares this with
what preflab wrote.

usage: h5_dump.py FILE
"""
import json
import sys

import h5py
import numpy as np


def main():
    out = {}

    def visit(name, obj):
        if not isinstance(obj, h5py.Dataset):
            return
        v = obj[()]
        entry = {"shape": list(obj.shape), "dtype": str(obj.dtype),
                 "compression": obj.compression, "chunks": list(obj.chunks) if obj.chunks else None}
        if obj.shape == ():
            entry["value"] = v.decode() if isinstance(v, bytes) else v.item()
        elif obj.dtype == np.bool_:
            entry["sum"] = int(np.sum(v))
        else:
            entry["sum"] = float(np.sum(np.asarray(v, np.float64)))
        out[name] = entry

    with h5py.File(sys.argv[1], "r") as f:
        f.visititems(visit)
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
