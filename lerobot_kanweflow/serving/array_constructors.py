"""numpy arrays, numpy scalars and torch tensors for the decoder, rebuilt from checked (shape, dtype, bytes).

How they are pickled (numpy 1 names its module `numpy.core`, numpy 2 `numpy._core`):

- a numpy array: `_reconstruct(ndarray, (0,), b'b')` then BUILD `(1, shape, dtype, is_fortran, data)`
  (protocols 2-4, and non-contiguous arrays), or `_frombuffer(buffer, dtype, shape, order)` (protocol 5);
- a dtype: `dtype(typestr, align, copy)` then BUILD `(3, byte_order, subarray, names, fields, elsize,
  alignment, flags)`; a scalar: `scalar(dtype, data)`;
- a torch tensor: `_rebuild_tensor_v2(storage, offset, size, stride, requires_grad, backward_hooks)`, a
  view of at most as many elements as its storage holds, inside it,
  its storage `torch.storage._load_from_bytes(data)` with `data` in `torch.save`'s legacy format: five
  pickles (magic number, format version, system info, the storage as a persistent id, the storage
  keys), then the storage's element count (int64, little-endian) and its raw bytes.

numpy's and torch's own functions trust these arguments: `ndarray(shape, dtype, buffer, offset)` reads
wherever the offset points, a dtype's state may declare an object field and clear the flag that says
so, an object array over raw bytes dereferences them, and a shape is allocated before any data is
read. Here the dtype is built from its type string only, and only for bool and numeric types; the
data must be exactly shape x itemsize bytes; every array is a fresh copy of those bytes; and the
size is charged to the message's budget before numpy or torch is called.
"""

import io
import math
from collections import OrderedDict

import numpy as np
import torch

from lerobot_kanweflow.serving.pickle_machine import (
    Constructor,
    Intermediate,
    Pending,
    PickleMachine,
    RefusedMessage,
    describe,
    expect_args,
)

NUMERIC_TYPESTRS = frozenset(
    {"b1", "i1", "i2", "i4", "i8", "u1", "u2", "u4", "u8", "f2", "f4", "f8", "c8", "c16"}
)
SCALAR_TYPES = frozenset(np.dtype(typestr).type for typestr in NUMERIC_TYPESTRS)
BYTE_ORDERS = frozenset({"<", ">", "|", "="})
MAX_NDIM = 32
MAX_DIM = 1 << 62
# Charged per array or tensor besides its data: the object and its shape and strides.
ARRAY_OVERHEAD_BYTES = 256

# torch.save's legacy format (torch/serialization.py).
TORCH_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
TORCH_LEGACY_VERSION = 1001
TORCH_STORAGE_DTYPES = {
    "BoolStorage": torch.bool,
    "ByteStorage": torch.uint8,
    "CharStorage": torch.int8,
    "ShortStorage": torch.int16,
    "IntStorage": torch.int32,
    "LongStorage": torch.int64,
    "HalfStorage": torch.float16,
    "BFloat16Storage": torch.bfloat16,
    "FloatStorage": torch.float32,
    "DoubleStorage": torch.float64,
    "ComplexFloatStorage": torch.complex64,
    "ComplexDoubleStorage": torch.complex128,
}


def _numeric_dtype(value, what: str) -> np.dtype:
    if (
        not isinstance(value, np.dtype)
        or value.kind not in "biufc"
        or value.hasobject
        or value.fields is not None
    ):
        raise RefusedMessage(
            f"{what}: the dtype must be a bool or numeric numpy dtype, got {describe(value)}"
        )
    return value


def _shape(value, what: str) -> tuple[int, ...]:
    if (
        type(value) is not tuple
        or len(value) > MAX_NDIM
        or any(type(size) is not int or not 0 <= size < MAX_DIM for size in value)
    ):
        raise RefusedMessage(f"{what}: the shape must be a tuple of at most {MAX_NDIM} non-negative ints")
    return value


