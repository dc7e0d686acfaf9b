#!/usr/bin/env python3
"""Checks that a PFM written by msder reads back with the numpy reader the MVSNet repos use.

Usage: python3 tools/check_pfm_numpy.py FILE.pfm [WIDTH HEIGHT]
Needs numpy (pip install numpy). Prints the shape, value range and the top-left value.
"""
import re
import sys

import numpy as np


def read_pfm(path):
    # The reader of MVSNet / CasMVSNet (datasets/data_io.py), restated.
    with open(path, "rb") as f:
        header = f.readline().decode("utf-8").rstrip()
        if header == "PF":
            color = True
        elif header == "Pf":
            color = False
        else:
            raise Exception("Not a PFM file.")
        dim_match = re.match(r"^(\d+)\s(\d+)\s$", f.readline().decode("utf-8"))
        if not dim_match:
            raise Exception("Malformed PFM header.")
        width, height = map(int, dim_match.groups())
        scale = float(f.readline().rstrip())
        endian = "<" if scale < 0 else ">"
        data = np.fromfile(f, endian + "f")
        shape = (height, width, 3) if color else (height, width)
        data = np.reshape(data, shape)
        data = np.flipud(data)
    return data, scale


if __name__ == "__main__":
    data, scale = read_pfm(sys.argv[1])
    print(f"shape {data.shape} scale {scale} min {data.min()} max {data.max()} top-left {data[0, 0]}")
    if len(sys.argv) == 4:
        assert data.shape[:2] == (int(sys.argv[3]), int(sys.argv[2])), "size differs"
