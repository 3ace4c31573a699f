"""The study's drawdown figures (matplotlib, Agg backend; no display needed).

Every function writes one PNG and returns its path. Sizes are ``figsize x dpi`` pixels exactly
(no tight bounding box), so tests and reports can rely on them.
"""

from __future__ import annotations

import math
import pathlib
import textwrap

import numpy as np

DPI = 100
#: Pixel size (width, height) of each figure.
SIZES = {"losses": (1000, 700), "density_contacts": (1000, 700), "contact_distribution": (800, 500),
         "side_views": (1400, 900), "bridges": (1000, 450)}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _figure(kind, rows=1, cols=1, width=None):
    """A figure of ``SIZES[kind]`` pixels (``width``: a fraction of that width, e.g. for one panel of two)."""
    plt = _pyplot()
    w, h = SIZES[kind]
    w = w if width is None else w * width
    fig, axes = plt.subplots(rows, cols, figsize=(w / DPI, h / DPI), dpi=DPI, squeeze=False)
    return plt, fig, axes


def fit_titles(fig):
    """Wrap the figure's title, and each panel's, onto more lines where one line would be wider than the
    figure (or its panel): a sweep case's title names the case and its results, often too long for one line."""
    renderer = fig.canvas.get_renderer()
    titles = [(fig._suptitle, fig.bbox.width)] if fig._suptitle is not None else []
    # A panel's title is centred on the panel: its room is twice the distance to the nearer figure edge.
    titles += [(ax.title, 2.0 * fig.bbox.width * min(ax.get_position().x0 + ax.get_position().width / 2,
                                                     1.0 - ax.get_position().x0 - ax.get_position().width / 2))
               for ax in fig.axes if ax.get_visible()]
    for text, room in titles:
        line = text.get_text()
        if not line or "\n" in line:
            continue
        wide = text.get_window_extent(renderer).width
        if wide > 0.96 * room:
            text.set_text(textwrap.fill(line, max(16, int(len(line) * 0.96 * room / wide))))


def _save(plt, fig, path):
    from matplotlib.layout_engine import ConstrainedLayoutEngine

    path = pathlib.Path(path)
    fit_titles(fig)
    if not isinstance(fig.get_layout_engine(), ConstrainedLayoutEngine):  # constrained lays out when saving
        fig.tight_layout()  # again: the wrapped titles' extra lines need room
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def plot_losses(path, series: dict, *, title=""):
    """DI, mass loss, volumetric loss and their difference against time since gate opening."""
    plt, fig, axes = _figure("losses", 2, 1)
    t = series["time"]
    ax = axes[0, 0]
    ax.plot(t, series["deformation_index"], label="deformation index DI")
    ax.plot(t, series["mass_loss"], label="mass loss")
    ax.plot(t, series["volume_loss"], label="volumetric loss")
    ax.set_ylabel("[-]")
    ax.set_ylim(-0.05, 1.05)
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    ax.set_title(title or "Drawdown: deformation index and losses")
    ax = axes[1, 0]
    ax.plot(t, series["loss_difference"], color="C3", label="mass - volumetric loss")
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_xlabel("time since gate opening [s]")
    ax.set_ylabel("[-]")
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(plt, fig, path)


def plot_density_contacts(path, series: dict, *, title=""):
    """Bulk density of the upper box and average contact numbers (system, upper, lower) against time."""
    plt, fig, axes = _figure("density_contacts", 2, 1)
    t = series["time"]
    ax = axes[0, 0]
    ax.plot(t, series["bulk_density_upper"], color="C0")
    ax.set_ylabel("bulk density, upper box [kg/m$^3$]")
    ax.grid(alpha=0.3)
    ax.set_title(title or "Drawdown: bulk density and contact number")
    ax = axes[1, 0]
    for key, label in (("n_ca_all", "system"), ("n_ca_upper", "upper box"), ("n_ca_lower", "lower box")):
        ax.plot(t, series[key], label=label)
    ax.set_xlabel("time since gate opening [s]")
    ax.set_ylabel("average contact number n$_{ca}$ [-]")
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(plt, fig, path)


