"""Tests for cbc_ros.ros.msgs.point_cloud: layout, byte compatibility with sensor_msgs_py, errors.

No rclpy.init(): message objects are plain Python classes.
"""

import array
import sys

import numpy as np
import pytest
from numpy.lib.recfunctions import structured_to_unstructured
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from cbc_ros.ros.msgs.point_cloud import CloudError, cloud_to_arrays, create_cloud, dtype_from_fields, read_structured

# --- Reference: the layout logic of sensor_msgs_py.point_cloud2 --------------------------------
# Re-implemented from ros2/common_interfaces, sensor_msgs_py/sensor_msgs_py/point_cloud2.py (jazzy
# branch; file licensed BSD-3-Clause, Copyright 2008 Willow Garage, Inc.; package Apache-2.0).
# sensor_msgs_py is not installable here. What it does, and what is mirrored below:
#  - dtype_from_fields: native-order numpy type per PointField.datatype; field i without a name is
#    'unnamed_field_<i>'; count > 1 gives sub-fields '<name>_<a>' at offset + a * itemsize;
#    dict dtype {names, formats, offsets} with itemsize = point_step when given.
#  - read_points: np.ndarray(shape=(width*height,), dtype=dtype_from_fields(fields, point_step),
#    buffer=data), with field_names: points[list(field_names)] (names checked to exist), then
#    byte-swapped when is_bigendian differs from the host.
#  - read_points_numpy: asserts that every field after the first, among field_names when given, has
#    the datatype of cloud.fields[0]; then numpy's structured_to_unstructured(read_points(...)).
#  - create_cloud (structured array path): point_step = dtype.itemsize, row_step = that * width,
#    height 1, is_bigendian = host is big-endian, is_dense False, data = the array's raw bytes.
_REF_TYPES = {PointField.INT8: np.int8, PointField.UINT8: np.uint8, PointField.INT16: np.int16,
              PointField.UINT16: np.uint16, PointField.INT32: np.int32,
              PointField.UINT32: np.uint32, PointField.FLOAT32: np.float32,
              PointField.FLOAT64: np.float64}


def ref_dtype_from_fields(fields, point_step=None):
    names, formats, offsets = [], [], []
    for i, field in enumerate(fields):
        base = np.dtype(_REF_TYPES[field.datatype])
        name = field.name if field.name else f'unnamed_field_{i}'
        for a in range(field.count):
            names.append(f'{name}_{a}' if field.count > 1 else name)
            offsets.append(field.offset + a * base.itemsize)
            formats.append(base.str)
    spec = {'names': names, 'formats': formats, 'offsets': offsets}
    if point_step is not None:
        spec['itemsize'] = point_step
    return np.dtype(spec)


def ref_read_points(cloud, field_names=None):
    points = np.ndarray(shape=(cloud.width * cloud.height,),
                        dtype=ref_dtype_from_fields(cloud.fields, cloud.point_step),
                        buffer=cloud.data)
    if field_names is not None:
        assert all(name in points.dtype.names for name in field_names), \
            'Requests field is not in the fields of the PointCloud!'
        points = points[list(field_names)]  # a multi-field view: offsets and itemsize kept
    if (sys.byteorder != 'little') != bool(cloud.is_bigendian):
        points = points.byteswap()  # upstream swaps in place, i.e. inside cloud.data
    return points


def ref_read_points_numpy(cloud, field_names=None):
    # The check of upstream read_points_numpy: every requested field (all, without field_names) other than
    # fields[0] must have fields[0]'s datatype, compared with the *first* field of the cloud.
    assert all(cloud.fields[0].datatype == field.datatype for field in cloud.fields[1:]
               if field_names is None or field.name in field_names), \
        'All fields need to have the same datatype. Use `read_points()` otherwise.'
    return structured_to_unstructured(ref_read_points(cloud, field_names))


def ref_create_cloud(header, fields, points):
    assert points.dtype == ref_dtype_from_fields(fields, points.dtype.itemsize)
    data = array.array('B')
    data.frombytes(memoryview(points).cast('B'))
    cloud = PointCloud2(header=header, height=1, width=points.shape[0], is_dense=False,
                        is_bigendian=sys.byteorder != 'little', fields=fields,
                        point_step=points.dtype.itemsize,
                        row_step=points.dtype.itemsize * points.shape[0])
    cloud.data = data
    return cloud
# ------------------------------------------------------------------------------------------------


