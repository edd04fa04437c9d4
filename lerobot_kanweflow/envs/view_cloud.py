"""Point clouds as PNG images (a 3-D scatter, with the camera image beside it): `save_cloud_png`.

Used by `kanweflow-view-cloud` and `kanweflow-preview-depth` (`scripts/`) to choose crop boxes and
check calibrations.
"""

from pathlib import Path

import numpy as np


def save_cloud_png(cloud: np.ndarray, image: np.ndarray | None, path: str | Path, title: str = "") -> Path:
    """Write `cloud` ((N, 3) or (N, 6), rgb in [0, 1]) and an optional (H, W, 3) image to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cloud = np.asarray(cloud, dtype=np.float64)
    if cloud.ndim != 2 or cloud.shape[1] not in (3, 6):
        raise ValueError(f"cloud must have shape (N, 3) or (N, 6), got {cloud.shape}")
    cloud = cloud[np.any(cloud != 0, axis=1)]
    columns = 2 if image is not None else 1
    fig = plt.figure(figsize=(6 * columns, 5.5))
    if image is not None:
        ax_img = fig.add_subplot(1, columns, 1)
        ax_img.imshow(image)
        ax_img.set_axis_off()
        ax_img.set_title("camera")
    ax = fig.add_subplot(1, columns, columns, projection="3d")
    colours = np.clip(cloud[:, 3:6], 0, 1) if cloud.shape[1] == 6 else cloud[:, 2]
    ax.scatter(
        cloud[:, 0], cloud[:, 1], cloud[:, 2], c=colours, cmap=None if cloud.shape[1] == 6 else "viridis", s=2
    )
    if len(cloud):
        ax.set_box_aspect(np.ptp(cloud[:, :3], axis=0) + 1e-3)  # metric proportions
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title(f"{title}\n{len(cloud)} points")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
