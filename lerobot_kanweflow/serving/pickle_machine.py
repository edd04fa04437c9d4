"""A pickle interpreter that builds only what its allow-list of constructors builds, within `DecodeLimits`.

`pickle.Unpickler`, even with `find_class` restricted, calls whatever an allowed global resolves to
with whatever arguments the stream holds, applies BUILD (`__setstate__`, or `setattr` for each
entry) to any object, a class or a function included, hashes any object used as a dict key, and
allocates what a constructor's arguments ask for; `pickletools.genops` builds each opcode's string
or bytes argument before anything can charge it. `PickleMachine` reads the opcodes itself (with
`pickletools`' table) and performs each one:

- a global resolves to a `Constructor`, whose checks build the object or refuse: no other callable
  is reached;
- BUILD applies only to a `Pending` object a constructor returned for it (an array awaiting its
  data, a message dataclass awaiting its fields), once;
- dict keys and set elements are str, 64-bit int, float, bool or None, and a dict or set holds at
  most `max_entries_per_container`: no key takes long to hash, and colliding keys cost little;
- objects are charged to a `Budget` before they are made: a string, bytes or long argument at its
  largest size (a str takes up to 4 bytes per byte of UTF-8) before it is read, then at its own;
- decoding stops at `max_cpu_s` of the thread's CPU time, however long the opcode stream, and gives
  up the interpreter every `CPU_CHECK_OPCODES` opcodes: a thread waiting for the GIL (another
  client's RPC, back from a torch op or a socket) gets it at once rather than after Python's switch
  interval, once per busy decoder, at each of the many times its RPC takes it back;
- the result is walked once: no cycles, containers nested at most `max_depth` deep, nothing of the
  decoder's own left in it, and nothing reached twice but an immutable atom (str, bytes, number,
  None, enum member ...: `shareable_types`) or a flat tuple of atoms (a shape). A container shared
  through the memo costs one reference to build and is one object to walk, but numpy, torch and
  LeRobot's frame builder copy it at every path that reaches it: ten references to the level below,
  13 levels deep, are 10**13 copies in a message under a kilobyte.

It reads protocols 2 to 5 (what `pickle.dumps` writes), with buffers in-band; the text opcodes of
protocols 0 and 1, extension codes and out-of-band buffers are refused.
"""

import pickle  # nosec: only for its error type; nothing is unpickled with it
import pickletools
import sys
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Mapping

from lerobot_kanweflow.serving.limits import DecodeLimits

# Charged per opcode: the slot it may take on the stack or in a container.
SLOT_BYTES = 8
# Charged per dict or set insertion, memo entry and MARK: a hash table entry (or an empty list) and its growth.
ENTRY_BYTES = 64
INT64 = 1 << 63
# How often (in opcodes) the decoder looks at its CPU time and lets other threads run: often enough that
# another client's RPC gets the GIL back within a fraction of a millisecond, rarely enough to cost nothing.
CPU_CHECK_OPCODES = 128
# Opcode name -> (bytes of its length prefix, whether the length is signed, the type it builds,
# the most bytes that object takes per byte of the argument, and per object).
SIZED_ARGUMENTS = {
    "SHORT_BINUNICODE": (1, False, str, 4, 80),
    "BINUNICODE": (4, False, str, 4, 80),
    "BINUNICODE8": (8, False, str, 4, 80),
    "SHORT_BINBYTES": (1, False, bytes, 1, 40),
    "BINBYTES": (4, False, bytes, 1, 40),
    "BINBYTES8": (8, False, bytes, 1, 40),
    "BYTEARRAY8": (8, False, bytearray, 1, 64),
    "LONG1": (1, False, int, 1, 40),
    "LONG4": (4, True, int, 1, 40),
    "SHORT_BINSTRING": (1, False, bytes, 1, 40),
    "BINSTRING": (4, True, bytes, 1, 40),
}
ATOM_TYPES = frozenset({str, bytes, int, float, bool, complex, type(None)})


