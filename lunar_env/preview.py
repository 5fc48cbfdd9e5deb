"""Terrain preview images: hillshade with slope colouring, axes in metres."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .terrain import HeightMap


def hillshade(hm: HeightMap, azimuth_deg: float = 315.0, altitude_deg: float = 30.0) -> np.ndarray:
    """Lambertian hillshade in [0, 1] (sun from ``azimuth_deg``, low sun as at the lunar poles)."""
    gy, gx = np.gradient(hm.heights.astype(np.float64), hm.cell)
    az, alt = np.radians(azimuth_deg), np.radians(altitude_deg)
    sun = np.array([np.sin(az) * np.cos(alt), np.cos(az) * np.cos(alt), np.sin(alt)])
    norm = np.sqrt(gx * gx + gy * gy + 1.0)
    return np.clip((-gx * sun[0] - gy * sun[1] + sun[2]) / norm, 0.0, 1.0)


def render_preview(
    hm: HeightMap,
    out: str | Path,
    colour: str = "slope",
    slope_max_deg: float = 30.0,
    title: str | None = None,
    max_pixels: int = 1200,
) -> Path:
    """Write a PNG of ``hm``: hillshade tinted by slope (or elevation), axes and colour bar.

    Returns:
        The path written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LinearSegmentedColormap

    from .terrain import _RAMPS

    step = max(1, int(np.ceil(max(hm.shape) / max_pixels)))
    shade = hillshade(hm)[::step, ::step]
    if colour == "slope":
        values = hm.slope_deg()[::step, ::step]
        vmin, vmax, label, ramp = 0.0, slope_max_deg, "slope [deg]", "slope"
    elif colour == "elevation":
        values = hm.heights[::step, ::step]
        vmin, vmax, label, ramp = float(values.min()), float(values.max()), "elevation [m]", "elevation"
    else:
        raise ValueError(f"unknown preview colouring {colour!r}; use 'slope' or 'elevation'")
    stops = _RAMPS[ramp]
    cmap = LinearSegmentedColormap.from_list(ramp, [(s[0], (s[1] / 255, s[2] / 255, s[3] / 255)) for s in stops])
    rgb = cmap(np.clip((values - vmin) / max(vmax - vmin, 1e-9), 0, 1))[..., :3]
    img = rgb * (0.35 + 0.65 * shade[..., None])
    xmin, xmax, ymin, ymax = hm.extent
    fig, ax = plt.subplots(figsize=(7.5, 6.5), dpi=110)
    ax.imshow(img, origin="lower", extent=(xmin, xmax, ymin, ymax), interpolation="nearest")
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(vmin, vmax))
    fig.colorbar(sm, ax=ax, label=label, shrink=0.85)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or hm.provenance.describe(), fontsize=8, wrap=True)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(out)
    return out
