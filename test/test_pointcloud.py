from __future__ import annotations

import numpy as np
import pytest

from biloc_core.bags.reader import iter_clouds, open_bag
from biloc_core.errors import PointCloudError
from biloc_core.pointcloud import (
    DATATYPES,
    FLOAT32,
    FLOAT64,
    INT8,
    UINT16,
    UINT32,
    Field,
    decode_pointcloud2,
    encode_xyzirt,
)

from conftest import OUSTER, VLP32C


def pack(
    columns: dict[str, tuple[int, np.ndarray]], point_step: int | None = None, big: bool = False, pad_between: int = 0
):
    """Build PointCloud2 bytes from name -> (datatype, values) with optional padding after each field."""
    order = ">" if big else "<"
    fields, offset = [], 0
    for name, (dt, _) in columns.items():
        fields.append(Field(name, offset, dt))
        offset += DATATYPES[dt][1] + pad_between
    step = point_step or offset
    n = len(next(iter(columns.values()))[1])
    dtype = np.dtype(
        {
            "names": list(columns),
            "formats": [order + DATATYPES[dt][0] for dt, _ in columns.values()],
            "offsets": [f.offset for f in fields],
            "itemsize": step,
        }
    )
    arr = np.zeros(n, dtype)
    for name, (_, vals) in columns.items():
        arr[name] = vals
    return fields, step, arr.tobytes()


@pytest.mark.parametrize("dt", sorted(DATATYPES))
@pytest.mark.parametrize("big", [False, True])
def test_every_datatype_and_endianness(dt: int, big: bool) -> None:
    vals = np.array([1, 2, 3, 100], dtype=np.float64)
    fields, step, data = pack(
        {
            "x": (dt, vals),
            "y": (dt, vals * 0 + 5),
            "z": (dt, vals * 0 + 7),
            "intensity": (dt, vals + 1),
            "ring": (dt, vals - 1),
        },
        big=big,
        pad_between=1,
    )
    c = decode_pointcloud2(fields, data, point_step=step, row_step=step * 4, height=1, width=4, is_bigendian=big)
    np.testing.assert_array_equal(c.xyz[:, 0], vals)
    np.testing.assert_array_equal(c.xyz[:, 1], 5)
    np.testing.assert_array_equal(c.xyz[:, 2], 7)
    np.testing.assert_array_equal(c.intensity, vals + 1)
    np.testing.assert_array_equal(c.ring, vals - 1)
    assert c.xyz.dtype == np.float32 and c.ring.dtype == np.int32


def test_velodyne_layout_roundtrip_and_padding() -> None:
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(100, 3)).astype(np.float32) * 20
    fields, step, data = encode_xyzirt(xyz, np.arange(100.0), np.arange(100) % 32, np.linspace(-0.1, 0, 100))
    assert step == 22 and [f.offset for f in fields] == [0, 4, 8, 12, 16, 18]
    c = decode_pointcloud2(fields, data, point_step=step, row_step=step * 100, height=1, width=100)
    np.testing.assert_array_equal(c.xyz, xyz)
    np.testing.assert_array_equal(c.ring, np.arange(100) % 32)
    np.testing.assert_allclose(c.time, np.linspace(-0.1, 0, 100).astype(np.float32))
    assert c.time.min() < 0  # velodyne driver stamps the sweep end: negative relative times are valid
    # a point_step with trailing padding and a row_step with row padding
    step2 = 32
    fields2, _, data2 = pack(
        {"x": (FLOAT32, xyz[:, 0]), "y": (FLOAT32, xyz[:, 1]), "z": (FLOAT32, xyz[:, 2])}, point_step=step2
    )
    rows = np.frombuffer(data2, np.uint8).reshape(10, 10 * step2)
    padded = np.concatenate([rows, np.full((10, 7), 0xAB, np.uint8)], axis=1).tobytes()
    c2 = decode_pointcloud2(fields2, padded, point_step=step2, row_step=10 * step2 + 7, height=10, width=10)
    np.testing.assert_array_equal(c2.xyz, xyz)
    np.testing.assert_array_equal(c2.row, np.repeat(np.arange(10), 10))


