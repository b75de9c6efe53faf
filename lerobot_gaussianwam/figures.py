"""Pictures of what the teacher produced, one row per view."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor


def pca_colors(
    features: Tensor,  # [..., C]
    valid: Tensor,  # [...] bool
) -> np.ndarray:  # [..., 3] in [0, 1]; invalid cells mid-grey
    """Project features on their first three principal components (fitted on the
    valid cells of everything passed in, so colours are comparable across views)."""
    flat, mask = features.reshape(-1, features.shape[-1]).float(), valid.reshape(-1)
    colors = torch.full((flat.shape[0], 3), 0.5)
    if mask.sum() >= 3:
        chosen = flat[mask]
        centred = chosen - chosen.mean(0)
        _, _, vh = torch.linalg.svd(centred, full_matrices=False)
        components = centred @ vh[:3].T
        if components.shape[1] < 3:
            components = torch.nn.functional.pad(components, (0, 3 - components.shape[1]))
        low, high = components.min(0).values, components.max(0).values
        colors[mask] = (components - low) / (high - low).clamp(min=1e-8)
    return colors.reshape(*features.shape[:-1], 3).numpy()


def save_teacher_figure(
    path: str | Path,
    images: np.ndarray,  # [V, H, W, 3] uint8
    teacher_depth: Tensor,  # [V, G, G]
    rendered_depth: Tensor,  # [V, G, G]
    coverage: Tensor,  # [V, G, G]
    valid: Tensor,  # [V, G, G] bool, T_valid
    features: Tensor,  # [V, G, G, C] rendered features
    view_names: list[str] | tuple[str, ...] | None = None,
    title: str | None = None,
) -> Path:
    """image | teacher depth | rendered depth | coverage | valid mask | features (PCA), per view."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    views = images.shape[0]
    names = list(view_names) if view_names is not None else [f"view {v}" for v in range(views)]
    geo = torch.isfinite(teacher_depth)
    both = torch.cat([teacher_depth[geo], rendered_depth[valid]])
    vmin, vmax = (both.min().item(), both.max().item()) if both.numel() else (0.0, 1.0)
    colors = pca_colors(features, valid)
    columns = ["image", "teacher depth", "rendered depth", "coverage", "valid mask", "features (PCA)"]
    fig, axes = plt.subplots(views, len(columns), figsize=(2.3 * len(columns), 2.4 * views), squeeze=False)
    for v in range(views):
        panels = [
            (images[v], {}),
            (np.ma.masked_invalid(teacher_depth[v].numpy()), {"cmap": "viridis", "vmin": vmin, "vmax": vmax}),
            (
                np.ma.masked_where(~valid[v].numpy(), rendered_depth[v].numpy()),
                {"cmap": "viridis", "vmin": vmin, "vmax": vmax},
            ),
            (coverage[v].numpy(), {"cmap": "magma", "vmin": 0, "vmax": 1}),
            (valid[v].numpy(), {"cmap": "gray", "vmin": 0, "vmax": 1}),
            (colors[v], {}),
        ]
        for c, (picture, style) in enumerate(panels):
            axes[v, c].imshow(picture, interpolation="nearest", **style)
    return _save_grid(fig, axes, columns, names, title, path)


def _save_grid(fig, axes, columns: list[str], rows: list[str], title: str | None, path: str | Path) -> Path:
    """Label a figure's grid of pictures (a column per panel, a row per view) and save it."""
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    for c, name in enumerate(columns):
        axes[0, c].set_title(name, fontsize=9)
    for v, name in enumerate(rows):
        axes[v, 0].set_ylabel(name, fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    return save_figure(fig, path)


def save_figure(fig, path: str | Path) -> Path:
    """Save a matplotlib figure as PNG in one atomic write, and close it."""
    import io

    import matplotlib.pyplot as plt

    from .files import atomic_write_bytes

    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    path = Path(path)
    atomic_write_bytes(path, buffer.getvalue())
    return path


def save_target_overlay(
    path: str | Path,
    images: np.ndarray,  # [V, H, W, 3] uint8, each view as the policy sees it
    semantic: Tensor,  # [V, h, w, C] the targets on each view's token cells
    depth: Tensor,  # [V, h, w]
    valid: Tensor,  # [V, h, w] bool
    alpha: Tensor | None = None,  # [V, h, w]; None for targets without coverage (the direct 2D maps)
    view_names: list[str] | tuple[str, ...] | None = None,
    title: str | None = None,
) -> Path:
    """image | depth | coverage | valid mask | semantics (PCA), each target drawn over the
    image on the cells its tokens see (a token's cell spans H / h x W / w pixels): the
    check that every target sits on the pixel its token sees. Without ``alpha`` the
    coverage panel is left out."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    views, height, width = images.shape[:3]
    names = list(view_names) if view_names is not None else [f"view {v}" for v in range(views)]
    depths = depth[valid]
    vmin, vmax = (depths.min().item(), depths.max().item()) if depths.numel() else (0.0, 1.0)
    colors = pca_colors(semantic, valid)
    columns = ["image", "depth", "coverage", "valid mask", "semantics (PCA)"]
    if alpha is None:
        columns.remove("coverage")
    extent = (0, width, height, 0)  # the token maps stretched over the image's pixels
    fig, axes = plt.subplots(
        views, len(columns), figsize=(2.4 * len(columns), 2.5 * views * height / width), squeeze=False
    )
    for v in range(views):
        mask = ~valid[v].numpy()
        overlays = [
            None,
            (np.ma.masked_where(mask, depth[v].numpy()), {"cmap": "viridis", "vmin": vmin, "vmax": vmax}),
            *([] if alpha is None else [(alpha[v].numpy(), {"cmap": "magma", "vmin": 0, "vmax": 1})]),
            (np.ma.masked_where(mask, np.ones(mask.shape)), {"cmap": "cool", "vmin": 0, "vmax": 1}),
            (np.concatenate([colors[v], np.where(mask, 0.0, 1.0)[..., None]], axis=-1), {}),
        ]
        for c, overlay in enumerate(overlays):
            ax = axes[v, c]
            ax.imshow(images[v], interpolation="nearest")
            if overlay is not None:
                picture, style = overlay
                ax.imshow(picture, interpolation="nearest", extent=extent, alpha=0.6, **style)
            ax.set_xlim(0, width)
            ax.set_ylim(height, 0)
    return _save_grid(fig, axes, columns, names, title, path)


def uint8_pictures(images: Tensor) -> np.ndarray:  # [V, 3, H, W] in [0, 1] -> [V, H, W, 3] uint8
    return images.detach().permute(0, 2, 3, 1).clamp(0, 1).mul(255).round().to(torch.uint8).cpu().numpy()


def view_targets(targets: dict[str, Tensor], layout, sample: int) -> dict[str, Tensor]:
    """One sample's targets on the token grid [frames, h, w, ...] -> per view [V, h, w, ...]
    (the ones it has: the direct 2D maps have no alpha)."""
    cells = [layout.view_cells(v) for v in range(layout.num_views)]
    out = {}
    for name in [n for n in ("semantic", "depth", "alpha", "valid") if n in targets]:
        out[name] = torch.stack([targets[name][sample, frame, :, columns] for frame, columns in cells]).float()
    out["valid"] = out["valid"].bool()
    return out
