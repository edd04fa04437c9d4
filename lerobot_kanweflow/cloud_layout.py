"""How a dataset stores its point clouds, and a converter of datasets recorded with 2-D clouds:

    kanweflow-flatten-clouds --root=DIR --output_root=NEW_DIR

`kanweflow-record` stores `observation.pointcloud` flat: a (N*D,) float32 feature, point after point
(x y z, or x y z r g b), whose `info.cloud_shape` is [N, D]. LeRobot reads a 1-D feature as a
fixed-size list, which becomes a tensor about twice as fast as the nested lists of a 2-D (`Array2D`)
feature (docs/speed.md: clouds stored flat). The policy reads the cloud as (N, D) either way: its
config takes (N, D) from `info.cloud_shape` (`KANWeFlowConfig.set_dataset_feature_metadata`) and its
preprocessor reshapes flat batches (`ObservationShapeCheckStep`). Datasets with (N, D) cloud features
train unchanged.

The converter writes the source with its (N, D) cloud rewritten flat to `--output_root`: every other
file is copied, each data file's cloud column holds the same float32 values point after point, the
cloud's statistics (per episode in `meta/episodes/`, pooled in `meta/stats.json`) are computed per
element as the recorder computes them, and `meta/info.json` declares the flat feature. It is built in
a temporary folder beside `--output_root` and renamed into place at the end: a failure leaves neither
a partial output nor a changed source.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
from pathlib import Path

import numpy as np

from .constants import OBS_POINTCLOUD

CLOUD_SHAPE_INFO = "cloud_shape"


def flat_cloud_feature(shape: tuple[int, int]) -> dict:
    """The dataset feature of (N, D) float32 clouds stored flat: shape (N*D,), `info.cloud_shape` [N, D]."""
    num_points, point_dim = (int(v) for v in shape)
    return {
        "dtype": "float32",
        "shape": (num_points * point_dim,),
        "names": None,
        "info": {CLOUD_SHAPE_INFO: [num_points, point_dim]},
    }


def is_flat_cloud(feature: dict) -> bool:
    return CLOUD_SHAPE_INFO in (feature.get("info") or {})


def recorded_cloud_shape(feature: dict, key: str = OBS_POINTCLOUD) -> tuple[int, int]:
    """(N, D) of a dataset's cloud feature: a flat one's `info.cloud_shape`, or a 2-D one's shape.

    Raises ValueError naming `key` when the feature is neither, or its `info.cloud_shape` does not
    describe its shape.
    """
    shape = tuple(int(v) for v in feature["shape"])
    if not is_flat_cloud(feature):
        if len(shape) != 2:
            raise ValueError(
                f"`{key}` has shape {shape} and no info.{CLOUD_SHAPE_INFO}; expected a cloud feature of shape "
                f"(N, D), or a flat one of shape (N*D,) with info.{CLOUD_SHAPE_INFO} [N, D]."
            )
        return shape
    layout = tuple(int(v) for v in feature["info"][CLOUD_SHAPE_INFO])
    if len(layout) != 2 or len(shape) != 1 or layout[0] * layout[1] != shape[0]:
        raise ValueError(
            f"`{key}` has shape {shape} but info.{CLOUD_SHAPE_INFO}={list(layout)}; a flat cloud of N points of D "
            "values has shape (N*D,) and info.cloud_shape [N, D]."
        )
    return layout


def _flat_column(column, num_values: int):
    """An (N, D) cloud column of a data file (nested lists) as a fixed-size list column of N*D float32."""
    import pyarrow as pa

    values = column.combine_chunks()
    if isinstance(values, pa.ExtensionArray):
        values = values.storage
    while pa.types.is_list(values.type) or pa.types.is_fixed_size_list(values.type):
        values = values.flatten()
    return pa.FixedSizeListArray.from_arrays(values.cast(pa.float32()), num_values)


def flatten_cloud_dataset(root: str | Path, output_root: str | Path, key: str = OBS_POINTCLOUD) -> Path:
    """Write the dataset at `root` with its (N, D) cloud `key` stored flat to `output_root` (module
    docstring); returns `output_root`. The source is only read."""
    import pyarrow.parquet as pq

    from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats
    from lerobot.datasets.feature_utils import get_hf_features_from_features
    from lerobot.datasets.io_utils import (
        load_info,
        load_stats,
        write_info,
        write_stats,
        write_table_one_row_group_per_episode,
    )

    root, output_root = Path(root), Path(output_root)
    if output_root.exists():
        raise FileExistsError(
            f"--output_root {output_root} exists; choose a new folder (nothing was written)."
        )
    if output_root.resolve().is_relative_to(root.resolve()):
        raise ValueError(
            f"--output_root {output_root} lies inside --root {root}; choose a folder outside it."
        )
    info = load_info(root)
    feature = info.features.get(key)
    if feature is None:
        raise ValueError(f"--root {root}: the dataset has no `{key}`; its features: {sorted(info.features)}")
    if is_flat_cloud(feature):
        raise ValueError(
            f"--root {root}: `{key}` is stored flat already (info.{CLOUD_SHAPE_INFO}); nothing to convert."
        )
    shape = recorded_cloud_shape(feature, key)
    flat = flat_cloud_feature(shape)
    info.features[key] = flat
    schema = get_hf_features_from_features(info.features).arrow_schema

    output_root.parent.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix=f".{output_root.name}.", dir=output_root.parent))
    try:
        shutil.copytree(root, scratch, dirs_exist_ok=True)
        episode_stats = {}
        for path in sorted((scratch / "data").rglob("*.parquet")):
            table = pq.read_table(path)
            index = table.schema.get_field_index(key)
            table = table.set_column(
                index, schema.field(key), _flat_column(table.column(key), int(np.prod(shape)))
            )
            table = table.replace_schema_metadata(schema.metadata)
            write_table_one_row_group_per_episode(table, path)
            clouds = table.column(key).combine_chunks().flatten().to_numpy().reshape(len(table), -1)
            episodes = table.column("episode_index").to_numpy()
            for episode in np.unique(episodes):
                episode_stats[int(episode)] = compute_episode_stats(
                    {key: clouds[episodes == episode]}, {key: flat}
                )[key]
        _write_episode_stats(scratch, key, episode_stats)
        # Pooled one episode at a time, in episode order, as LeRobot pools them when recording.
        pooled = None
        for episode in sorted(episode_stats):
            stats = {key: episode_stats[episode]}
            pooled = stats if pooled is None else aggregate_stats([pooled, stats])
        write_stats({**(load_stats(scratch) or {}), **pooled}, scratch)
        write_info(info, scratch)
        scratch.rename(output_root)
    except BaseException:
        shutil.rmtree(scratch, ignore_errors=True)
        raise
    logging.info(
        "Wrote %s: `%s` %s stored flat (%d values per frame).", output_root, key, shape, int(np.prod(shape))
    )
    return output_root


def _write_episode_stats(root: Path, key: str, episode_stats: dict[int, dict[str, np.ndarray]]) -> None:
    """Replace the `stats/<key>/*` columns of the episodes metadata files by `episode_stats` (per episode index)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    for path in sorted((root / "meta" / "episodes").rglob("*.parquet")):
        table = pq.read_table(path)
        episodes = table.column("episode_index").to_pylist()
        for name in sorted({name for stats in episode_stats.values() for name in stats}):
            column = f"stats/{key}/{name}"
            if column not in table.column_names:
                continue
            values = [np.asarray(episode_stats[episode][name]).reshape(-1).tolist() for episode in episodes]
            index = table.schema.get_field_index(column)
            field = table.schema.field(index)
            table = table.set_column(index, field, pa.array(values, type=field.type))
        pq.write_table(table, path)