def test_organised_cloud_drops_nan_and_counts() -> None:
    x = np.array([1.0, np.nan, 3.0, 4.0, np.inf, 6.0], np.float32)
    fields, step, data = pack(
        {
            "x": (FLOAT32, x),
            "y": (FLOAT32, np.zeros(6)),
            "z": (FLOAT32, np.zeros(6)),
            "ring": (UINT16, [0, 0, 0, 1, 1, 1]),
        }
    )
    c = decode_pointcloud2(fields, data, point_step=step, row_step=step * 3, height=2, width=3)
    assert c.n_nonfinite == 2 and len(c) == 4
    np.testing.assert_array_equal(c.xyz[:, 0], [1, 3, 4, 6])
    np.testing.assert_array_equal(c.row, [0, 0, 1, 1])
    np.testing.assert_array_equal(c.ring, [0, 0, 1, 1])


def test_aliases_intensity_i_and_l_is_not_a_ring() -> None:
    fields, step, data = pack(
        {"x": (FLOAT32, [1.0]), "y": (FLOAT32, [2.0]), "z": (FLOAT32, [3.0]), "i": (FLOAT32, [42.0]), "l": (INT8, [5])}
    )
    c = decode_pointcloud2(fields, data, point_step=step, row_step=step, height=1, width=1)
    assert c.intensity.tolist() == [42.0]
    assert c.ring is None  # NCLT's laser id is in firing order, not a ring
    assert "l" in c.field_names


def test_float_ring_is_rounded() -> None:
    fields, step, data = pack(
        {
            "x": (FLOAT32, [1.0, 1.0]),
            "y": (FLOAT32, [0.0, 0.0]),
            "z": (FLOAT32, [0.0, 0.0]),
            "ring": (FLOAT32, [2.0, 30.9999]),
        }
    )
    c = decode_pointcloud2(fields, data, point_step=step, row_step=step * 2, height=1, width=2)
    assert c.ring.tolist() == [2, 31]


def test_time_fields_are_normalised_to_relative_seconds() -> None:
    stamp_ns = 1_700_000_000_123_456_789
    base = {"x": (FLOAT32, [1.0, 1.0]), "y": (FLOAT32, [0.0, 0.0]), "z": (FLOAT32, [0.0, 0.0])}
    # Ouster t: uint32 ns since the header stamp
    f, s, d = pack({**base, "t": (UINT32, [0, 50_000_000])})
    c = decode_pointcloud2(f, d, point_step=s, row_step=2 * s, height=1, width=2, stamp_ns=stamp_ns)
    np.testing.assert_allclose(c.time, [0.0, 0.05])
    # absolute float64 seconds
    abs_s = stamp_ns * 1e-9 + np.array([-0.05, 0.02])
    f, s, d = pack({**base, "timestamp": (FLOAT64, abs_s)})
    c = decode_pointcloud2(f, d, point_step=s, row_step=2 * s, height=1, width=2, stamp_ns=stamp_ns)
    np.testing.assert_allclose(c.time, [-0.05, 0.02], atol=1e-6)
    # absolute float64 nanoseconds
    f, s, d = pack({**base, "timestamp": (FLOAT64, stamp_ns + np.array([-5e7, 2e7]))})
    c = decode_pointcloud2(f, d, point_step=s, row_step=2 * s, height=1, width=2, stamp_ns=stamp_ns)
    np.testing.assert_allclose(c.time, [-0.05, 0.02], atol=1e-6)
    with pytest.raises(PointCloudError, match="header stamp"):
        decode_pointcloud2(f, d, point_step=s, row_step=2 * s, height=1, width=2)


