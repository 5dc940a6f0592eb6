"""Workspace maps: grid spec (spec), per-tile summaries (summaries), job planning (job), the
crash-consistent journal and final file (store), the HDF5 layout and readers (mapfile), the
tile runner (runner), --refine glue (refine) and lookup tables (lookup). docs/maps.md."""
