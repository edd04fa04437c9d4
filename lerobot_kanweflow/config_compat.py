"""Old field names of the policy config: the one place they are migrated, with a warning.

Configs saved by earlier versions (a checkpoint's `config.json` and `train_config.json`) have field
names the config no longer uses: the flat names of before the config groups (`"calibration"`,
`"inference_backend"`, ...) and renamed fields (`"ema"`, `"target_ema_decay"`, `"torch_compile"`
inside `"inference"`, ...). `OLD_NAMES` lists each with its place today.

LeRobot parses a saved config with draccus, which refuses unknown keys and offers no hook for a
policy config's decoding (a choice type). So every old name stays a field, hidden from `--help`, that
defaults to None ("not given"): draccus passes its value to the constructor like any other, and the
config's `__post_init__` calls `migrate_old_names` first, which moves each given value to its new
place, warns once, and empties the old field. The config's validation runs after it, on the values in
their new places, so an old value is checked exactly as a new one. The old fields are never saved
(`register_encoder`).
"""

from __future__ import annotations

import argparse
import dataclasses
import warnings
from typing import Any

from draccus.parsers import encoding

# Old name -> (its place today: field names from the config's top level, the type of its value).
OLD_NAMES: dict[str, tuple[tuple[str, ...], Any]] = {
    "calibration": (("channel_calibration",), str),
    "cam_reduction": (("channel_affinity_reduction",), int),
    "target_pass_thread": (("no_grad_thread",), bool),
    "target_ema_decay": (("consistency_target_decay",), float),
    "ema": (("acting_ema",), dict[str, Any]),
    "num_inference_steps": (("inference", "num_inference_steps"), int),
    "clip_actions": (("inference", "clip_actions"), bool),
    "inference_backend": (("inference", "backend"), str),
    "onnx_path": (("inference", "onnx_path"), str),
    "onnx_threads": (("inference", "onnx_threads"), int),
    "rtc_start_time": (("inference", "rtc_start_time"), float),
    "depth_calibration_path": (("depth", "calibration_path"), str),
    "depth_calibration": (("depth", "calibration"), dict[str, Any]),
    "depth_num_points": (("depth", "num_points"), int),
    "depth_sampling": (("depth", "sampling"), str),
    "depth_voxel_size_m": (("depth", "voxel_size_m"), float),
    "depth_use_rgb": (("depth", "use_rgb"), bool),
    "depth_rgb_as_image": (("depth", "rgb_as_image"), bool),
    "depth_min_valid_m": (("depth", "min_valid_m"), float),
    "depth_max_empty_frames": (("depth", "max_empty_frames"), int),
}
# Old names inside the `inference` group -> their place today (from the config's top level).
OLD_INFERENCE_NAMES: dict[str, tuple[tuple[str, ...], Any]] = {
    "torch_compile": (("compile_model",), bool),
    "torch_compile_mode": (("compile_mode",), str),
}


def _hidden_field() -> dataclasses.Field:
    """Not given (None) by default, kept out of `--help`, `repr` and comparisons."""
    hidden = {"custom_args": {"help": argparse.SUPPRESS}}
    return dataclasses.field(default=None, repr=False, compare=False, metadata=hidden)


def _old_name_fields(class_name: str, names: dict[str, tuple[tuple[str, ...], Any]]) -> type:
    """A dataclass mixin with one hidden field per old name: the new field's type or None."""
    return dataclasses.make_dataclass(
        class_name,
        [(name, value_type | None, _hidden_field()) for name, (_, value_type) in names.items()],
        namespace={"__doc__": "Hidden fields for the old names of saved configs (config_compat.py)."},
    )


OldNames = _old_name_fields("OldNames", OLD_NAMES)
OldInferenceNames = _old_name_fields("OldInferenceNames", OLD_INFERENCE_NAMES)


def migrate_old_names(config) -> None:
    """Move the values `config` (a `KANWeFlowConfig`) got under old names to their new places.

    Call it first in `__post_init__`, before any check: the checks then see every value in its new
    place. Where the new field holds a value other than its default too (a command-line flag over an
    old checkpoint's config), that value is kept. Warns once (FutureWarning), naming the old names
    given and their new ones.
    """
    given = [
        (config, name, path) for name, (path, _) in OLD_NAMES.items() if getattr(config, name) is not None
    ]
    given += [
        (config.inference, name, path)
        for name, (path, _) in OLD_INFERENCE_NAMES.items()
        if getattr(config.inference, name) is not None
    ]
    if not given:
        return
    renamed = []
    for owner, name, path in given:
        value = getattr(owner, name)
        setattr(owner, name, None)
        *groups, field_name = path
        target = config
        for group in groups:
            target = getattr(target, group)
        old, new = (f"inference.{name}" if owner is not config else name), ".".join(path)
        if field_name == "acting_ema":
            value = type(target.acting_ema)(**value)
        current = getattr(target, field_name)
        if current == _default_of(type(target), field_name):
            setattr(target, field_name, value)
            renamed.append(f"{old} -> {new}")
        else:
            renamed.append(f"{old} -> {new} (not used: {new} is set to {current!r})")
    for group in ("inference", "depth"):
        getattr(config, group).__post_init__()
    warnings.warn(
        "This config uses old field names, read under their new ones (saving it again writes the new "
        "ones): " + ", ".join(renamed),
        FutureWarning,
        stacklevel=3,
    )


def _default_of(cls: type, field_name: str) -> Any:
    (field,) = [f for f in dataclasses.fields(cls) if f.name == field_name]
    if field.default is not dataclasses.MISSING:
        return field.default
    return field.default_factory()


def register_encoder(config_class: type, inference_class: type) -> None:
    """Save the policy config (with its `type` key, as draccus encodes a choice) and its `inference`
    group without their old-name fields."""
    encoding.encode.register(
        config_class,
        lambda config, declared_type=None: {
            key: value
            for key, value in encoding.encode_choice(config, declared_type or type(config)).items()
            if key not in OLD_NAMES
        },
    )
    encoding.encode.register(
        inference_class,
        lambda group, declared_type=None: {
            key: value
            for key, value in encoding.encode_dataclass(group).items()
            if key not in OLD_INFERENCE_NAMES
        },
    )