def numpy_array(
    machine: PickleMachine, data, dtype: np.dtype, shape: tuple[int, ...], order: str, native: bool = False
) -> np.ndarray:
    """A new `shape` array holding a copy of `data`, bytes of `dtype` in `order` ("C" or "F"); in the native
    byte order if `native` (as numpy's own array state is unpickled), else of `dtype` itself."""
    if type(data) is not bytes and type(data) is not bytearray:
        raise RefusedMessage(f"numpy array data must be bytes, got {describe(data)}")
    count = math.prod(shape)
    if len(data) != count * dtype.itemsize:
        raise RefusedMessage(
            f"numpy array of shape {shape} and dtype {dtype}: {len(data)} bytes of data for {count * dtype.itemsize}"
        )
    machine.budget.charge(len(data) + ARRAY_OVERHEAD_BYTES, "a numpy array")
    built = dtype.newbyteorder("=") if native else dtype
    if count == 0:
        return np.empty(shape, dtype=built, order=order)
    return (
        np.frombuffer(data, dtype=dtype, count=count).reshape(shape, order=order).astype(built, order=order)
    )


class PendingArray(Pending):
    """What `_reconstruct` returns: an array that gets its shape, dtype and data from BUILD."""

    def finish(self, machine, state):
        if type(state) is not tuple or len(state) != 5 or type(state[0]) is not int or state[0] != 1:
            raise RefusedMessage("a numpy array's state must be (1, shape, dtype, is_fortran, data)")
        _, shape, dtype, is_fortran, data = state
        if type(is_fortran) is not bool:
            raise RefusedMessage(f"a numpy array's is_fortran must be a bool, got {describe(is_fortran)}")
        what = "numpy array"
        order = "F" if is_fortran else "C"
        return numpy_array(
            machine, data, _numeric_dtype(dtype, what), _shape(shape, what), order, native=True
        )


class PendingDtype(Pending):
    """What `dtype(typestr, ...)` returns: the dtype of `typestr`, in the byte order BUILD gives."""

    def __init__(self, typestr: str):
        super().__init__()
        self.typestr = typestr

    def finish(self, machine, state):
        if type(state) is not tuple or len(state) != 8:
            raise RefusedMessage("a numpy dtype's state must be a tuple of 8")
        version, order, subarray, names, fields, elsize, alignment, flags = state
        # What numpy writes for a bool or numeric dtype: no subarray, fields, size or flags of its own.
        if not (
            type(version) is int
            and version == 3
            and type(order) is str
            and order in BYTE_ORDERS
            and subarray is None
            and names is None
            and fields is None
            and type(elsize) is int
            and elsize == -1
            and type(alignment) is int
            and alignment == -1
            and type(flags) is int
            and flags == 0
        ):
            raise RefusedMessage(
                f"numpy dtype {self.typestr}: a state other than numpy's for a bool or numeric dtype"
            )
        dtype = np.dtype(self.typestr)
        return dtype.newbyteorder(order) if order in "<>" else dtype


def _reconstruct(machine, args):
    cls, shape, typecode = expect_args(args, 3, "numpy's _reconstruct")
    if (
        cls is not NDARRAY
        or type(shape) is not tuple
        or len(shape) != 1
        or type(shape[0]) is not int
        or shape[0] != 0
        or type(typecode) is not bytes
        or typecode != b"b"
    ):
        raise RefusedMessage(
            "numpy's _reconstruct is called as numpy pickles an array: (ndarray, (0,), b'b')"
        )
    return PendingArray()


def _dtype(machine, args):
    typestr, align, copy = expect_args(args, 3, "numpy.dtype")
    if type(typestr) is not str or typestr not in NUMERIC_TYPESTRS:
        raise RefusedMessage(f"numpy dtype {describe(typestr)}: only bool and numeric dtypes are built")
    if type(align) not in (bool, int) or type(copy) not in (bool, int):
        raise RefusedMessage("numpy.dtype's align and copy must be bools")
    return PendingDtype(typestr)


