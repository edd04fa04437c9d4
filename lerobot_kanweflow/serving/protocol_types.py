"""LeRobot's async-inference message types as the decoder builds them, each from its fields' checked values.

`pickle` writes a dataclass instance as NEWOBJ of its class with no arguments, then BUILD with its
`__dict__`. Here NEWOBJ gives a `PendingMessage`, and BUILD makes the instance only from a dict with
exactly the dataclass's fields, each of the type the protocol gives it: a message whose timestep is a
tuple, say, never reaches the server (which puts timesteps in sets), and a path that is not a str is
refused here.
"""

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import torch

from lerobot.async_inference.helpers import RemotePolicyConfig, TimedAction, TimedObservation
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_kanweflow.serving.pickle_machine import (
    INT64,
    Constructor,
    Pending,
    PickleMachine,
    RefusedMessage,
    describe,
    expect_args,
)

# Charged per message dataclass instance: the object and its __dict__.
INSTANCE_BYTES = 512


@dataclass(frozen=True)
class FieldType:
    """What a field's value must be: a description for errors and its check."""

    description: str
    check: Callable[[object], bool]


NUMBER = FieldType("an int or a float", lambda value: type(value) is int or type(value) is float)
INT = FieldType("a 64-bit int", lambda value: type(value) is int and -INT64 <= value < INT64)
BOOL = FieldType("a bool", lambda value: type(value) is bool)
STR = FieldType("a str", lambda value: type(value) is str)
DICT = FieldType("a dict", lambda value: type(value) is dict or type(value) is OrderedDict)
TENSOR = FieldType("a torch tensor", lambda value: type(value) is torch.Tensor)
FEATURE_TYPE = FieldType("a FeatureType", lambda value: type(value) is FeatureType)
SHAPE = FieldType(
    "a tuple of ints", lambda value: type(value) is tuple and all(type(size) is int for size in value)
)

MESSAGE_FIELDS: dict[type, dict[str, FieldType]] = {
    TimedObservation: {"timestamp": NUMBER, "timestep": INT, "observation": DICT, "must_go": BOOL},
    TimedAction: {"timestamp": NUMBER, "timestep": INT, "action": TENSOR},
    RemotePolicyConfig: {
        "policy_type": STR,
        "pretrained_name_or_path": STR,
        "lerobot_features": DICT,
        "actions_per_chunk": INT,
        "device": STR,
        "rename_map": DICT,
    },
    PolicyFeature: {"type": FEATURE_TYPE, "shape": SHAPE},
}
FEATURE_TYPE_VALUES = frozenset(member.value for member in FeatureType)


class PendingMessage(Pending):
    """A message dataclass instance awaiting its fields (BUILD)."""

    def __init__(self, cls: type):
        super().__init__()
        self.cls = cls

    def finish(self, machine: PickleMachine, state):
        name = self.cls.__name__
        expected = MESSAGE_FIELDS[self.cls]
        if type(state) is not dict:
            raise RefusedMessage(f"a {name}'s state must be a dict of its fields, got {describe(state)}")
        if state.keys() != expected.keys():
            missing = sorted(expected.keys() - state.keys())
            unknown = sorted(map(describe, state.keys() - expected.keys()))[:5]
            raise RefusedMessage(f"a {name} without the fields {missing} or with others {unknown}")
        for field_name, field_type in expected.items():
            if not field_type.check(state[field_name]):
                raise RefusedMessage(
                    f"{name}.{field_name} must be {field_type.description}, got {describe(state[field_name])}"
                )
        machine.budget.charge(INSTANCE_BYTES, f"a {name}")
        message = object.__new__(self.cls)
        message.__dict__.update(state)
        return message


def _message_constructor(cls: type) -> Constructor:
    def new(machine, args, kwargs):
        if args or kwargs:
            raise RefusedMessage(
                f"{cls.__name__} is unpickled without arguments, got {len(args) + len(kwargs)}"
            )
        return PendingMessage(cls)

    return Constructor(f"{cls.__module__}.{cls.__name__}", new=new)


def _feature_type(machine, args):
    (value,) = expect_args(args, 1, "FeatureType")
    if type(value) is not str or value not in FEATURE_TYPE_VALUES:
        raise RefusedMessage(f"not a FeatureType: {describe(value)}")
    return FeatureType(value)


CONSTRUCTORS = {
    **{(cls.__module__, cls.__name__): _message_constructor(cls) for cls in MESSAGE_FIELDS},
    (FeatureType.__module__, FeatureType.__name__): Constructor("FeatureType", call=_feature_type),
}
FIELDED_TYPES = frozenset(MESSAGE_FIELDS)
SHAREABLE_TYPES = frozenset({FeatureType})
