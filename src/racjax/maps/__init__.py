"""Workspace maps: the grid spec, per-tile reductions, the job runner, the HDF5 file format and
lookup tables.
"""
