"""PointCloud2 <-> numpy conversion, byte-compatible with ``sensor_msgs_py.point_cloud2``.

Plain module functions, no Node. The layout follows ``sensor_msgs_py`` (jazzy): one numpy
structured dtype per cloud built from the ``PointField`` list (name, datatype, offset, count; a
field with ``count > 1`` becomes sub-fields ``name_0 .. name_{count-1}``, an unnamed field
``unnamed_field_<i>``) with ``itemsize = point_step``, viewed over ``data`` without per-point
loops.
Unlike ``sensor_msgs_py`` every malformed message raises :class:`CloudError` naming the problem,
and big-endian data is decoded by the dtype's byte order instead of an in-place byte swap.
"""

import array

import numpy as np
from sensor_msgs.msg import PointCloud2, PointField

_TYPES = (('INT8', '<i1'), ('UINT8', '<u1'), ('INT16', '<i2'), ('UINT16', '<u2'),
          ('INT32', '<i4'), ('UINT32', '<u4'), ('FLOAT32', '<f4'), ('FLOAT64', '<f8'))
#: PointField datatype code -> little-endian numpy dtype.
DATATYPES = {getattr(PointField, name): np.dtype(fmt) for name, fmt in _TYPES}
_NAMES = {getattr(PointField, name): name for name, _ in _TYPES}
_CODES = {dt.newbyteorder('='): code for code, dt in DATATYPES.items()}
_KINDS = {'f': 'float', 'u': 'uint', 'i': 'int'}
DUMMY_FIELD_PREFIX = 'unnamed_field'
#: Caps on a cloud's layout, checked before anything is allocated from it: sub-fields (the sum of the
#: fields' counts), characters of one field name, bytes of one point.
MAX_ELEMENTS = 1024
MAX_NAME = 256
MAX_POINT_STEP = 1 << 16


class CloudError(ValueError):
    """A PointCloud2 message or the arrays for one are malformed or do not fit the request."""


def _type_name(code):
    return f'{_NAMES.get(code, "unknown")} ({code})'


def dtype_from_fields(fields, point_step=None, is_bigendian=False):
    """Structured dtype for ``fields``, like ``sensor_msgs_py.point_cloud2.dtype_from_fields``.

    Raises CloudError for an unsupported datatype, count 0, a duplicate name, a field reaching
    past ``point_step`` or two fields sharing bytes.
    """
    _check_layout_size(fields, point_step)
    names, formats, offsets, spans = [], [], [], []
    for i, field in enumerate(fields):
        name = field.name or f'{DUMMY_FIELD_PREFIX}_{i}'
        if field.datatype not in DATATYPES:
            raise CloudError(f'field {name!r} has unsupported datatype code {field.datatype}')
        if field.count < 1:
            raise CloudError(f'field {name!r} has count {field.count}; need at least 1')
        base = DATATYPES[field.datatype]
        base = base.newbyteorder('>') if is_bigendian else base
        spans.append((field.offset, field.offset + base.itemsize * field.count, name))
        for a in range(field.count):
            names.append(f'{name}_{a}' if field.count > 1 else name)
            formats.append(base)
            offsets.append(field.offset + a * base.itemsize)
    seen = set()
    for n in names:                                   # linear: a set, not names.count per name
        if n in seen:
            raise CloudError(f'duplicate field name {n!r}')
        seen.add(n)
    spans.sort()
    for (_, end, name), (start, _, other) in zip(spans, spans[1:]):
        if start < end:
            raise CloudError(f'fields {name!r} and {other!r} overlap (bytes up to {end} and '
                             f'from {start})')
    if point_step is not None and spans and spans[-1][1] > point_step:
        raise CloudError(f'point_step {point_step} is smaller than the fields\' extent '
                         f'{spans[-1][1]} (field {spans[-1][2]!r})')
    spec = {'names': names, 'formats': formats, 'offsets': offsets}
    if point_step is not None:
        spec['itemsize'] = point_step
    try:
        return np.dtype(spec)
    except (ValueError, TypeError) as exc:                 # whatever numpy refuses in a layout
        raise CloudError(f'unusable field layout: {exc}') from exc


