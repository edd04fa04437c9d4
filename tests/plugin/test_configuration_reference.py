"""docs/configuration.md lists every field of `KANWeFlowConfig` (groups as `group.field`) and every old
name with its new one, read from the dataclasses and the migration table rather than from a copy."""

import dataclasses
import re
from pathlib import Path

from lerobot.configs import PreTrainedConfig

from lerobot_kanweflow import KANWeFlowConfig
from lerobot_kanweflow.config_compat import OLD_INFERENCE_NAMES, OLD_NAMES

REFERENCE = Path(__file__).resolve().parents[2] / "docs" / "configuration.md"
# LeRobot's fields, shared by every policy, which the page names as a group; `n_obs_steps` is the plugin's.
LEROBOT_FIELDS = {f.name for f in dataclasses.fields(PreTrainedConfig)} - {"n_obs_steps"}


def config_fields() -> list[str]:
    """`name` for a field of the config, `group.name` for a field of one of its groups."""
    names = []
    default = KANWeFlowConfig()
    for field in dataclasses.fields(KANWeFlowConfig):
        if field.name in OLD_NAMES or field.name in LEROBOT_FIELDS:
            continue
        value = getattr(default, field.name)
        if dataclasses.is_dataclass(value):
            names += [
                f"{field.name}.{inner.name}"
                for inner in dataclasses.fields(value)
                if inner.name not in OLD_INFERENCE_NAMES
            ]
        else:
            names.append(field.name)
    return names


def table_rows(text: str) -> dict[str, str]:
    """The first two cells of every table row whose first cell is a `name`."""
    rows = re.findall(r"^\| `([^`]+)`[^|]*\| ([^|]*)\|", text, flags=re.MULTILINE)
    return {name: second.strip() for name, second in rows}


def test_every_config_field_has_a_row():
    rows = table_rows(REFERENCE.read_text())
    missing = [name for name in config_fields() if name not in rows]
    assert not missing, f"docs/configuration.md has no row for {missing}"
    assert len(config_fields()) > 60  # the groups were walked


def test_every_old_name_has_its_new_one():
    rows = table_rows(REFERENCE.read_text())
    old = {name: ".".join(path) for name, (path, _) in OLD_NAMES.items()}
    old |= {f"inference.{name}": ".".join(path) for name, (path, _) in OLD_INFERENCE_NAMES.items()}
    assert {name: rows.get(name) for name in old} == {name: f"`{new}`" for name, new in old.items()}
