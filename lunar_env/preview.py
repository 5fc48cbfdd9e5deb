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


def topdown_image(hm: HeightMap, path_xy: np.ndarray, goal_xy: np.ndarray, state=None, size: int = 400) -> np.ndarray:
    """A top-down RGB image (size × size, uint8) of the map with the path, goal and rover.

    Used by ``LunarRoverEnv.render()``; cheap (numpy only). North (+y) is up.
    """
    from .terrain import colormap

    step = max(1, int(np.ceil(max(hm.shape) / size)))
    shade = hillshade(hm)[::step, ::step]
    slope = hm.slope_deg()[::step, ::step]
    rgb = colormap(slope / 30.0)[..., :3].astype(np.float32) * (0.35 + 0.65 * shade[..., None])
    img = np.ascontiguousarray(rgb[::-1].astype(np.uint8))  # row 0 = top = max y
    h, w = img.shape[:2]
    x0, _, _, y1 = hm.extent
    px = hm.cell * step

    def to_px(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xy = np.atleast_2d(xy)
        c = np.clip(np.rint((xy[:, 0] - x0) / px).astype(int), 0, w - 1)
        r = np.clip(np.rint((y1 - xy[:, 1]) / px).astype(int), 0, h - 1)
        return r, c

    def dot(xy, colour, radius) -> None:
        r, c = to_px(np.asarray(xy)[:2])
        rr, cc = np.ogrid[:h, :w]
        img[(rr - r[0]) ** 2 + (cc - c[0]) ** 2 <= radius**2] = colour

    if len(path_xy) > 1:  # dense samples along each segment make a line
        p = np.asarray(path_xy, np.float64)
        seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
        n = np.maximum(1, np.ceil(seg / (px / 2)).astype(int))
        pts = np.concatenate([np.linspace(a, b, k, endpoint=False) for a, b, k in zip(p[:-1], p[1:], n)] + [p[-1:]])
        r, c = to_px(pts)
        img[r, c] = (40, 120, 255)
    rad = max(2, size // 100)
    dot(goal_xy, (255, 40, 200), rad + 1)
    if state is not None:
        dot(state.position[:2], (255, 255, 255), rad)
        tip = state.position[:2] + 2.5 * rad * px * np.array([np.cos(state.yaw), np.sin(state.yaw)])
        dot(tip, (20, 20, 20), max(1, rad // 2))
    return img