HEADER = Header(frame_id='roi')
RNG = np.random.default_rng(7)
N = 12
XYZ32 = {k: RNG.normal(size=N).astype(np.float32) for k in 'xyz'}
MIXED = {'x': RNG.normal(size=N), 'y': RNG.normal(size=N).astype(np.float32),
         'node': RNG.integers(0, 2**32, N, dtype=np.uint32),
         'flag': RNG.integers(0, 256, N, dtype=np.uint8),
         'delta': RNG.integers(-2**31, 2**31, N, dtype=np.int32),
         'z': RNG.normal(size=N)}
NEEDS = {'x': 'float', 'y': 'float', 'node': 'uint', 'flag': 'uint', 'delta': 'int', 'z': 'float'}


def _field(name, offset, datatype=PointField.FLOAT32, count=1):
    return PointField(name=name, offset=offset, datatype=datatype, count=count)


def _raw_cloud(fields, point_step, n, data=None, height=1, row_step=None, bigendian=False):
    width = n // height
    data = bytes(point_step * n) if data is None else data
    return PointCloud2(header=HEADER, height=height, width=width, fields=fields,
                       point_step=point_step, is_bigendian=bigendian,
                       row_step=point_step * width if row_step is None else row_step,
                       data=data, is_dense=True)


def test_layout_is_packed_in_given_order_little_endian():
    cloud = create_cloud(HEADER, MIXED)
    assert [f.name for f in cloud.fields] == list(MIXED)
    assert [f.offset for f in cloud.fields] == [0, 8, 12, 16, 17, 21]
    assert [f.datatype for f in cloud.fields] == [PointField.FLOAT64, PointField.FLOAT32,
                                                  PointField.UINT32, PointField.UINT8,
                                                  PointField.INT32, PointField.FLOAT64]
    assert all(f.count == 1 for f in cloud.fields)
    assert (cloud.point_step, cloud.height, cloud.width) == (29, 1, N)
    assert cloud.row_step == 29 * N and len(cloud.data) == 29 * N
    assert cloud.is_bigendian is False and cloud.is_dense is True
    assert cloud.header.frame_id == 'roi'
    # little-endian on the wire whatever the host: first field read back by hand
    assert np.frombuffer(bytes(cloud.data[:8]), '<f8')[0] == MIXED['x'][0]


@pytest.mark.parametrize('columns', [XYZ32, MIXED], ids=['float32', 'mixed'])
@pytest.mark.parametrize('point_step', [None, 48])
@pytest.mark.parametrize('height', [1, 3])
def test_reference_reader_decodes_our_cloud(columns, point_step, height):
    cloud = create_cloud(HEADER, columns, point_step=point_step, height=height)
    assert cloud.height == height and cloud.width * height == N
    assert cloud.row_step == cloud.point_step * cloud.width
    if point_step:
        assert cloud.point_step == point_step
    ref = ref_read_points(cloud)
    assert ref.dtype == read_structured(cloud).dtype
    for name, values in columns.items():
        np.testing.assert_array_equal(ref[name], values)
        assert ref[name].dtype == values.dtype


def test_padding_bytes_are_zero_and_bytes_match_reference_writer():
    fields = [_field('x', 0, PointField.FLOAT64), _field('id', 12, PointField.UINT32),
              _field('z', 16)]
    points = np.zeros(N, ref_dtype_from_fields(fields, point_step=32))
    points['x'], points['id'], points['z'] = MIXED['x'], MIXED['node'], XYZ32['z']
    ours, ref = create_cloud(HEADER, points), ref_create_cloud(HEADER, fields, points)
    assert bytes(ours.data) == bytes(ref.data)
    assert (ours.point_step, ours.row_step) == (ref.point_step, ref.row_step)
    assert [(f.name, f.offset, f.datatype) for f in ours.fields] == [
        (f.name, f.offset, f.datatype) for f in ref.fields]
    gaps = np.frombuffer(bytes(ours.data), np.uint8).reshape(N, 32)[:, np.r_[8:12, 20:32]]
    assert not gaps.any()


def test_cloud_from_reference_writer_decodes_with_ours():
    fields = [_field('x', 0, PointField.FLOAT64), _field('y', 8), _field('node', 12, 6),
              _field('flag', 16, PointField.UINT8), _field('delta', 20, PointField.INT32)]
    points = np.zeros(N, ref_dtype_from_fields(fields, 24))
    for name in ('x', 'y', 'node', 'flag', 'delta'):
        points[name] = MIXED[name]
    got = cloud_to_arrays(ref_create_cloud(HEADER, fields, points),
                          {k: NEEDS[k] for k in ('x', 'y', 'node')},
                          optional={'flag': 'uint', 'delta': {'int'}, 'absent': 'float'})
    assert set(got) == {'x', 'y', 'node', 'flag', 'delta'}
    for name, values in got.items():
        np.testing.assert_array_equal(values, MIXED[name])
        assert values.dtype == (np.float64 if name in 'xy' else np.int64)