def plot_bridges(path, series: dict, *, title=""):
    """Liquid bridges at a positive gap per particle (ELB), system / upper / lower box, against time."""
    plt, fig, axes = _figure("bridges")
    ax = axes[0, 0]
    t = series["time"]
    for key, label in (("bridge_number_all", "system"), ("bridge_number_upper", "upper box"),
                       ("bridge_number_lower", "lower box")):
        ax.plot(t, series[key], label=label)
    ax.set_xlabel("time since gate opening [s]")
    ax.set_ylabel("bridges at a positive gap per particle [-]")
    ax.set_title(title or "Liquid bridges beyond touch (not counted in n$_{ca}$)")
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(plt, fig, path)


def plot_contact_distribution(path, distributions: dict, peaks: dict | None = None, *, title=""):
    """Fraction of particles with k contacts, one bar group per region, with n_peak marked.

    Args:
        path: Output PNG.
        distributions: Region name -> fractions per k, shape [K].
        peaks: Region name -> n_peak (contacts), drawn as dashed lines.
    """
    plt, fig, axes = _figure("contact_distribution")
    ax = axes[0, 0]
    names = list(distributions)
    width = 0.8 / max(len(names), 1)
    for m, name in enumerate(names):
        d = np.asarray(distributions[name], dtype=np.float64)
        k = np.arange(len(d))
        ax.bar(k + (m - (len(names) - 1) / 2) * width, d, width=width, label=name, color=f"C{m}")
        if peaks and peaks.get(name) is not None and math.isfinite(peaks[name]):
            ax.axvline(peaks[name], color=f"C{m}", ls="--", lw=1)
    ax.xaxis.set_major_locator(plt.MaxNLocator(integer=True))  # k is a count
    ax.set_xlabel("contacts per particle k")
    ax.set_ylabel("fraction of particles")
    ax.set_title(title or "Contact-number distribution (dashed: n$_{peak}$)")
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(plt, fig, path)


def _box_outline(ax, geometry):
    hw, hs, hu = geometry["upper_width"] / 2, geometry["slot_width"] / 2, geometry["upper_height"]
    lw, zl = geometry["lower_width"] / 2, -geometry["lower_drop"]
    kw = dict(color="k", lw=1.2)
    ax.plot([-hw, -hw, -hs], [hu, 0, 0], **kw)
    ax.plot([hw, hw, hs], [hu, 0, 0], **kw)
    ax.plot([-lw, -lw, lw, lw], [0, zl, zl, 0], **kw)


