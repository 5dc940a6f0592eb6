"""The journal's stored chunks (racjax.maps.store): HDF5's own filter pipeline is the oracle.

Tile files hold each variable as the HDF5 chunk it becomes in the final file (byte shuffle +
deflate, padded to the chunk shape with the fill value at the grid's edges); the writer copies
them in with a direct chunk write. These tests check that h5py (HDF5's shuffle and deflate
filters) reads those chunks back as the arrays, and that chunks HDF5 compressed itself decode
with racjax's decoder, for float64 and uint8 variables, trailing dimensions and edge tiles.
"""

from __future__ import annotations

import hashlib
import json
import struct

import h5py
import numpy as np
import pytest

from racjax.maps import store

CASES = [  # (dtype, full shape, chunk shape, tile origin, tile shape)
    ("<f8", (5, 4, 3), (2, 4, 3), (0, 0, 0), (2, 4, 3)),
    ("<f8", (5, 4, 3, 7), (2, 4, 3, 7), (4, 0, 0), (1, 4, 3)),  # edge tile, joint axis
    ("|u1", (5, 4, 3), (2, 4, 3), (4, 0, 0), (1, 4, 3)),  # flags, edge tile
    ("<f8", (3, 5, 2, 1), (3, 2, 2, 1), (0, 4, 0), (3, 1, 2)),
]


def _data(dtype: str, shape: tuple[int, ...], seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if dtype == "|u1":
        return rng.integers(0, 2, shape).astype(np.uint8)
    a = rng.standard_normal(shape)
    a[rng.random(shape) < 0.2] = np.nan  # unreachable tips
    return a


def _dataset(f: h5py.File, dtype: str, shape, chunk) -> h5py.Dataset:
    """As racjax.maps.mapfile.write_layout creates a variable."""
    return f.create_dataset(
        "v",
        shape=shape,
        dtype=np.dtype(dtype),
        chunks=chunk,
        compression="gzip",
        compression_opts=1,
        shuffle=True,
        fillvalue=255 if dtype == "|u1" else np.nan,
    )


@pytest.mark.parametrize(("dtype", "shape", "chunk", "origin", "tile"), CASES)
def test_stored_chunks_read_back_through_hdf5(tmp_path, dtype, shape, chunk, origin, tile):
    a = _data(dtype, tile + tuple(shape[3:]), 1)
    path = tmp_path / "direct.h5"
    with h5py.File(path, "w") as f:
        ds = _dataset(f, dtype, shape, chunk)
        offset = origin + (0,) * (len(shape) - 3)
        ds.id.write_direct_chunk(offset, store.encode_chunk(a, chunk, 1), 0)
    with h5py.File(path, "r") as f:
        sl = tuple(slice(o, o + n) for o, n in zip(origin, tile))
        got = f["v"][sl]
    assert got.dtype == a.dtype and got.shape == a.shape
    assert got.tobytes() == a.tobytes()  # bitwise, NaN payloads included


@pytest.mark.parametrize(("dtype", "shape", "chunk", "origin", "tile"), CASES)
def test_chunks_compressed_by_hdf5_decode_with_racjax(tmp_path, dtype, shape, chunk, origin, tile):
    a = _data(dtype, tile + tuple(shape[3:]), 2)
    path = tmp_path / "hdf5.h5"
    sl = tuple(slice(o, o + n) for o, n in zip(origin, tile))
    with h5py.File(path, "w") as f:
        _dataset(f, dtype, shape, chunk)[sl] = a
    with h5py.File(path, "r") as f:
        mask, blob = f["v"].id.read_direct_chunk(origin + (0,) * (len(shape) - 3))
    assert mask == 0
    got = store.decode_chunk(blob, dtype, chunk, a.shape)
    assert got.tobytes() == a.tobytes()
    # and racjax pads an edge chunk with the fill value, as HDF5 does
    full = store.decode_chunk(store.encode_chunk(a, chunk, 1), dtype, chunk, chunk)
    assert full.tobytes() == store.decode_chunk(blob, dtype, chunk, chunk).tobytes()


def test_a_tile_file_round_trips_and_every_checksum_counts():
    arrays = {
        "best_measure": _data("<f8", (1, 2, 2), 3),
        "best_joint_angles": _data("<f8", (1, 2, 2, 5), 4),
        "reachable": _data("|u1", (1, 2, 2), 5),
    }
    data = store.encode_tile(7, "fp", arrays, tile=(2, 2, 2))
    tile = store.decode_tile(data, 7, "fp")
    for name, a in tile.arrays().items():
        assert a.tobytes() == arrays[name].tobytes() and a.shape == arrays[name].shape
    (n,) = struct.unpack("<Q", data[8:16])
    header = json.loads(data[16 : 16 + n])
    for e in header["arrays"]:
        assert e["chunk"] == [2, 2, 2, *e["shape"][3:]]
        assert e["data_sha256"] == hashlib.sha256(arrays[e["name"]].tobytes()).hexdigest()
    with pytest.raises(store.TileError, match="another tile"):
        store.decode_tile(data, 6, "fp")
    for pos in (20, len(data) - 3):  # the header, the last chunk
        bad = bytearray(data)
        bad[pos] ^= 0x01
        with pytest.raises(store.TileError, match="checksum"):
            store.decode_tile(bytes(bad), 7, "fp")