class RefusedMessage(pickle.UnpicklingError):
    """A message the decoder does not build; the text says what in it was refused."""


def describe(value) -> str:
    """A short description of a value from a message for an error (the value itself may be huge)."""
    if isinstance(value, (str, bytes, bytearray)):
        return repr(value[:40]) + ("..." if len(value) > 40 else "")
    if type(value) is int and not -INT64 <= value < INT64:
        return f"an int of {value.bit_length()} bits"
    if type(value) in (int, float, bool, type(None)):
        return repr(value)
    if isinstance(value, Constructor):
        return f"the global {value.name}"
    return f"a {type(value).__module__}.{type(value).__qualname__}"


def _shortened(name: str) -> str:
    return name if len(name) <= 80 else name[:80] + "..."


class Budget:
    """Bytes the objects of one message may take, dict/set insertions it may make and the thread CPU time
    (`time.thread_time()`) by which decoding must end (shared by nested loads)."""

    def __init__(
        self, max_bytes: int, max_entries: int, cpu_deadline: float = float("inf"), max_cpu_s: float = 0.0
    ):
        self.max_bytes = max_bytes
        self.max_entries = max_entries
        self.cpu_deadline = cpu_deadline
        self.max_cpu_s = max_cpu_s
        self.bytes = 0
        self.entries = 0

    def charge(self, nbytes: int, what: str) -> None:
        self.bytes += nbytes
        if self.bytes > self.max_bytes:
            raise RefusedMessage(
                f"{what} would make the message's objects take more than {self.max_bytes} bytes "
                "(--decode.allocation_ratio, --decode.min_allocation_bytes, --decode.max_allocation_bytes)"
            )

    def check_time(self) -> None:
        """Refuse the message past its CPU deadline; else let any thread waiting for the GIL take it."""
        if time.thread_time() > self.cpu_deadline:
            raise RefusedMessage(
                f"decoding the message took more than {self.max_cpu_s} s of CPU time (--decode.max_cpu_s)"
            )
        time.sleep(0)

    def count_entry(self) -> None:
        self.entries += 1
        if self.entries > self.max_entries:
            raise RefusedMessage(
                f"more than {self.max_entries} dict or set entries in one message (--decode.max_entries)"
            )


class Intermediate:
    """An object only the decoder handles (a global's constructor, an unfinished object); never in a result."""


class Constructor(Intermediate):
    """What an allow-listed global resolves to.

    `call(machine, args)` performs REDUCE (`global(*args)`) and `new(machine, args, kwargs)` performs
    NEWOBJ (`global.__new__(global, *args, **kwargs)`); either refuses where not given.
    """

    def __init__(self, name: str, call: Callable | None = None, new: Callable | None = None):
        self.name = name
        self._call = call
        self._new = new

    def call(self, machine: "PickleMachine", args: tuple):
        if self._call is None:
            raise RefusedMessage(f"{self.name} is not called in LeRobot's messages")
        return self._call(machine, args)

    def new(self, machine: "PickleMachine", args: tuple, kwargs: dict):
        if self._new is None:
            raise RefusedMessage(f"{self.name} is not instantiated in LeRobot's messages")
        return self._new(machine, args, kwargs)


class Pending(Intermediate):
    """An object awaiting its state: BUILD calls `finish(machine, state)`, which checks it and builds the object."""

    def __init__(self):
        self.memo_keys: list[int] = []
        self.finished = False

    def finish(self, machine: "PickleMachine", state):
        raise NotImplementedError


def check_key(key) -> None:
    """Refuse a dict key or set element that is not a str, 64-bit int, float, bool or None (cheap to hash and compare)."""
    kind = type(key)
    if kind is str or kind is float or kind is bool or key is None or (kind is int and -INT64 <= key < INT64):
        return
    raise RefusedMessage(
        f"a dict key or set element must be a str, 64-bit int, float, bool or None, got {describe(key)}"
    )