def test_malformed_clouds_raise_typed_errors() -> None:
    fields, step, data = pack({"x": (FLOAT32, [1.0]), "y": (FLOAT32, [2.0]), "z": (FLOAT32, [3.0])})
    kw = dict(point_step=step, row_step=step, height=1, width=1)
    with pytest.raises(PointCloudError, match=r"missing \['z'\]"):
        decode_pointcloud2(fields[:2], data, **kw)
    with pytest.raises(PointCloudError, match="expected at least row_step x height"):
        decode_pointcloud2(fields, data[:-1], **kw)
    with pytest.raises(PointCloudError, match="point_step 8 is smaller than the fields"):
        decode_pointcloud2(fields, data, point_step=8, row_step=8, height=1, width=1)
    with pytest.raises(PointCloudError, match="unknown datatype 9"):
        decode_pointcloud2([Field("x", 0, 9), *fields[1:]], data, **kw)
    with pytest.raises(PointCloudError, match="height must be >= 0; found -1"):
        decode_pointcloud2(fields, data, point_step=step, row_step=step, height=-1, width=1)
    with pytest.raises(PointCloudError, match="row_step 4 is smaller than width x point_step"):
        decode_pointcloud2(fields, data, point_step=step, row_step=4, height=1, width=1)


@pytest.mark.real_bags
def test_real_velodyne_and_ouster_bags_decode_as_their_readmes_state() -> None:
    with open_bag(VLP32C) as r:
        clouds = list(iter_clouds(r, "/velodyne_points"))
    assert [len(c) for _, _, c in clouds] == [26330, 26331, 26317, 25960, 26367]
    for _, frame, c in clouds:
        assert frame == "velodyne" and c.n_nonfinite == 0
        assert sorted(np.unique(c.ring).tolist()) == list(range(32))
        assert 0.0 <= c.time.min() and c.time.max() <= 0.1002
    expected_valid = {"os1_32_g": (27310, 5458), "os2_32_u0": (28541, 4227), "os0_32_u1": (21631, 11137)}
    for name, bag in OUSTER.items():
        with open_bag(bag) as r:
            ((_, frame, c),) = list(iter_clouds(r, "/ouster/points"))
        assert (len(c), c.n_nonfinite) == expected_valid[name]
        assert frame == "os_sensor" and c.height == 32 and c.width == 1024
        # organised: ring equals the row for every kept point
        np.testing.assert_array_equal(c.ring, c.row)


def test_absent_fields_are_left_out_not_zero_filled() -> None:
    xyz = np.ones((3, 3), np.float32)
    fields, step, data = encode_xyzirt(xyz, intensity=np.array([1.0, 2.0, 3.0]))
    assert [f.name for f in fields] == ["x", "y", "z", "intensity"] and step == 16
    c = decode_pointcloud2(fields, data, point_step=step, row_step=3 * step, height=1, width=3)
    assert c.ring is None and c.time is None and c.intensity.tolist() == [1.0, 2.0, 3.0]


@pytest.mark.parametrize("native", [True, False], ids=["c-gather", "numpy"])
def test_fast_xyz_paths_agree(monkeypatch: pytest.MonkeyPatch, native: bool) -> None:
    import biloc_core.pointcloud as pc

    assert pc._native is not None, "the C extension is not built"
    if not native:
        monkeypatch.setattr(pc, "_native", None)
    rng = np.random.default_rng(5)
    xyz = rng.normal(size=(333, 3)).astype(np.float32)
    # x, y, z adjacent (velodyne) and scattered with padding (y before x)
    for cols in (
        {"x": (FLOAT32, xyz[:, 0]), "y": (FLOAT32, xyz[:, 1]), "z": (FLOAT32, xyz[:, 2])},
        {"y": (FLOAT32, xyz[:, 1]), "x": (FLOAT32, xyz[:, 0]), "z": (FLOAT32, xyz[:, 2])},
    ):
        fields, step, data = pack(cols, pad_between=3 if cols and "y" == next(iter(cols)) else 0)
        c = decode_pointcloud2(fields, data, point_step=step, row_step=step * 333, height=1, width=333)
        np.testing.assert_array_equal(c.xyz, xyz)