def plot_side_views(path, snapshots, geometry: dict, *, title=""):
    """Side views (x-z) of the particles at several times, with the fitted SA and AoR lines.

    Args:
        path: Output PNG.
        snapshots: List of dicts with ``label``, ``positions`` [m] [N, 3], ``radii`` [m] [N], and
            optional ``shear`` / ``repose`` results (see :func:`warp_dem.io.results.snapshot_angles`).
        geometry: upper_width, slot_width, upper_height, lower_width, lower_drop, fill_height [m].
    """
    from matplotlib.collections import EllipseCollection

    n = max(len(snapshots), 1)
    cols = min(n, 2)
    rows = math.ceil(n / cols)
    plt, fig, axes = _figure("side_views", rows, cols, width=None if cols > 1 else 0.6)
    fig.set_layout_engine("constrained")  # room for the shared depth colour bar
    hw = max(geometry["lower_width"], geometry["upper_width"]) / 2
    tops = [float(np.max(np.asarray(s["positions"])[:, 2] + np.asarray(s["radii"]))) for s in snapshots
            if len(s["positions"])]
    z_top = min(geometry["upper_height"], 1.15 * max(tops + [geometry["fill_height"] * 0.5]))
    for ax in axes.flat[n:]:
        ax.axis("off")
    for ax, snap in zip(axes.flat, snapshots):
        pos = np.asarray(snap["positions"], dtype=np.float64)
        r = np.asarray(snap["radii"], dtype=np.float64)
        order = np.argsort(pos[:, 1])[::-1]  # draw back to front
        y = pos[order, 1]
        span = max(float(np.ptp(y)), 1e-9) if len(y) else 1.0
        colors = plt.cm.viridis((y - y.min()) / span) if len(y) else "C0"
        ec = EllipseCollection(2 * r[order], 2 * r[order], 0.0, units="xy", offsets=pos[order][:, [0, 2]],
                               offset_transform=ax.transData, facecolors=colors, edgecolors="none")
        ax.add_collection(ec)
        _box_outline(ax, geometry)
        shear = snap.get("shear")
        hs = geometry["slot_width"] / 2
        if shear:
            for side, edge in (("left", -hs), ("right", hs)):
                s = shear.get(side) or {}
                if s.get("x_top") is not None and math.isfinite(s.get("x_top", math.nan)):
                    ax.plot([edge, s["x_top"]], [0.0, s["h_top"]], color="r", lw=2)
        repose = snap.get("repose")
        aor_text = ""
        if repose and math.isfinite(repose.get("aor_deg", math.nan)):
            zf = -geometry["lower_drop"]
            height = repose["heap_height"]
            px = repose["peak_x"]
            for side, sign in (("left", -1.0), ("right", 1.0)):
                a = repose[side].get("angle_deg", math.nan)
                fit_x, fit_z = repose[side].get("x_fit"), repose[side].get("z_fit")
                if fit_x is not None and fit_z is not None and fit_x[1] > fit_x[0]:
                    # The fitted line over the bins it fits (solid), continued down to the floor (dashed).
                    slope = (fit_z[1] - fit_z[0]) / (fit_x[1] - fit_x[0])
                    ax.plot(fit_x, fit_z, color="orange", lw=2.5)
                    if slope != 0.0:
                        lo = 0 if slope > 0 else 1  # the outer, lower end
                        x_floor = fit_x[lo] + (zf - fit_z[lo]) / slope
                        ax.plot([x_floor, fit_x[lo]], [zf, fit_z[lo]], color="orange", lw=1.5, ls="--")
                elif math.isfinite(a) and a > 0:
                    run = height / math.tan(math.radians(a))
                    ax.plot([px, px + sign * run], [zf + height, zf], color="orange", lw=2)
            aor_text = f"AoR {repose['aor_deg']:.1f}°"
        elif repose and any("rejected" in repose.get(side, {}) for side in ("left", "right")):
            aor_text = "AoR n/a"  # a fit that is no flank yet (metrics.AOR_MIN_R2)
        sa_text = f"SA {shear['chord_deg']:.1f}°" if shear and math.isfinite(shear.get("chord_deg", math.nan)) else ""
        ax.set_title(f"{snap.get('label', '')}   {sa_text}   {aor_text}".strip())
        ax.set_xlim(-hw * 1.05, hw * 1.05)
        ax.set_ylim(-geometry["lower_drop"] * 1.05, z_top)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("z [m]")
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color="r", lw=2, label="shear angle SA (failure surface)"),
               Line2D([], [], color="orange", lw=2, label="angle of repose AoR (fitted flanks; dashed: to the floor)")]
    axes.flat[0].legend(handles=handles, loc="lower left", fontsize=8)  # the lower box is empty at first
    depth = plt.cm.ScalarMappable(cmap="viridis", norm=plt.Normalize(0.0, 1.0))
    bar = fig.colorbar(depth, ax=list(axes.flat[:n]), shrink=0.8, pad=0.02)
    bar.set_label("depth y: 0 front (drawn on top) to 1 back, of the grains' extent")
    if title:
        fig.suptitle(title)
    return _save(plt, fig, path)