def expect_args(args: tuple, count: int, name: str) -> tuple:
    if len(args) != count:
        raise RefusedMessage(f"{name} takes {count} arguments in LeRobot's messages, got {len(args)}")
    return args


class PickleMachine:
    """Decodes one pickle at a time from a file with the allow-list `constructors`, charging `budget`.

    `fielded_types`: the types whose instances' `__dict__` values the result walk descends into (the
    message dataclasses). `shareable_types`: immutable atoms besides `ATOM_TYPES` that the result may
    reach more than once. `persistent_load(machine, pid)`: the object for a persistent id (BINPERSID);
    without it persistent ids are refused.
    """

    def __init__(
        self,
        constructors: Mapping[tuple[str, str], Constructor],
        limits: DecodeLimits,
        budget: Budget,
        fielded_types: Iterable[type] = (),
        persistent_load: Callable | None = None,
        shareable_types: Iterable[type] = (),
    ):
        self.constructors = constructors
        self.limits = limits
        self.budget = budget
        self.fielded_types = frozenset(fielded_types)
        self.persistent_load = persistent_load
        self.shareable_types = ATOM_TYPES | frozenset(shareable_types)

    def nested(
        self, constructors: Mapping[tuple[str, str], Constructor], persistent_load: Callable | None = None
    ):
        """A machine for a pickle embedded in this message's data, within this message's budget."""
        return PickleMachine(
            constructors, self.limits, self.budget, (), persistent_load, self.shareable_types
        )

    def load(self, file):
        """The object of the next pickle in `file` (read up to and including its STOP opcode)."""
        self.stack: list = []
        self.marks: list[list] = []
        self.memo: dict[int, object] = {}
        opcodes = self._opcodes(file)
        first = next(opcodes, None)
        if first is None or first[0].name != "PROTO":
            raise RefusedMessage("not a pickle of protocol 2 or higher (LeRobot's messages start with PROTO)")
        self._op_PROTO(first[1])
        handlers = OPCODE_HANDLERS
        budget = self.budget
        for count, (opcode, arg) in enumerate(opcodes, 1):
            budget.bytes += SLOT_BYTES  # inline: this runs once per opcode
            if budget.bytes > budget.max_bytes:
                budget.charge(0, "the pickle's stack")
            if not count % CPU_CHECK_OPCODES:
                budget.check_time()
            if opcode.name == "STOP":
                result = self.stack.pop()
                self._check_structure(result)
                return result
            handler = handlers.get(opcode.name)
            if handler is None:
                raise RefusedMessage(f"the pickle opcode {opcode.name} is not used by LeRobot's messages")
            handler(self, arg)
        raise RefusedMessage("the pickle ends before its STOP opcode")

    def _opcodes(self, file):
        """(opcode, argument) pairs read from `file`; a sized argument charged at its largest before it is read."""
        read = file.read
        code2op = pickletools.code2op
        while True:
            code = read(1)
            if not code:
                return
            opcode = code2op.get(code.decode("latin-1"))
            if opcode is None:
                raise RefusedMessage(f"not a valid message: {code!r} is not a pickle opcode")
            sized = SIZED_ARGUMENTS.get(opcode.name)
            if sized is not None:
                yield opcode, self._read_sized(file, opcode.name, *sized)
            elif opcode.arg is None:
                yield opcode, None
            else:
                yield opcode, opcode.arg.reader(file)

    def _read_sized(
        self, file, name: str, prefix: int, signed: bool, kind: type, per_byte: int, per_object: int
    ):
        length = int.from_bytes(file.read(prefix), "little", signed=signed)
        if length < 0:
            raise RefusedMessage(f"{name} with a negative length")
        bound = per_object + per_byte * length
        self.budget.charge(bound, f"a {kind.__name__} of {length} bytes")
        data = file.read(length)
        if len(data) != length:
            raise RefusedMessage(f"the pickle ends inside a {name} of {length} bytes")
        if kind is str:
            value = str(data, "utf-8", "surrogatepass")
        elif kind is int:
            value = pickle.decode_long(data)
        else:
            value = kind(data) if kind is bytearray else data
        self.budget.bytes += sys.getsizeof(value) - bound  # the object's own size from here on
        return value

    # Stack and memo.

    def _pop_mark(self) -> list:
        items = self.stack
        self.stack = self.marks.pop()
        return items

    def _op_PROTO(self, protocol):
        if not 2 <= protocol <= 5:
            raise RefusedMessage(f"pickle protocol {protocol}: LeRobot's messages use protocols 2 to 5")

    def _op_FRAME(self, _):
        pass  # frames only group opcodes for reading

    def _op_MARK(self, _):
        self.budget.charge(ENTRY_BYTES, "a MARK's list")
        self.marks.append(self.stack)
        self.stack = []

    def _op_POP(self, _):
        if self.stack:
            self.stack.pop()
        else:
            self._pop_mark()

    def _op_POP_MARK(self, _):
        self._pop_mark()

    def _op_DUP(self, _):
        self.stack.append(self.stack[-1])

    def _memoize(self, key: int, value) -> None:
        if key not in self.memo:
            self.budget.charge(ENTRY_BYTES, "a memo entry")
        self.memo[key] = value
        if isinstance(value, Pending):
            value.memo_keys.append(key)

    def _op_BINPUT(self, key):
        self._memoize(key, self.stack[-1])

    _op_LONG_BINPUT = _op_BINPUT

    def _op_MEMOIZE(self, _):
        self._memoize(len(self.memo), self.stack[-1])

    def _op_BINGET(self, key):
        if key not in self.memo:
            raise RefusedMessage(f"the pickle refers to memo entry {key}, which it never stored")
        self.stack.append(self.memo[key])

    _op_LONG_BINGET = _op_BINGET

    # Atoms: their data comes from the message itself.

    def _op_NONE(self, _):
        self.stack.append(None)

    def _op_NEWTRUE(self, _):
        self.stack.append(True)

    def _op_NEWFALSE(self, _):
        self.stack.append(False)

    def _push_sized(self, value) -> None:
        self.budget.charge(sys.getsizeof(value), f"a {type(value).__name__} of the message")
        self.stack.append(value)

    def _push_charged(self, value) -> None:
        self.stack.append(value)  # charged as it was read (`_read_sized`)

    _op_BININT = _op_BININT1 = _op_BININT2 = _op_BINFLOAT = _push_sized
    _op_LONG1 = _op_LONG4 = _push_charged
    _op_SHORT_BINUNICODE = _op_BINUNICODE = _op_BINUNICODE8 = _push_charged
    _op_SHORT_BINBYTES = _op_BINBYTES = _op_BINBYTES8 = _op_BYTEARRAY8 = _push_charged

    # Containers.

    def _make_tuple(self, items) -> None:
        value = tuple(items)
        self.budget.charge(sys.getsizeof(value), "a tuple")
        self.stack.append(value)

    def _op_EMPTY_TUPLE(self, _):
        self.stack.append(())

    def _op_TUPLE1(self, _):
        self._make_tuple([self.stack.pop()])

    def _op_TUPLE2(self, _):
        second = self.stack.pop()
        self._make_tuple([self.stack.pop(), second])

    def _op_TUPLE3(self, _):
        third = self.stack.pop()
        second = self.stack.pop()
        self._make_tuple([self.stack.pop(), second, third])

    def _op_TUPLE(self, _):
        self._make_tuple(self._pop_mark())

    def _op_EMPTY_LIST(self, _):
        self._push_sized([])

    def _target_list(self) -> list:
        target = self.stack[-1]
        if type(target) is not list:
            raise RefusedMessage(f"APPEND to {describe(target)}: only lists take appended items")
        return target

    def _op_APPEND(self, _):
        value = self.stack.pop()
        self._target_list().append(value)

    def _op_APPENDS(self, _):
        items = self._pop_mark()
        self.budget.charge(SLOT_BYTES * len(items), "a list's items")
        self._target_list().extend(items)

    def _op_EMPTY_DICT(self, _):
        self._push_sized({})

    def _set_item(self, target, key, value) -> None:
        if type(target) is not dict and type(target) is not OrderedDict:
            raise RefusedMessage(f"SETITEM on {describe(target)}: only dicts take items")
        check_key(key)
        self.budget.count_entry()
        if key not in target and len(target) >= self.limits.max_entries_per_container:
            raise RefusedMessage(
                f"a dict of more than {self.limits.max_entries_per_container} entries (--decode.max_entries_per_container)"
            )
        self.budget.charge(ENTRY_BYTES, "a dict entry")
        target[key] = value

    def _op_SETITEM(self, _):
        value = self.stack.pop()
        key = self.stack.pop()
        self._set_item(self.stack[-1], key, value)

    def _op_SETITEMS(self, _):
        items = self._pop_mark()
        if len(items) % 2:
            raise RefusedMessage("SETITEMS with a key and no value")
        target = self.stack[-1]
        for i in range(0, len(items), 2):
            self._set_item(target, items[i], items[i + 1])

    def set_elements(self, items, what: str) -> list:
        """`items` checked and charged as the elements of one set (also for the constructors of `set`)."""
        if len(items) > self.limits.max_entries_per_container:
            raise RefusedMessage(
                f"a {what} of more than {self.limits.max_entries_per_container} elements (--decode.max_entries_per_container)"
            )
        for item in items:
            check_key(item)
            self.budget.count_entry()
        self.budget.charge(ENTRY_BYTES * len(items), f"a {what}")
        return items

    def _op_EMPTY_SET(self, _):
        self._push_sized(set())

    def _op_ADDITEMS(self, _):
        items = self._pop_mark()
        target = self.stack[-1]
        if type(target) is not set:
            raise RefusedMessage(f"ADDITEMS to {describe(target)}: only sets take added items")
        self.set_elements(items, "set")
        if len(target) + len(items) > self.limits.max_entries_per_container:
            raise RefusedMessage(
                f"a set of more than {self.limits.max_entries_per_container} elements (--decode.max_entries_per_container)"
            )
        target.update(items)

    def _op_FROZENSET(self, _):
        items = self.set_elements(self._pop_mark(), "frozenset")
        self.stack.append(frozenset(items))

    # Globals and what they build.

    def _resolve(self, module, name) -> Constructor:
        constructor = self.constructors.get((module, name))
        if constructor is None:
            raise RefusedMessage(
                f"refused to unpickle the global {_shortened(module)}.{_shortened(name)}: LeRobot's "
                "async-inference messages carry only their dataclasses, numpy arrays, torch tensors and plain containers"
            )
        return constructor

    def _op_GLOBAL(self, arg):
        module, _, name = arg.partition(" ")
        self.stack.append(self._resolve(module, name))

    def _op_STACK_GLOBAL(self, _):
        name = self.stack.pop()
        module = self.stack.pop()
        if type(module) is not str or type(name) is not str:
            raise RefusedMessage("STACK_GLOBAL needs a module name and a global name (str)")
        self.stack.append(self._resolve(module, name))

    def _constructor_and_args(self, args) -> tuple[Constructor, tuple]:
        constructor = self.stack.pop()
        if not isinstance(constructor, Constructor):
            raise RefusedMessage(f"calling {describe(constructor)}: only allow-listed globals are called")
        if type(args) is not tuple:
            raise RefusedMessage(
                f"{constructor.name} called with {describe(args)} instead of an argument tuple"
            )
        return constructor, args

    def _op_REDUCE(self, _):
        constructor, args = self._constructor_and_args(self.stack.pop())
        self.stack.append(constructor.call(self, args))

    def _op_NEWOBJ(self, _):
        constructor, args = self._constructor_and_args(self.stack.pop())
        self.stack.append(constructor.new(self, args, {}))

    def _op_NEWOBJ_EX(self, _):
        kwargs = self.stack.pop()
        constructor, args = self._constructor_and_args(self.stack.pop())
        if type(kwargs) is not dict:
            raise RefusedMessage(
                f"{constructor.name} instantiated with {describe(kwargs)} instead of keyword arguments"
            )
        self.stack.append(constructor.new(self, args, kwargs))

    def _op_BUILD(self, _):
        state = self.stack.pop()
        target = self.stack[-1]
        if not isinstance(target, Pending) or target.finished:
            raise RefusedMessage(
                f"BUILD (setting an object's state) on {describe(target)}: only a message dataclass, a numpy array "
                "or dtype being unpickled takes a state"
            )
        built = target.finish(self, state)
        target.finished = True
        self.stack[-1] = built
        for key in target.memo_keys:
            if self.memo.get(key) is target:
                self.memo[key] = built

    def _op_BINPERSID(self, _):
        if self.persistent_load is None:
            raise RefusedMessage("persistent ids are not used by LeRobot's messages")
        self.stack.append(self.persistent_load(self, self.stack.pop()))

    # The result.

    def _children(self, value):
        """The values `value` holds that the walk descends into, or None for a value that holds none."""
        kind = type(value)
        if kind is list or kind is tuple:
            return value
        if kind is dict or kind is OrderedDict:
            return value.values()
        if kind in self.fielded_types:
            return value.__dict__.values()
        return None

    def _check_structure(self, root) -> None:
        """Refuse a result with a cycle, nesting deeper than `max_depth`, a decoder intermediate in it, or
        anything but an atom reached twice."""
        if isinstance(root, Intermediate):
            raise RefusedMessage(f"the message is {describe(root)}, an unfinished object")
        heights: dict[int, int] = {}  # id -> containers nested in it, itself included
        open_ids: set[int] = set()  # containers on the walk's current path
        reached: set[int] = {id(root)}
        todo = [(root, False)] if self._children(root) is not None else []
        shareable = self.shareable_types
        flat_tuples: set[int] = set()  # tuples of atoms seen: shareable, their items checked once
        budget = self.budget
        walked = 0
        while todo:
            value, expanded = todo.pop()
            key = id(value)
            if expanded:
                open_ids.discard(key)
                height = 1 + max((heights.get(id(child), 0) for child in self._children(value)), default=0)
                if height > self.limits.max_depth:
                    raise RefusedMessage(
                        f"containers nested more than {self.limits.max_depth} deep (--decode.max_depth)"
                    )
                heights[key] = height
                continue
            open_ids.add(key)
            todo.append((value, True))
            for child in self._children(value):
                walked += 1
                if not walked % CPU_CHECK_OPCODES:
                    budget.check_time()
                if type(child) in shareable or id(child) in flat_tuples:
                    continue
                if type(child) is tuple and all(type(item) in shareable for item in child):
                    flat_tuples.add(id(child))
                    continue
                if isinstance(child, Intermediate):
                    raise RefusedMessage(f"the message holds {describe(child)}, an unfinished object")
                if id(child) in open_ids:
                    raise RefusedMessage("the message contains itself (a cycle)")
                if id(child) in reached:
                    raise RefusedMessage(
                        f"the message reaches {describe(child)} twice (shared through the pickle's memo): numpy "
                        "and LeRobot would copy it once per path to it"
                    )
                reached.add(id(child))
                if self._children(child) is not None:
                    todo.append((child, False))


# Opcode name -> the method performing it (e.g. "SETITEMS" -> PickleMachine._op_SETITEMS).
OPCODE_HANDLERS = {
    name[len("_op_") :]: getattr(PickleMachine, name)
    for name in dir(PickleMachine)
    if name.startswith("_op_")
}