def _check_layout_size(fields, point_step):
    """Refuse a layout whose dtype would be huge before building it (cost: one pass over ``fields``)."""
    if len(fields) > MAX_ELEMENTS:
        raise CloudError(f'cloud has {len(fields)} fields; at most {MAX_ELEMENTS} are accepted')
    total = 0
    for i, field in enumerate(fields):
        if len(field.name) > MAX_NAME:
            raise CloudError(f'field {i} has a name of {len(field.name)} characters; at most {MAX_NAME}')
        total += max(int(field.count), 0)
        if total > MAX_ELEMENTS:
            raise CloudError(f'field {field.name or i!r} has count {field.count}: the fields\' counts add up to '
                             f'more than {MAX_ELEMENTS}')
    if point_step is not None and point_step > MAX_POINT_STEP:
        raise CloudError(f'point_step {point_step} exceeds {MAX_POINT_STEP} bytes')


def _cast_column(name, values, target):
    """``values`` as 1-D ``target`` dtype; refuse float->int and integer overflow."""
    values = np.asarray(values)
    if values.ndim != 1:
        raise CloudError(f'field {name!r} must be 1-D, got shape {values.shape}')
    if target is None:
        target = values.dtype
    target = np.dtype(target).newbyteorder('=')
    if target not in _CODES:
        raise CloudError(f'field {name!r}: dtype {target} has no PointField datatype; pass '
                         f'dtypes={{{name!r}: ...}} with one of int8..uint32, float32, float64')
    if np.can_cast(values.dtype, target, 'safe'):
        return values.astype(target, copy=False)
    if values.dtype.kind == 'f' and target.kind in 'iu':
        raise CloudError(f'field {name!r}: refusing to cast float values to {target}')
    if values.dtype.kind in 'iub' and target.kind in 'iu' and values.size:
        info = np.iinfo(target)
        lo, hi = values.min(), values.max()
        if lo < info.min or hi > info.max:
            raise CloudError(f'field {name!r}: values [{lo}, {hi}] do not fit {target}')
    with np.errstate(over='ignore'):
        out = values.astype(target, copy=False)
    if out.dtype.kind == 'f':
        lost = np.flatnonzero(np.isinf(out) & np.isfinite(values))
        if lost.size:
            raise CloudError(f'field {name!r}: value {values[lost[0]]} at point {lost[0]} '
                             f'overflows {target}')
    return out


def _columns(points, dtypes):
    """Cast columns, their offsets (None = pack) and the structured input's itemsize (or None)."""
    offsets = itemsize = None
    if isinstance(points, np.ndarray) and points.dtype.names is not None:
        fields = points.dtype.fields
        offsets = [fields[n][1] for n in points.dtype.names]
        itemsize = points.dtype.itemsize
        points = {n: points[n] for n in points.dtype.names}
    dtypes = dict(dtypes or {})
    unknown = set(dtypes) - set(points)
    if unknown:
        raise CloudError(f'dtypes given for unknown fields {sorted(unknown)}')
    columns = {n: _cast_column(n, v, dtypes.get(n)) for n, v in points.items()}
    if not columns:
        raise CloudError('a cloud needs at least one field')
    if len({len(c) for c in columns.values()}) != 1:
        raise CloudError(f'fields differ in length: {({n: len(c) for n, c in columns.items()})}')
    if offsets is None:
        offsets = np.cumsum([0] + [c.dtype.itemsize for c in columns.values()])[:-1].tolist()
    return columns, offsets, itemsize