def test_read_structured_matches_reference_with_count_and_unnamed_fields():
    fields = [_field('normal', 0, count=3), _field('', 12, PointField.UINT16),
              _field('i', 14, PointField.INT8)]
    data = RNG.integers(0, 256, 16 * N, dtype=np.uint8).tobytes()
    cloud = _raw_cloud(fields, 16, N, data)
    ours, ref = read_structured(cloud), ref_read_points(cloud)
    assert ours.dtype.names == ('normal_0', 'normal_1', 'normal_2', 'unnamed_field_1', 'i')
    assert ours.dtype == ref.dtype
    assert ours.tobytes() == ref.tobytes()
    assert dtype_from_fields(fields, 16) == ref_dtype_from_fields(fields, 16)


def test_big_endian_cloud_is_decoded_without_touching_the_message():
    fields = [_field('x', 0, PointField.FLOAT64), _field('id', 8, PointField.UINT32)]
    be = np.zeros(N, np.dtype({'names': ['x', 'id'], 'formats': ['>f8', '>u4'],
                               'offsets': [0, 8], 'itemsize': 12}))
    be['x'], be['id'] = MIXED['x'], MIXED['node']
    cloud = _raw_cloud(fields, 12, N, be.tobytes(), bigendian=True)
    before = bytes(cloud.data)
    got = cloud_to_arrays(cloud, {'x': 'float', 'id': 'uint'})
    np.testing.assert_array_equal(got['x'], MIXED['x'])
    np.testing.assert_array_equal(got['id'], MIXED['node'])
    assert bytes(cloud.data) == before
    np.testing.assert_array_equal(ref_read_points(cloud)['x'], MIXED['x'])


def test_organized_cloud_is_flattened_row_by_row():
    cloud = create_cloud(HEADER, XYZ32, height=4)
    assert (cloud.height, cloud.width) == (4, 3)
    got = cloud_to_arrays(cloud, {k: 'float' for k in 'xyz'})
    for k in 'xyz':
        np.testing.assert_array_equal(got[k], XYZ32[k].astype(np.float64))


def test_non_finite_float_field_names_field_and_point():
    x = XYZ32['x'].copy()
    x[[7, 9]] = [np.nan, np.inf]
    cloud = create_cloud(HEADER, dict(XYZ32, x=x), height=3)
    assert cloud.is_dense is False
    with pytest.raises(CloudError, match=r"'x' has 2 non-finite.*point 7 \(row 1, column 3\)"):
        cloud_to_arrays(cloud, {'x': 'float', 'y': 'float'})
    assert np.isnan(cloud_to_arrays(cloud, {'x': 'float'}, check_finite=False)['x'][7])
    y = XYZ32['y'].copy()
    y[0] = -np.inf
    with pytest.raises(CloudError, match=r"'y' has 1 non-finite.*point 0: -inf"):
        cloud_to_arrays(create_cloud(HEADER, dict(XYZ32, y=y)), {'x': 'float'},
                        optional={'y': 'float'})


def test_empty_cloud_rejected_unless_allowed():
    cloud = create_cloud(HEADER, {k: np.zeros(0, np.float32) for k in 'xyz'})
    assert (cloud.width, len(cloud.data), cloud.point_step) == (0, 0, 12)
    with pytest.raises(CloudError, match='empty'):
        cloud_to_arrays(cloud, {'x': 'float'})
    got = cloud_to_arrays(cloud, {'x': 'float'}, allow_empty=True)
    assert got['x'].shape == (0,) and got['x'].dtype == np.float64
    with pytest.raises(CloudError, match='empty'):
        cloud_to_arrays(PointCloud2(), {'x': 'float'})


