"""Pictures of a fitted field, as in the paper's figures (matplotlib, Agg, no display).

One PNG with three panels, all in world units:

1. F on an axis-aligned cutting plane: a diverging colour map (blue inside,
   red outside) with iso-contours at regular spacing, the zero contour bold
   black and the outline of the detail field's support dashed green;
2. |grad F| on the same plane, with the region where it exceeds 1 hatched and
   outlined in red (outside the support F = f is 1-Lipschitz, so any such
   region must lie inside it);
3. a shaded rendering of the zero level set: a coarse narrow-band marching
   cubes mesh, flat-shaded and drawn back to front, seen from the side of
   the plane's normal (the cutting plane's trace is drawn across it).

The title carries the model id, sigma, the Lipschitz bound K and the fit's
quality summary. ``render_preview_png`` is the entry point; the worker calls
``write_preview`` to store the picture in a bundle.
"""

from __future__ import annotations

import io
import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .bundle import PREVIEW_FILE, Bundle, read_bundle
from .engine import DOMAIN_PADDING, SdfModel
from .errors import FeatureUnavailable, InvalidInput
from .extract import extract_mesh, model_box_world, write_atomically

AXES = ("x", "y", "z")
# In-plane (horizontal, vertical) world axes of each cutting plane.
PLANE_AXES = {"x": (1, 2), "y": (0, 2), "z": (0, 1)}
DEFAULT_WIDTH = 1800
DEFAULT_HEIGHT = 640
# Smaller pictures leave the three panels no room.
MIN_WIDTH = 600
MIN_HEIGHT = 300
MAX_PIXELS = 4096
DPI = 100
# Field samples along the longer in-plane side of the slice.
DEFAULT_SLICE_SAMPLES = 240
# Marching cubes resolution of the rendered zero set (bounded work even for a
# poorly fitted network whose small |F| defeats the Lipschitz culling).
DEFAULT_RENDER_RESOLUTION = 64
ISO_CONTOURS = 16
ZERO_CONTOUR_COLOR = "black"
SUPPORT_COLOR = "#00b000"
STEEP_COLOR = "red"
SURFACE_COLOR = np.array([0.80, 0.72, 0.55])
# |grad F| counts as above 1 beyond this: an exact SDF network has norm 1 up
# to float32 rounding (a few 1e-7), which must not be painted as steep.
STEEP_TOLERANCE = 1e-4


@dataclass(frozen=True)
class SliceSamples:
    """F, |grad F| and the detail support on a grid of the cutting plane.

    Attributes
    ----------
    axis : str
      Normal of the plane, "x", "y" or "z".
    position_world : float
      World coordinate of the plane along ``axis``.
    u, v : (nu,), (nv,) float64
      World coordinates of the samples along the plane's horizontal and
      vertical axes (``PLANE_AXES[axis]``).
    value : (nv, nu) float64
      F, world units.
    gradient_norm : (nv, nu) float64
      |grad F|, unit-free.
    in_support : (nv, nu) bool
      Whether the detail field can be non-zero there.
    """

    axis: str
    position_world: float
    u: np.ndarray
    v: np.ndarray
    value: np.ndarray
    gradient_norm: np.ndarray
    in_support: np.ndarray


def _check_axis(axis: str) -> str:
    axis = str(axis).lower()
    if axis not in AXES:
        raise InvalidInput(f"axis must be one of x, y, z, got {axis!r}")
    return axis


