"""The tests' shared tiny point-cloud dataset (`synthetic_dataset.make_tiny_pointcloud_dataset`)."""

import pytest
from synthetic_dataset import make_tiny_pointcloud_dataset


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "tiny_pointcloud"
    return make_tiny_pointcloud_dataset(root)