def _scalar(machine, args):
    dtype, data = expect_args(args, 2, "numpy's scalar")
    dtype = _numeric_dtype(dtype, "numpy scalar")
    if type(data) is not bytes or len(data) != dtype.itemsize:
        raise RefusedMessage(f"a numpy {dtype} scalar's data must be {dtype.itemsize} bytes")
    machine.budget.charge(ARRAY_OVERHEAD_BYTES, "a numpy scalar")
    return np.frombuffer(data, dtype=dtype, count=1)[0]


def _frombuffer(machine, args):
    buffer, dtype, shape, order = expect_args(args, 4, "numpy's _frombuffer")
    if type(order) is not str or order not in ("C", "F"):
        raise RefusedMessage(f"numpy's _frombuffer order must be 'C' or 'F', got {describe(order)}")
    what = "numpy array"
    return numpy_array(machine, buffer, _numeric_dtype(dtype, what), _shape(shape, what), order)


class StorageType(Constructor):
    """A torch storage class (`torch.FloatStorage`, ...) named in a storage's persistent id."""

    def __init__(self, name: str, dtype: torch.dtype):
        super().__init__(f"torch.{name}")
        self.dtype = dtype


class StorageId:
    """A storage's persistent id in `torch.save`'s legacy format: its key, element type and element count."""

    def __init__(self, key: str, dtype: torch.dtype, numel: int):
        self.key, self.dtype, self.numel = key, dtype, numel


class TensorStorage(Intermediate):
    """What `_load_from_bytes` returns: a storage's elements as a flat tensor, for `_rebuild_tensor_v2` only."""

    def __init__(self, flat: torch.Tensor):
        self.flat = flat


def _storage_id(machine, pid) -> StorageId:
    if not (
        type(pid) is tuple
        and len(pid) == 6
        and type(pid[0]) is str
        and pid[0] == "storage"
        and isinstance(pid[1], StorageType)
        and type(pid[2]) is str
        and type(pid[3]) is str
        and pid[3] == "cpu"
        and type(pid[4]) is int
        and pid[4] >= 0
        and pid[5] is None
    ):
        raise RefusedMessage(
            "a tensor storage's persistent id must be ('storage', <storage type>, key, 'cpu', numel, None)"
        )
    return StorageId(pid[2], pid[1].dtype, pid[4])


STORAGE_FORMAT_CONSTRUCTORS = {
    ("torch", name): StorageType(name, dtype) for name, dtype in TORCH_STORAGE_DTYPES.items()
}


def _load_from_bytes(machine, args) -> TensorStorage:
    (data,) = expect_args(args, 1, "torch.storage._load_from_bytes")
    if type(data) is not bytes:
        raise RefusedMessage(f"a tensor storage must be bytes, got {describe(data)}")
    file = io.BytesIO(data)
    reader = machine.nested(STORAGE_FORMAT_CONSTRUCTORS, persistent_load=_storage_id)
    magic, version, system = reader.load(file), reader.load(file), reader.load(file)
    if not (
        type(magic) is int
        and magic == TORCH_LEGACY_MAGIC
        and type(version) is int
        and version == TORCH_LEGACY_VERSION
    ):
        raise RefusedMessage("a tensor storage not in torch.save's legacy format")
    if type(system) is not dict or system.get("little_endian") is not True:
        raise RefusedMessage("a tensor storage saved on a big-endian machine")
    storage, keys = reader.load(file), reader.load(file)
    if (
        type(storage) is not StorageId
        or type(keys) is not list
        or len(keys) != 1
        or type(keys[0]) is not str
        or keys[0] != storage.key
    ):
        raise RefusedMessage("a tensor storage's data must be one storage")
    itemsize = torch.empty((), dtype=storage.dtype).element_size()
    numel = int.from_bytes(file.read(8), "little", signed=True)
    raw = memoryview(data)[file.tell() :]  # the elements, not copied before they are checked and charged
    if numel != storage.numel or len(raw) != numel * itemsize:
        raise RefusedMessage(
            f"a tensor storage of {storage.numel} {storage.dtype} elements: {numel} elements and {len(raw)} bytes of data"
        )
    machine.budget.charge(len(raw) + ARRAY_OVERHEAD_BYTES, "a tensor storage")
    if numel == 0:
        return TensorStorage(torch.empty(0, dtype=storage.dtype))
    return TensorStorage(torch.frombuffer(bytearray(raw), dtype=storage.dtype))