XYZ_FIELDS = [_field('x', 0), _field('y', 4), _field('z', 8)]
BAD_CLOUDS = {
    'missing': (_raw_cloud(XYZ_FIELDS[:2], 8, 4), r"missing required field\(s\) \['z'\]"),
    'wrong type': (_raw_cloud(XYZ_FIELDS[:2] + [_field('z', 8, PointField.UINT8)], 9, 4),
                   r"'z' has datatype UINT8 \(2\); expected float"),
    'int not uint': (_raw_cloud(XYZ_FIELDS + [_field('id', 12, PointField.INT32)], 16, 4),
                     r"'id' has datatype INT32 \(5\); expected uint"),
    'unsupported code': (_raw_cloud(XYZ_FIELDS[:2] + [_field('z', 8, 9)], 12, 4),
                         "'z' has unsupported datatype code 9"),
    'count 3': (_raw_cloud([_field('x', 0, count=3)], 12, 4), "'x' has count 3; expected 1"),
    'count 0': (_raw_cloud(XYZ_FIELDS + [_field('rgb', 12, count=0)], 16, 4),
                "'rgb' has count 0"),
    'data length': (_raw_cloud(XYZ_FIELDS, 12, 4, bytes(47)), 'data has 47 bytes, expected'),
    'row_step': (_raw_cloud(XYZ_FIELDS, 12, 4, bytes(52), row_step=52), 'row_step 52 !='),
    'point_step small': (_raw_cloud(XYZ_FIELDS, 10, 4), "point_step 10 is smaller.* 12 .*'z'"),
    'overlap': (_raw_cloud([_field('x', 0), _field('y', 2), _field('z', 8)], 12, 4),
                "fields 'x' and 'y' overlap"),
    'duplicate': (_raw_cloud(XYZ_FIELDS + [_field('x', 12)], 16, 4), "duplicate field name 'x'"),
}


@pytest.mark.parametrize('name', BAD_CLOUDS)
def test_malformed_cloud_raises_clear_error(name):
    cloud, pattern = BAD_CLOUDS[name]
    needs = {'x': 'float', 'y': 'float', 'z': 'float'}
    if name == 'count 3':
        needs = {'x': 'float'}
    if name == 'int not uint':
        needs['id'] = 'uint'
    with pytest.raises(CloudError, match=pattern):
        cloud_to_arrays(cloud, needs)
    assert issubclass(CloudError, ValueError)


def test_unrequested_multi_count_field_is_fine():
    cloud = _raw_cloud(XYZ_FIELDS + [_field('normal', 12, count=3)], 24, 4)
    assert set(cloud_to_arrays(cloud, {'x': 'float', 'y': {'float'}, 'z': 'float'})) == set('xyz')


@pytest.mark.parametrize('kwargs, pattern', [
    ({'points': {'x': np.arange(3)}}, r"dtype int64 has no PointField datatype; pass dtypes"),
    ({'points': {'x': np.array([1, 300])}, 'dtypes': {'x': np.uint8}}, r'\[1, 300\] do not fit'),
    ({'points': {'x': np.array([-1, 3])}, 'dtypes': {'x': np.uint32}}, r'\[-1, 3\] do not fit'),
    ({'points': {'x': np.ones(3)}, 'dtypes': {'x': np.int32}}, 'refusing to cast float'),
    ({'points': {'x': np.array([0, 1e39])}, 'dtypes': {'x': np.float32}},
     r"'x': value 1e\+39 at point 1 overflows float32"),
    ({'points': {'x': np.ones(3), 'y': np.ones(4)}}, 'differ in length'),
    ({'points': {'x': np.ones((3, 2))}}, r'must be 1-D, got shape \(3, 2\)'),
    ({'points': {'x': np.ones(4)}, 'height': 3}, 'do not form 3 rows'),
    ({'points': {'x': np.ones(4)}, 'point_step': 4}, 'point_step 4 is smaller'),
    ({'points': {'x': np.ones(4)}, 'dtypes': {'q': np.float32}}, r"unknown fields \['q'\]"),
    ({'points': {}}, 'at least one field'),
])
def test_create_cloud_rejects_bad_input(kwargs, pattern):
    with pytest.raises(CloudError, match=pattern):
        create_cloud(HEADER, **kwargs)


def test_create_cloud_casts_to_requested_types():
    cloud = create_cloud(HEADER, {'x': np.linspace(0, 1, 5), 'id': np.arange(5)},
                         dtypes={'x': np.float32, 'id': np.uint32})
    assert [f.datatype for f in cloud.fields] == [PointField.FLOAT32, PointField.UINT32]
    got = cloud_to_arrays(cloud, {'x': 'float', 'id': 'uint'})
    np.testing.assert_array_equal(got['x'], np.linspace(0, 1, 5).astype(np.float32))
    np.testing.assert_array_equal(got['id'], np.arange(5))


def test_messages_pass_strict_field_checks(monkeypatch):
    """With ROS_PYTHON_CHECK_FIELDS=1 the setters reject numpy ints/bools and non-'B' arrays."""
    import sensor_msgs.msg._point_cloud2 as pc2_module
    import sensor_msgs.msg._point_field as pf_module
    monkeypatch.setattr(pc2_module, 'ros_python_check_fields', '1')
    monkeypatch.setattr(pf_module, 'ros_python_check_fields', '1')
    cloud = create_cloud(HEADER, MIXED, height=2)
    assert cloud._check_fields and cloud.fields[0]._check_fields
    assert isinstance(cloud.data, array.array) and cloud.data.typecode == 'B'
