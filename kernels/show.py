"""`viable kernel show`: one heading's slice of the kernel drawn over the track (like
Fig. 4 of the paper): walls dark, track cells where a car at that heading is doomed (or
does not fit) light, safe cells coloured, an arrow for the heading; the PNG has a title
and a legend above it."""

from __future__ import annotations

import math

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from kernels.kernel import Kernel
from kernels.params import heading_index
from kernels.transitions import steering_state

WALL = (40, 40, 40)
UNSAFE = (235, 225, 215)
SAFE = (30, 120, 210)


def heading_slice(kernel: Kernel, heading: float, steering: float = 0.0) -> tuple[np.ndarray, int, int]:
    """bool (rows, cols) of the cells safe at world `heading` (a racing kernel: at its
    lowest speed level), and the heading bin and steering state used."""
    p = kernel.params
    h = heading_index(heading - kernel.map.origin[2], p.headings)
    s = steering_state(steering, p) if p.steering else 0
    return _plane(kernel, kernel.plane(h, 0, s), kernel.track_mask()), h, s


def _plane(kernel: Kernel, plane: int, track: np.ndarray) -> np.ndarray:
    """bool (rows, cols) of the cells safe in one (heading, steering) plane; only the
    plane's bytes of the packed kernel are unpacked."""
    first, n = plane * kernel.n_cells, kernel.n_cells
    packed = kernel.safe[first // 8:(first + n + 7) // 8]
    bits = np.unpackbits(packed, bitorder="little")[first % 8:first % 8 + n]
    out = np.zeros_like(track)
    out[track] = bits.astype(bool)
    return out


def render(kernel: Kernel, heading: float, steering: float = 0.0, scale: int = 1) -> tuple[Image.Image, dict]:
    """The picture, titled (map, heading, the kernel's parameters, how much is safe) and
    with a legend of its colours, and what it shows (heading bin, safe cells)."""
    safe, h, s = heading_slice(kernel, heading, steering)
    image, info = _picture(kernel, kernel.track_mask(), safe, h, s, scale)
    p = kernel.params
    steer = f", steering {p.mode_angles()[s]:+.2f} rad held" if p.steering else ""
    title = [f"{kernel.map.name}: heading {info['heading']:.2f} rad (the arrow; bin {h} of {p.headings}){steer}",
             f"{p.speed:g} m/s, {p.cells_per_m} cells/m, {p.modes} modes over +-{p.max_steer:g} rad, "
             f"margin {p.margin:g} m, period {p.period:g} s" + (", steering tracked" if p.steering else ""),
             f"safe here: {info['safe_cells']} of {info['track_cells']} track cells; "
             f"whole kernel: {100 * kernel.safe_states / max(kernel.n_states, 1):.1f} % of states"]
    legend = [(SAFE, "safe at this heading"), (UNSAFE, "track, unsafe (or the car does not fit)"), (WALL, "wall")]
    return _titled(image, title, legend), info


def _titled(image: Image.Image, lines: list[str], legend: list[tuple[tuple, str]]) -> Image.Image:
    """`image` below a white band with the title lines and a legend of colour swatches;
    the band is as wide as its text needs (the picture may be narrower)."""
    try:
        font = ImageFont.load_default(size=13)
    except TypeError:                       # Pillow < 10.1: the fixed bitmap font
        font = ImageFont.load_default()
    probe = ImageDraw.Draw(image)
    line_h = max(probe.textbbox((0, 0), "Hg", font=font)[3], 10) + 4
    swatch = line_h - 4
    widths = [probe.textlength(t, font=font) for t in lines]
    legend_w = sum(swatch + 6 + probe.textlength(t, font=font) + 16 for _, t in legend)
    width = int(max(image.width, *widths, legend_w) + 12)
    band = line_h * (len(lines) + 1) + 10
    out = Image.new("RGB", (width, band + image.height), (255, 255, 255))
    out.paste(image, ((width - image.width) // 2, band))
    draw = ImageDraw.Draw(out)
    for i, text in enumerate(lines):
        draw.text((6, 4 + i * line_h), text, fill=(0, 0, 0), font=font)
    x, y = 6, 4 + len(lines) * line_h
    for colour, text in legend:
        draw.rectangle((x, y + 1, x + swatch, y + 1 + swatch), fill=colour, outline=(0, 0, 0))
        x += swatch + 6
        draw.text((x, y), text, fill=(0, 0, 0), font=font)
        x += int(probe.textlength(text, font=font)) + 16
    return out


def _picture(kernel: Kernel, track: np.ndarray, safe: np.ndarray, h: int, s: int,
             scale: int = 1) -> tuple[Image.Image, dict]:
    """`safe` (heading bin h, steering state s) drawn over the track, and what it shows."""
    rgb = np.empty(track.shape + (3,), dtype=np.uint8)
    rgb[:] = WALL
    rgb[track] = UNSAFE
    rgb[safe] = SAFE
    image = Image.fromarray(np.flipud(rgb))          # row 0 is the bottom of the map
    if scale > 1:
        image = image.resize((image.width * scale, image.height * scale), Image.NEAREST)
    # the heading, as an arrow in the top-left corner
    draw = ImageDraw.Draw(image)
    size = max(12, min(image.size) // 12)
    cx, cy = size + 4, size + 4
    th = h * kernel.params.heading_bin                 # map frame: the picture's axes
    tip = (cx + size * math.cos(th), cy - size * math.sin(th))
    draw.ellipse((cx - size - 2, cy - size - 2, cx + size + 2, cy + size + 2), fill=(255, 255, 255))
    draw.line((cx - size * math.cos(th), cy + size * math.sin(th)) + tip, fill=(200, 30, 30), width=3)
    for side in (2.6, -2.6):
        draw.line(tip + (tip[0] + 0.4 * size * math.cos(th + side), tip[1] - 0.4 * size * math.sin(th + side)),
                  fill=(200, 30, 30), width=3)
    info = {"heading_bin": h, "heading": round(th + kernel.map.origin[2], 6), "steering_state": s,
            "safe_cells": int(safe.sum()), "track_cells": int(track.sum())}
    return image, info


def log_rrd(kernel: Kernel, path: str, steering: float = 0.0, max_points: int = 2_000_000) -> dict:
    """The safe set of every heading to an .rrd file, two ways: one 3-D point cloud
    (`kernel/safe_set`: x, y in metres in the map frame, up = heading, one colour per
    heading, a full turn as tall as half the map), and one image per heading on the
    `heading_bin` timeline (`kernel/slice`: scrub it to leaf through the headings).
    A cloud of more than `max_points` keeps every k-th cell row and column (`stride`)."""
    import io

    import rerun as rr

    p = kernel.params
    track = kernel.track_mask()
    s = steering_state(steering, p) if p.steering else 0
    slices = [_plane(kernel, kernel.plane(h, 0, s), track) for h in range(p.headings)]   # racing: the lowest level
    total = int(sum(int(safe.sum()) for safe in slices))
    stride = max(1, math.ceil(math.sqrt(total / max_points)))
    grid = np.zeros_like(track)
    grid[::stride, ::stride] = True
    rows, cols = np.nonzero(track & grid)
    x, y = (cols + 0.5) * p.cell, (rows + 0.5) * p.cell     # map frame (before the origin's rotation)
    height = 0.5 * max(kernel.rows, kernel.cols) * p.cell
    rec = rr.RecordingStream("viable-kernel")
    rec.save(path)
    try:
        clouds, colours = [], []
        for h, safe in enumerate(slices):
            keep = safe[rows, cols]
            clouds.append(np.stack([x[keep], y[keep], np.full(int(keep.sum()), height * h / p.headings)], axis=1))
            rgb = (np.array(_hue(h / p.headings)) * 255).astype(np.uint8)
            colours.append(np.broadcast_to(rgb, (int(keep.sum()), 3)))
            image, _ = _picture(kernel, track, safe, h, s)
            png = io.BytesIO()
            image.save(png, format="PNG")
            rec.set_time("heading_bin", sequence=h)
            rec.log("kernel/slice", rr.EncodedImage(contents=png.getvalue(), media_type="image/png"))
        points = np.concatenate(clouds).astype(np.float32)
        rec.log("kernel/safe_set", rr.Points3D(points, colors=np.concatenate(colours), radii=0.4 * p.cell * stride),
                static=True)
        rec.log("kernel/track", rr.Points3D(np.stack([x, y, np.zeros_like(x)], axis=1).astype(np.float32),
                                            colors=[[90, 90, 90]], radii=0.2 * p.cell * stride), static=True)
        rec.flush(timeout_sec=30.0)
    finally:
        rec.disconnect()
    return {"rrd": path, "headings": p.headings, "safe_cells_all_headings": total, "points": int(len(points)),
            "stride": stride}


def _hue(f: float) -> tuple[float, float, float]:
    import colorsys

    return colorsys.hsv_to_rgb(f % 1.0, 0.85, 0.9)


def envelope_reaches(envelope: np.ndarray, s: np.ndarray, profile_s: np.ndarray, profile_v: np.ndarray,
                     length: float) -> float:
    """The share of centerline points (arc lengths `s`) where the envelope is at or above
    the raceline's profile there (interpolated round the lap, looked up at the level at
    or above it, as the kernel looks a speed up)."""
    wanted = np.interp(s, profile_s, profile_v, period=length)
    return float((envelope >= wanted - 1e-6).mean())


def envelope_png(kernel: Kernel, path: str) -> dict:
    """A racing kernel's speed envelope to a PNG: along the centerline (arc length), the
    highest speed at which the car there - facing along it, steering its curve - is a safe
    state, beside the raceline's speed profile (where the track has one) placed at the
    nearest centerline point; below, the track with the centerline coloured by the
    envelope.  Returns what it shows (the raceline's share inside the kernel among it)."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kernels.envelope import centerline_profile, raceline_coverage, speed_envelope
    from shared.atomic import write_atomic

    track = kernel.built_track()
    if track is None:
        raise ValueError("an older kernel file without its track")
    p = kernel.params
    envelope = speed_envelope(kernel, track)
    coverage = raceline_coverage(kernel, track)
    rows, cols = track.free.shape
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(10, 4 + 6 * rows / max(cols, 1)),
                                      gridspec_kw={"height_ratios": [1, 1.6]})
    s = track.arc[:-1]
    top.step(s, envelope, where="mid", color="tab:blue", lw=1.4, label="kernel: highest safe speed on the centerline")
    reaches = None
    if coverage["points"]:
        rs, rv = centerline_profile(track)
        top.plot(rs, rv, color="tab:red", lw=1.0, label="raceline speed profile (at the nearest centerline point)")
        reaches = envelope_reaches(envelope, s, rs, rv, track.length)
    top.set_xlim(0, track.length)
    top.set_ylim(0, p.top_speed * 1.1)
    top.set_yticks(p.speed_levels())
    top.set_xlabel("centerline arc length (m)")
    top.set_ylabel("speed (m/s)")
    top.grid(alpha=0.3)
    top.legend(loc="lower right", fontsize=8)
    inside = ""
    if coverage["points"]:
        inside = (f"; raceline inside the kernel: {100 * coverage['inside']:.1f} % of {coverage['points']} points, "
                  f"envelope at or above its profile on {100 * reaches:.1f} % of the centerline")
    top.set_title(f"{kernel.map.name}: speed envelope, levels {', '.join(f'{v:g}' for v in p.speed_levels())} m/s, "
                  f"{p.cells_per_m} cells/m, {p.headings} headings, {p.modes} modes{inside}", fontsize=9)
    ox, oy, _ = track.origin
    extent = (ox, ox + cols * track.resolution, oy, oy + rows * track.resolution)
    bottom.imshow(~track.free, origin="lower", extent=extent, cmap="Greys", vmin=0, vmax=1.6,
                  interpolation="nearest")
    dots = bottom.scatter(track.centerline[:, 0], track.centerline[:, 1], c=envelope, s=6, cmap="viridis",
                          vmin=0, vmax=p.top_speed)
    fig.colorbar(dots, ax=bottom, label="highest safe speed (m/s)", shrink=0.8)
    bottom.set_aspect("equal")
    bottom.set_xticks([])
    bottom.set_yticks([])
    fig.tight_layout()
    png = io.BytesIO()
    fig.savefig(png, format="png", dpi=110)
    plt.close(fig)
    write_atomic(path, lambda f: f.write(png.getvalue()))
    return {"envelope_mean_speed": round(float(envelope.mean()), 3),
            "envelope_reaches_profile": None if reaches is None else round(reaches, 4),
            "envelope_at_top_speed": round(float((envelope >= p.top_speed).mean()), 4),
            "raceline_inside": coverage.get("inside"), "raceline_points": coverage["points"],
            "raceline_inside_by_level": {k: v["inside"] for k, v in coverage.get("by_level", {}).items()}}