def _rebuild_tensor(machine, args) -> torch.Tensor:
    if len(args) not in (6, 7):
        raise RefusedMessage(f"torch's _rebuild_tensor_v2 takes 6 or 7 arguments, got {len(args)}")
    storage, offset, size, stride, requires_grad, backward_hooks = args[:6]
    if type(storage) is not TensorStorage:
        raise RefusedMessage(
            f"a tensor's storage must come from torch.storage._load_from_bytes, got {describe(storage)}"
        )
    what = "torch tensor"
    size, stride = _shape(size, what), _shape(stride, what)
    if type(offset) is not int or offset < 0 or len(stride) != len(size) or type(requires_grad) is not bool:
        raise RefusedMessage(
            "a tensor's offset, size, stride and requires_grad must be an int, two tuples alike and a bool"
        )
    if type(backward_hooks) is not OrderedDict or backward_hooks:
        raise RefusedMessage("a tensor with backward hooks")
    if len(args) == 7 and args[6] is not None and not (type(args[6]) is dict and not args[6]):
        raise RefusedMessage("a tensor with Python attributes")
    numel = storage.flat.numel()
    if math.prod(size) > 0:
        extent = offset + sum((n - 1) * step for n, step in zip(size, stride, strict=True)) + 1
    else:
        extent = offset
    if extent > numel:
        raise RefusedMessage(
            f"a tensor of size {size}, stride {stride} and offset {offset} beyond its {numel} elements"
        )
    # Nor may it show more elements than the storage holds: a stride of 0 repeats one element over any
    # size, and whatever copies the tensor (torch.stack, numpy, the processors) allocates the full size.
    if math.prod(size) > numel:
        raise RefusedMessage(
            f"a tensor of size {size} (stride {stride}) shows more elements than its storage's {numel}"
        )
    machine.budget.charge(ARRAY_OVERHEAD_BYTES, "a torch tensor")
    tensor = storage.flat.as_strided(size, stride, offset)
    if requires_grad:
        if not (tensor.is_floating_point() or tensor.is_complex()):
            raise RefusedMessage("requires_grad on a tensor that is not floating point")
        tensor.requires_grad_(True)
    return tensor


NDARRAY = Constructor("numpy.ndarray")
CONSTRUCTORS = {
    ("numpy", "ndarray"): NDARRAY,
    ("numpy", "dtype"): Constructor("numpy.dtype", call=_dtype),
    **{
        key: constructor
        for package in ("numpy.core", "numpy._core")
        for key, constructor in {
            (f"{package}.multiarray", "_reconstruct"): Constructor("numpy's _reconstruct", call=_reconstruct),
            (f"{package}.multiarray", "scalar"): Constructor("numpy's scalar", call=_scalar),
            (f"{package}.numeric", "_frombuffer"): Constructor("numpy's _frombuffer", call=_frombuffer),
        }.items()
    },
    ("torch._utils", "_rebuild_tensor_v2"): Constructor("torch's _rebuild_tensor_v2", call=_rebuild_tensor),
    ("torch.storage", "_load_from_bytes"): Constructor(
        "torch.storage._load_from_bytes", call=_load_from_bytes
    ),
}