def _check_finite(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise InvalidInput(f"{name} must be a number")
    value = float(value)
    if not math.isfinite(value):
        raise InvalidInput(f"{name} must be finite")
    return value


def _check_pixels(value, name: str, smallest: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InvalidInput(f"{name} must be an integer")
    if not smallest <= int(value) <= MAX_PIXELS:
        raise InvalidInput(f"{name} must be between {smallest} and {MAX_PIXELS} pixels, got {value}")
    return int(value)


def padded_box_world(model: SdfModel) -> tuple[np.ndarray, np.ndarray]:
    """The model's world box padded like the extraction grid: (3,), (3,) float64."""
    lo, hi = model_box_world(model)
    padding = DOMAIN_PADDING * model.scale
    return lo - padding, hi + padding


def sample_slice(model: SdfModel, axis: str = "z", offset: float = 0.0,
                 samples: int = DEFAULT_SLICE_SAMPLES) -> SliceSamples:
    """Sample F, |grad F| and the detail support on an axis-aligned plane.

    Parameters
    ----------
    model : SdfModel
    axis : str
      Normal of the plane.
    offset : float
      World distance of the plane from the centre of the model's box along
      ``axis`` (0: the middle plane).
    samples : int
      Samples along the longer in-plane side (square cells).
    """
    axis = _check_axis(axis)
    offset = _check_finite(offset, "offset")
    lo, hi = padded_box_world(model)
    normal = AXES.index(axis)
    horizontal, vertical = PLANE_AXES[axis]
    position = 0.5 * (lo[normal] + hi[normal]) + offset
    step = max(hi[horizontal] - lo[horizontal], hi[vertical] - lo[vertical]) / max(int(samples) - 1, 1)
    u = np.arange(lo[horizontal], hi[horizontal] + 0.5 * step, step)
    v = np.arange(lo[vertical], hi[vertical] + 0.5 * step, step)
    grid_u, grid_v = np.meshgrid(u, v)
    points = np.empty((grid_u.size, 3))
    points[:, horizontal] = grid_u.ravel()
    points[:, vertical] = grid_v.ravel()
    points[:, normal] = position
    value, gradient = model.gradient(points)
    in_support = model.detail.support_mask((points - model.center) / model.scale)
    shape = grid_u.shape
    return SliceSamples(axis=axis, position_world=float(position), u=u, v=v, value=value.reshape(shape),
                        gradient_norm=np.linalg.norm(gradient, axis=1).reshape(shape),
                        in_support=in_support.reshape(shape))


def _format(value, digits: int = 3) -> str:
    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
        return f"{value:.{digits}g}"
    return "-"


def quality_summary(manifest: dict) -> str:
    """One line from the manifest's quality report (normalised units, as recorded)."""
    quality = manifest.get("quality")
    if not isinstance(quality, dict):
        return "quality: not recorded"
    parts = []

    def stat(key: str, field: str):
        entry = quality.get(key)
        return entry.get(field) if isinstance(entry, dict) else None

    if stat("surface_abs_F", "p99") is not None:
        parts.append(f"|F| on surface p99 {_format(stat('surface_abs_F', 'p99'))}")
    if stat("network_surface_abs_f", "p99") is not None:
        parts.append(f"(network alone {_format(stat('network_surface_abs_f', 'p99'))})")
    if stat("zero_set_to_mesh", "p99") is not None:
        parts.append(f"zero set to mesh p99 {_format(stat('zero_set_to_mesh', 'p99'))}, "
                     f"max {_format(stat('zero_set_to_mesh', 'max'))}")
    if isinstance(quality.get("sign_agreement"), (int, float)):
        parts.append(f"sign agreement {100 * quality['sign_agreement']:.2f}%")
    if isinstance(quality.get("max_grad_outside_support"), (int, float)):
        parts.append(f"max |grad F| off support {_format(quality['max_grad_outside_support'])}")
    if not parts:
        note = quality.get("note")
        return f"quality: {note}" if isinstance(note, str) else "quality: not recorded"
    return "quality (normalised units): " + ", ".join(parts)


def _title(model: SdfModel, model_id: str) -> str:
    sigmas = [_format(level.sigma * model.scale) for level in model.detail.levels]
    support = (f"sigma = {sigmas[0]} world ({_format(model.sigma)} normalised)" if len(sigmas) == 1
               else f"sigma = {' / '.join(sigmas)} world ({len(sigmas)} levels, coarse first)")
    return f"{model_id}: {support}, K = {_format(model.lipschitz_bound)}, {model.detail.count} RBF centres"


def _iso_levels(values: np.ndarray) -> np.ndarray:
    """Regularly spaced contour levels over the value range, without 0 (drawn on its own)."""
    from matplotlib.ticker import MaxNLocator  # noqa: PLC0415

    levels = MaxNLocator(ISO_CONTOURS).tick_values(float(values.min()), float(values.max()))
    spacing = levels[1] - levels[0] if len(levels) > 1 else 1.0
    return levels[np.abs(levels) > 1e-9 * spacing]


def _has_crossing(values: np.ndarray, level: float) -> bool:
    return bool(values.min() < level < values.max())


def _draw_slice(axes, figure, samples: SliceSamples) -> float | None:
    """Draw the F panel; return the iso-contour spacing (world units, None without contours)."""
    from matplotlib.colors import CenteredNorm  # noqa: PLC0415

    extent = (samples.u[0], samples.u[-1], samples.v[0], samples.v[-1])
    image = axes.imshow(samples.value, origin="lower", extent=extent, cmap="RdBu_r",
                        norm=CenteredNorm(vcenter=0.0), interpolation="bilinear")
    figure.colorbar(image, ax=axes, shrink=0.85, label="F (world units)")
    levels = _iso_levels(samples.value)
    if len(levels):
        axes.contour(samples.u, samples.v, samples.value, levels=levels, colors="0.3", linewidths=0.5, alpha=0.7)
    if _has_crossing(samples.value, 0.0):
        axes.contour(samples.u, samples.v, samples.value, levels=[0.0], colors=ZERO_CONTOUR_COLOR, linewidths=2.2)
    support = samples.in_support.astype(np.float64)
    if _has_crossing(support, 0.5):
        axes.contour(samples.u, samples.v, support, levels=[0.5], colors=SUPPORT_COLOR, linewidths=1.3,
                     linestyles="dashed")
    return levels[1] - levels[0] if len(levels) > 1 else None


def _draw_legend(figure, spacing: float | None) -> None:
    from matplotlib.lines import Line2D  # noqa: PLC0415
    from matplotlib.patches import Patch  # noqa: PLC0415

    handles = [Line2D([], [], color=ZERO_CONTOUR_COLOR, lw=2.2, label="F = 0 (white on |grad F|)"),
               Line2D([], [], color="0.3", lw=0.5, label=f"iso-contours of F every {_format(spacing)} world"),
               Line2D([], [], color=SUPPORT_COLOR, lw=1.3, ls="dashed", label="detail support"),
               Patch(facecolor="none", edgecolor=STEEP_COLOR, hatch="////", label="|grad F| > 1")]
    figure.legend(handles=handles, loc="outside lower center", ncols=len(handles), fontsize="small",
                  frameon=False)


def _draw_gradient(axes, figure, samples: SliceSamples) -> None:
    extent = (samples.u[0], samples.u[-1], samples.v[0], samples.v[-1])
    norm = samples.gradient_norm
    top = max(1.5, float(np.quantile(norm, 0.995)))
    image = axes.imshow(norm, origin="lower", extent=extent, cmap="viridis", vmin=0.0, vmax=top,
                        interpolation="bilinear")
    figure.colorbar(image, ax=axes, shrink=0.85, label="|grad F|")
    threshold = 1.0 + STEEP_TOLERANCE
    if _has_crossing(norm, threshold):
        axes.contourf(samples.u, samples.v, norm, levels=[threshold, float(norm.max()) + 1.0],
                      colors="none", hatches=["////"])
        axes.contour(samples.u, samples.v, norm, levels=[threshold], colors=STEEP_COLOR, linewidths=1.0)
    if _has_crossing(samples.value, 0.0):
        axes.contour(samples.u, samples.v, samples.value, levels=[0.0], colors="white", linewidths=0.8)
    fraction = float((norm > threshold).mean())
    axes.set_title(f"|grad F| (hatched where > 1: {100 * fraction:.1f}% of the plane)", fontsize="small")


def _camera(axis: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit (towards the viewer, right, up) for a view from the plane normal's side, tilted."""
    normal = AXES.index(axis)
    horizontal, vertical = PLANE_AXES[axis]
    eye = np.zeros(3)
    eye[normal], eye[horizontal], eye[vertical] = 1.0, -0.45, 0.35
    eye /= np.linalg.norm(eye)
    up_hint = np.zeros(3)
    up_hint[vertical] = 1.0
    right = np.cross(up_hint, eye)
    right /= np.linalg.norm(right)
    return eye, right, np.cross(eye, right)


def _draw_render(axes, model: SdfModel, samples: SliceSamples, resolution: int) -> None:
    from matplotlib.collections import PolyCollection  # noqa: PLC0415

    mesh = extract_mesh(model, resolution)
    eye, right, up = _camera(samples.axis)
    lo, hi = padded_box_world(model)
    centre = 0.5 * (lo + hi)
    radius = 0.5 * float(np.linalg.norm(hi - lo))
    axes.set_xlim(-radius, radius)
    axes.set_ylim(-radius, radius)
    axes.set_xticks([])
    axes.set_yticks([])
    axes.set_title(f"zero level set (marching cubes, {resolution} voxels a side)", fontsize="small")
    if len(mesh.faces) == 0:
        axes.text(0.0, 0.0, "no zero crossing in the box", ha="center", va="center")
        return
    triangles = mesh.vertices[mesh.faces] - centre
    normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    lengths = np.linalg.norm(normals, axis=1)
    facing = (normals @ eye > 0.0) & (lengths > 0.0)
    triangles, normals = triangles[facing], normals[facing] / lengths[facing, None]
    # Painter's algorithm: far faces first (small faces of a closed surface).
    order = np.argsort(triangles.mean(axis=1) @ eye)
    triangles, normals = triangles[order], normals[order]
    light = eye + 0.6 * up + 0.3 * right
    light /= np.linalg.norm(light)
    shade = 0.3 + 0.7 * np.clip(normals @ light, 0.0, 1.0)
    colours = np.clip(shade[:, None] * SURFACE_COLOR, 0.0, 1.0)
    projected = np.stack([triangles @ right, triangles @ up], axis=-1)
    axes.add_collection(PolyCollection(projected, facecolors=colours, edgecolors=colours, linewidths=0.2))
    # The cutting plane's trace: its corners projected.
    normal = AXES.index(samples.axis)
    horizontal, vertical = PLANE_AXES[samples.axis]
    corners = np.zeros((4, 3))
    corners[:, normal] = samples.position_world
    corners[:, horizontal] = [lo[horizontal], hi[horizontal], hi[horizontal], lo[horizontal]]
    corners[:, vertical] = [lo[vertical], lo[vertical], hi[vertical], hi[vertical]]
    outline = np.vstack([corners, corners[:1]]) - centre
    axes.plot(outline @ right, outline @ up, color="0.4", lw=0.8, ls="dotted")


def build_preview_figure(model: SdfModel, *, model_id: str | None = None, axis: str = "z", offset: float = 0.0,
                         width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT,
                         slice_samples: int = DEFAULT_SLICE_SAMPLES,
                         render_resolution: int = DEFAULT_RENDER_RESOLUTION):
    """The preview as a matplotlib Figure (Agg canvas) and its axes by panel name.

    Returns
    -------
    figure : matplotlib.figure.Figure
      ``width`` x ``height`` pixels at ``DPI``.
    axes : dict
      ``"field"``, ``"gradient"`` and ``"render"``; the first two have
      world-unit data coordinates (the plane's horizontal and vertical axes).
    """
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415
        from matplotlib.figure import Figure  # noqa: PLC0415
    except ImportError:
        raise FeatureUnavailable("pictures need matplotlib, which this installation lacks "
                                 "(pip install matplotlib)") from None

    width = _check_pixels(width, "width", MIN_WIDTH)
    height = _check_pixels(height, "height", MIN_HEIGHT)
    samples = sample_slice(model, axis, offset, slice_samples)
    figure = Figure(figsize=(width / DPI, height / DPI), dpi=DPI, layout="constrained")
    FigureCanvasAgg(figure)
    field_axes, gradient_axes, render_axes = figure.subplots(1, 3, gridspec_kw={"width_ratios": [1.0, 1.0, 0.8]})
    names = PLANE_AXES[samples.axis]
    for axes in (field_axes, gradient_axes):
        axes.set_aspect("equal")
        axes.set_xlabel(f"{AXES[names[0]]} (world)")
        axes.set_ylabel(f"{AXES[names[1]]} (world)")
    spacing = _draw_slice(field_axes, figure, samples)
    field_axes.set_title(f"F on the plane {samples.axis} = {_format(samples.position_world, 4)}", fontsize="small")
    _draw_gradient(gradient_axes, figure, samples)
    render_axes.set_aspect("equal")
    _draw_render(render_axes, model, samples, render_resolution)
    identifier = model_id or str(model.manifest.get("name", "model"))
    _draw_legend(figure, spacing)
    figure.suptitle(f"{_title(model, identifier)}\n{quality_summary(model.manifest)}", fontsize="medium")
    return figure, {"field": field_axes, "gradient": gradient_axes, "render": render_axes}


def figure_png(figure) -> bytes:
    """Encode a figure built by :func:`build_preview_figure` as PNG bytes (its exact pixel size)."""
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=DPI)
    return buffer.getvalue()


def render_preview_png(source, *, model_id: str | None = None, axis: str = "z", offset: float = 0.0,
                       width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT,
                       slice_samples: int = DEFAULT_SLICE_SAMPLES,
                       render_resolution: int = DEFAULT_RENDER_RESOLUTION) -> bytes:
    """The preview picture of a model as PNG bytes.

    Parameters
    ----------
    source : SdfModel, Bundle or path
      A loaded model, a validated bundle (it may be one held in memory, not
      yet written), or a bundle directory.
    model_id : str, optional
      Shown in the title (default: the manifest's name).
    axis : str
      Normal of the cutting plane, "x", "y" or "z".
    offset : float
      World distance of the plane from the middle of the model's box.
    width, height : int
      Picture size in pixels (at least ``MIN_WIDTH`` x ``MIN_HEIGHT``, at most
      ``MAX_PIXELS`` a side).
    slice_samples : int
      Field samples along the plane's longer side.
    render_resolution : int
      Marching cubes resolution of the shaded zero set.

    Raises
    ------
    InvalidInput
      Bad axis, offset or size.
    FeatureUnavailable
      matplotlib or scikit-image is not installed.
    BundleError
      ``source`` is a path to a bad bundle.
    """
    options = {"model_id": model_id, "axis": axis, "offset": offset, "width": width, "height": height,
               "slice_samples": slice_samples, "render_resolution": render_resolution}
    if isinstance(source, SdfModel):
        return figure_png(build_preview_figure(source, **options)[0])
    bundle = source if isinstance(source, Bundle) else read_bundle(source)
    with ThreadPoolExecutor(max(1, min(4, os.cpu_count() or 1)), thread_name_prefix="lipsdf-preview") as executor:
        return figure_png(build_preview_figure(SdfModel(bundle, executor), **options)[0])


def write_preview(bundle_directory: str | os.PathLike, **options) -> Path:
    """Render a bundle's preview and store it as its ``preview.png`` (atomically).

    preview.png is an optional, checksum-free bundle file, so adding or
    replacing it leaves the bundle valid. ``options`` go to
    :func:`render_preview_png`.

    Returns
    -------
    path : Path
      The written preview.png.
    """
    directory = Path(bundle_directory)
    png = render_preview_png(directory, **options)
    return write_atomically(directory / PREVIEW_FILE, png)
