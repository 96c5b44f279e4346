"""Paper Fig. 4: SDM tip position and its derivative against the normalised string length.

This module's one job is that figure. matplotlib is optional (``pip install 'rcmsnake[plot]'``)
and imported only when :func:`plot_fig4` runs; the figure is drawn with the Agg backend on its
own canvas, so no global pyplot state is touched.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..fileio import atomic_file
from ..kinematics.sdm import ConstantCurvatureSDM, SDMModel, normalised_length
from ..viz.figures import matplotlib_figure
from .fit import CalibrationData, FitResult

__all__ = ["fig4_figure", "plot_fig4"]

_N_CURVE = 400


def plot_fig4(
    fit_or_model: FitResult | SDMModel,
    data: CalibrationData | None = None,
    path: str | os.PathLike[str] = "fig4.png",
    *,
    constant_curvature: ConstantCurvatureSDM | None = None,
    title: str | None = None,
    dpi: int = 150,
) -> Path:
    """Draw paper Fig. 4 (:func:`fig4_figure`) and save it atomically; return the path.

    Args: as :func:`fig4_figure`, and
        path: Output image file; the format follows its suffix (.png, .pdf, .svg ...).
        dpi: Resolution of raster output [dots per inch].
    """
    fig = fig4_figure(fit_or_model, data, constant_curvature=constant_curvature, title=title)
    return _save_atomic(fig, Path(path), dpi)


def fig4_figure(
    fit_or_model: FitResult | SDMModel,
    data: CalibrationData | None = None,
    *,
    constant_curvature: ConstantCurvatureSDM | None = None,
    title: str | None = None,
) -> Any:
    """Paper Fig. 4 for a fitted model, as a matplotlib Figure (Agg canvas).

    Four panels against the normalised string length l [-]: tip x and tip z [mm] (data points
    and fitted curve), and their derivatives dx/dl and dz/dl [mm]. A constant-curvature model,
    if given, is drawn dashed for comparison. The curves span the model's calibrated range.

    Args:
        fit_or_model: A :class:`FitResult` (its data are plotted unless ``data`` is given) or an
            :class:`SDMModel`.
        data: Calibration samples to plot as points (optional).
        constant_curvature: Comparison model drawn dashed (optional).
        title: Figure title; a default names the fit.

    Returns:
        The Figure; its axes: 0 tip x, 1 tip z, 2 dx/dl, 3 dz/dl (then the secondary cable
        axes of the top row).
    """
    if isinstance(fit_or_model, FitResult):
        model = fit_or_model.model
        data = fit_or_model.data if data is None else data
    elif isinstance(fit_or_model, SDMModel):
        model = fit_or_model
    else:
        raise InputError(
            f"plot_fig4 needs a FitResult or an SDMModel, got {type(fit_or_model).__name__}"
        )
    if data is not None and not isinstance(data, CalibrationData):
        raise InputError(f"data must be CalibrationData or None, got {type(data).__name__}")
    if constant_curvature is not None and not isinstance(constant_curvature, ConstantCurvatureSDM):
        raise InputError(
            "constant_curvature must be a ConstantCurvatureSDM or None, got "
            f"{type(constant_curvature).__name__}"
        )
    Figure, FigureCanvasAgg = matplotlib_figure()

    length = model.string_length
    lo, hi = model.cable_range
    cables = np.linspace(lo, hi, _N_CURVE)
    l_curve = normalised_length(cables, length)
    tips = model.tips(cables) * 1e3
    slopes = model.tip_derivatives(cables) * (-length * 1e3)  # d/dl = d/dcable * dcable/dl

    fig = Figure(figsize=(10.0, 7.5), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 2, sharex=True)
    panels = (
        (axes[0, 0], 0, tips, "tip x [mm]"),
        (axes[0, 1], 2, tips, "tip z [mm]"),
        (axes[1, 0], 0, slopes, "dx/dl [mm]"),
        (axes[1, 1], 2, slopes, "dz/dl [mm]"),
    )
    fitted_label = f"fitted model (Bernstein degree {model.degree}, 3 sinusoids)"
    for ax, axis, values, label in panels:
        if data is not None and values is tips:
            measured = data.tip_x if axis == 0 else data.tip_z
            ax.plot(
                normalised_length(data.cable, length),
                measured * 1e3,
                ".",
                color="0.6",
                markersize=3,
                zorder=3,
                label=f"calibration data ({data.n_samples} samples)",
            )
        ax.plot(l_curve, values[:, axis], "-", color="C0", linewidth=1.5, label=fitted_label)
        if constant_curvature is not None:
            cc_lo = max(lo, constant_curvature.cable_range[0])
            cc_hi = min(hi, constant_curvature.cable_range[1])
            cc_cables = np.linspace(cc_lo, cc_hi, _N_CURVE)
            cc_values = (
                constant_curvature.tips(cc_cables) * 1e3
                if values is tips
                else constant_curvature.tip_derivatives(cc_cables) * (-length * 1e3)
            )
            ax.plot(
                normalised_length(cc_cables, length),
                cc_values[:, axis],
                "--",
                color="C3",
                label=(
                    "constant curvature "
                    f"(tendon offset {constant_curvature.tendon_offset * 1e3:.3g} mm)"
                ),
            )
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    for ax in axes[1]:
        ax.set_xlabel("normalised string length l [-]")
    for ax in axes[0]:
        top = ax.secondary_xaxis(
            "top",
            functions=(lambda l: (1.0 - l) * length * 1e3, lambda c: 1.0 - c / (length * 1e3)),
        )
        top.set_xlabel("cable [mm]")
    axes[0, 0].set_xlim(float(l_curve.min()), float(l_curve.max()))
    if title is None:
        title = (
            "SDM tip position and derivative vs normalised string length (paper Fig. 4); "
            f"calibrated on cable {lo * 1e3:g}-{hi * 1e3:g} mm"
        )
        if isinstance(fit_or_model, FitResult):
            title += f"\nfit rms x {fit_or_model.rms_x_mm:.3f} mm, z {fit_or_model.rms_z_mm:.3f} mm"
    fig.suptitle(title, fontsize=11)
    return fig


def _save_atomic(fig: Any, path: Path, dpi: int) -> Path:  # a matplotlib Figure (imported lazily)
    """Save through a temporary file in the target directory, then os.replace."""
    fmt = path.suffix.lstrip(".").lower() or "png"
    with atomic_file(path, what="figure", binary=True) as fh:
        fig.savefig(fh, format=fmt, dpi=dpi)
    return path