def create_cloud(header, points, dtypes=None, point_step=None, height=1):
    """Build a little-endian PointCloud2 from ``points``.

    ``points`` is a mapping name -> 1-D array (fields packed in the given order, no gaps) or a
    1-D structured array (its names, types and offsets are kept). ``dtypes`` maps names to the
    numpy dtype to send (e.g. ``{'x': np.float32, 'id': np.uint32}``); int64 columns need one.
    ``point_step`` pads each point to that many bytes (padding is zero); ``height`` > 1 makes an
    organized cloud of ``height`` rows, point index = row * width + column. ``is_dense`` is True
    when no float field holds NaN or Inf. Raises CloudError for input that does not fit.
    """
    columns, offsets, itemsize = _columns(points, dtypes)
    fields = [PointField(name=n, offset=int(o), datatype=_CODES[c.dtype], count=1)
              for (n, c), o in zip(columns.items(), offsets)]
    dtype = dtype_from_fields(fields, itemsize if point_step is None else point_step)
    n = len(next(iter(columns.values())))
    if height < 1 or n % height:
        raise CloudError(f'{n} points do not form {height} rows of equal width')
    out = np.zeros(n, dtype)
    for name, column in columns.items():
        out[name] = column
    data = array.array('B')
    data.frombytes(out.view(np.uint8))
    dense = all(np.isfinite(c).all() for c in columns.values() if c.dtype.kind == 'f')
    width = n // int(height)
    cloud = PointCloud2(header=header, height=int(height), width=width, fields=fields,
                        is_bigendian=False, point_step=dtype.itemsize,
                        row_step=dtype.itemsize * width, is_dense=bool(dense))
    cloud.data = data  # array.array: the setter takes it as is, without a per-byte check
    return cloud


def read_structured(msg):
    """All points of ``msg`` as a flat structured array (like ``sensor_msgs_py.read_points``).

    The layout is validated; the result is a read-only view of ``msg.data`` in the message's
    byte order, so copy it before keeping it beyond the message.
    """
    if msg.width * msg.height and msg.point_step < 1:
        raise CloudError(f'point_step {msg.point_step} for {msg.width} x {msg.height} points; need at least 1')
    if msg.row_step != msg.point_step * msg.width:
        raise CloudError(f'row_step {msg.row_step} != point_step {msg.point_step} * width '
                         f'{msg.width}')
    if len(msg.data) != msg.row_step * msg.height:
        raise CloudError(f'data has {len(msg.data)} bytes, expected row_step {msg.row_step} * '
                         f'height {msg.height} = {msg.row_step * msg.height}')
    dtype = dtype_from_fields(msg.fields, msg.point_step, bool(msg.is_bigendian))
    if msg.width * msg.height == 0:
        return np.zeros(0, dtype)
    view = np.frombuffer(msg.data, dtype=dtype, count=msg.width * msg.height)
    view.flags.writeable = False
    return view


def _kinds(spec):
    return {spec} if isinstance(spec, str) else set(spec)


def _check_finite(name, column, width, height):
    bad = np.flatnonzero(~np.isfinite(column))
    if bad.size:
        i = int(bad[0])
        where = f' (row {i // width}, column {i % width})' if height > 1 else ''
        raise CloudError(f'field {name!r} has {bad.size} non-finite values; first at point '
                         f'{i}{where}: {column[i]}')


def cloud_to_arrays(msg, required, optional=None, allow_empty=False, check_finite=True):
    """Validate ``msg`` and return its fields as a dict name -> 1-D float64 or int64 array.

    ``required`` and ``optional`` map field names to the acceptable kinds, a set of 'float',
    'uint', 'int' (or one such string). Required fields must exist; optional ones are returned
    only if present. Organized clouds (height > 1) are flattened row by row. Raises CloudError
    for a malformed layout, a missing or wrongly typed field, count != 1, an empty cloud unless
    ``allow_empty``, and (``check_finite``) NaN/Inf in a returned float field.
    """
    points = read_structured(msg)
    if points.size == 0 and not allow_empty:
        raise CloudError(f'cloud is empty (width {msg.width}, height {msg.height})')
    by_name = {f.name: f for f in msg.fields}
    missing = sorted(set(required) - set(by_name))
    if missing:
        raise CloudError(f'missing required field(s) {missing}; cloud has {sorted(by_name)}')
    wanted = dict(optional or {})
    wanted.update(required)
    result = {}
    for name, spec in wanted.items():
        if name not in by_name:
            continue
        field, kinds = by_name[name], _kinds(spec)
        if field.count != 1:
            raise CloudError(f'field {name!r} has count {field.count}; expected 1')
        kind = _KINDS[DATATYPES[field.datatype].kind]
        if kind not in kinds:
            raise CloudError(f'field {name!r} has datatype {_type_name(field.datatype)}; '
                             f'expected {" or ".join(sorted(kinds))}')
        column = points[name].astype(np.float64 if kind == 'float' else np.int64)
        if kind == 'float' and check_finite:
            _check_finite(name, column, msg.width, msg.height)
        result[name] = column
    return result
