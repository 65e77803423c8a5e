"""MJCF geometry as rerun shapes, series colours and the controller paths of Fig. 4 (centre/right).

Geometry mapping (``geom_shapes``): box -> Boxes3D; capsule -> Capsules3D (shifted by −half_length,
rerun's capsule runs from the origin along +z); cylinder -> Cylinders3D; sphere/ellipsoid -> Ellipsoids3D;
plane -> thin Boxes3D tiles (``plane_tiles``) whose top faces are the plane, with a grid of lines on it
(``floor_grid``); mesh -> Mesh3D. Height fields and SDF geoms are skipped.
"""

from __future__ import annotations

import colorsys
import math
from typing import Any

import numpy as np
import rerun as rr


APPLICATION_ID = "npgpe"
# Half extent (m) of the box drawn for an infinite MuJoCo plane (the crawler's floor). The
# README's 30 000-step crawler run ends 100 m from the origin (0.2 s per step); at the
# empirical optimum of 0.39 m/s a crawler needs 128 000 steps to leave a 10 km half extent.
PLANE_HALF_EXTENT = 10_000.0
PLANE_THICKNESS = 0.01  # thickness (m) of the boxes that stand for a plane
# Widest tile (m) of a drawn plane. The web viewer (WebGL: wgpu's GL backend, here Chromium's
# SwiftShader) misplaces the depth of a wide box seen from a frame that moves and turns (the 3D view
# rides on the crawler's pitching torso): the box's top face hides what stands on it up to a height
# growing with the box's width. Measured there, eye 0.9 m from a body 4.7 m out and pitched by
# 0.08 rad (the crawler's last pose in a 2000-step run): a 20 km box hid more than 8 cm, a 4 km box
# 4 cm, a 1 km box 1 cm; 400 m boxes hid nothing of a 1 cm ruler (nor of a 5 cm one with the eye 5 times
# as far). The native viewer (Vulkan) draws all of them right. 10 km half extents -> 50 x 50 tiles.
PLANE_TILE = 400.0
# The grid drawn on a plane, so that a replay shows the robot moving over it: lines every
# GRID_SPACING m out to GRID_HALF_EXTENT m from the origin (the README's crawler run ends 100 m out).
GRID_SPACING = 1.0
GRID_HALF_EXTENT = 200.0

_GEOM_KINDS = {
    0: "plane",
    1: "hfield",
    2: "sphere",
    3: "capsule",
    4: "ellipsoid",
    5: "cylinder",
    6: "box",
    7: "mesh",
    8: "sdf",
}


def clean_name(name: str) -> str:
    return str(name).replace("/", "_").replace(" ", "_")


def body_name(model: Any, body_id: int) -> str:
    name = model.body(body_id).name
    if body_id == 0:
        return "world"
    return clean_name(name) if name else f"body_{body_id}"


def geom_name(model: Any, geom_id: int) -> str:
    name = model.geom(geom_id).name
    return clean_name(name) if name else f"geom_{geom_id}"


def plane_half_extents(size: np.ndarray) -> tuple[float, float]:
    """Half extents (m) of a plane geom of MuJoCo ``size``: its own, or PLANE_HALF_EXTENT where it is
    infinite (MuJoCo's size 0)."""
    return tuple(float(h) if h > 0 else PLANE_HALF_EXTENT for h in size[:2])


def plane_tiles(hx: float, hy: float) -> tuple[np.ndarray, np.ndarray]:
    """Centres and half sizes, each (n, 3), of the thin boxes that draw a plane of half extents
    ``hx``, ``hy``: a grid of equal tiles at most PLANE_TILE wide (why: PLANE_TILE), top faces at z = 0."""
    t = PLANE_THICKNESS / 2
    nx, ny = (max(1, math.ceil(2 * h / PLANE_TILE)) for h in (hx, hy))
    x = (np.arange(nx) + 0.5) * (2 * hx / nx) - hx
    y = (np.arange(ny) + 0.5) * (2 * hy / ny) - hy
    gx, gy = np.meshgrid(x, y, indexing="ij")
    centers = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, -t)], axis=1)
    return centers, np.tile([hx / nx, hy / ny, t], (gx.size, 1))


def _drawn_as(model: Any, g: int, kind: str, size: np.ndarray) -> tuple[str | None, dict[str, Any]]:
    """The rerun archetype that draws geom ``g`` of ``kind`` and ``size`` (``None`` if it is not drawn) and its
    keyword values (see the module's docstring)."""
    if kind == "box":
        return "Boxes3D", {"half_sizes": size.copy()}
    if kind == "plane":
        centers, half_sizes = plane_tiles(*plane_half_extents(size))
        return "Boxes3D", {"half_sizes": half_sizes, "centers": centers}
    if kind == "capsule":
        return "Capsules3D", {
            "radii": float(size[0]),
            "lengths": float(2 * size[1]),
            "translations": np.array([0.0, 0.0, -size[1]]),
        }
    if kind == "cylinder":
        return "Cylinders3D", {
            "radii": float(size[0]),
            "lengths": float(2 * size[1]),
        }
    if kind == "sphere":
        return "Ellipsoids3D", {"half_sizes": np.full(3, size[0])}
    if kind == "ellipsoid":
        return "Ellipsoids3D", {"half_sizes": size.copy()}
    if kind == "mesh":
        mesh = int(model.geom_dataid[g])
        va, vn = int(model.mesh_vertadr[mesh]), int(model.mesh_vertnum[mesh])
        fa, fn = int(model.mesh_faceadr[mesh]), int(model.mesh_facenum[mesh])
        return "Mesh3D", {
            "vertex_positions": np.array(model.mesh_vert[va : va + vn]),
            "triangle_indices": np.array(model.mesh_face[fa : fa + fn]),
        }
    return None, {}


def geom_shapes(model: Any) -> list[dict]:
    """Describe every geom of ``model`` as it is drawn in the recording.

    Returns one dict per geom (in geom id order) with keys ``id``, ``name``, ``type``
    (``"box"``, ``"capsule"``, ``"cylinder"``, ``"sphere"``, ``"ellipsoid"``,
    ``"plane"``, ``"mesh"``, ``"hfield"``, ``"sdf"``), ``size`` (MuJoCo's 3 size
    numbers), ``body`` (body name, ``"world"`` for body 0), ``body_id``, ``pos``
    (3,) and ``quat`` (4, wxyz) - the geom pose in its body frame -, ``rgba`` (4,),
    ``archetype`` (name of the rerun archetype used, or ``None`` if not drawn) and
    ``params``: the keyword values given to that archetype (e.g. ``half_sizes``; a plane's
    ``half_sizes`` and ``centers`` are (n, 3), one row per tile).
    """
    shapes: list[dict] = []
    for g in range(model.ngeom):
        kind = _GEOM_KINDS.get(int(model.geom_type[g]), "unknown")
        size = np.array(model.geom_size[g], dtype=float)
        mat = int(model.geom_matid[g])
        rgba = np.array(model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[g], dtype=float)
        body_id = int(model.geom_bodyid[g])
        archetype, params = _drawn_as(model, g, kind, size)
        shapes.append(
            {
                "id": g,
                "name": geom_name(model, g),
                "type": kind,
                "size": size,
                "body": body_name(model, body_id),
                "body_id": body_id,
                "pos": np.array(model.geom_pos[g], dtype=float),
                "quat": np.array(model.geom_quat[g], dtype=float),
                "rgba": rgba,
                "archetype": archetype,
                "params": params,
            }
        )
    return shapes


def floor_grid(shape: dict) -> Any:
    """Grid lines on a plane geom's top face (LineStrips3D, in the geom's frame), a shade darker than the
    plane: every GRID_SPACING m within GRID_HALF_EXTENT m, or the plane's own extent if smaller."""
    hx, hy = (min(h, GRID_HALF_EXTENT) for h in plane_half_extents(shape["size"]))
    xs = np.arange(-np.floor(hx / GRID_SPACING), np.floor(hx / GRID_SPACING) + 1) * GRID_SPACING
    ys = np.arange(-np.floor(hy / GRID_SPACING), np.floor(hy / GRID_SPACING) + 1) * GRID_SPACING
    z = 1e-3  # just above the face, so that the lines are not hidden in it
    strips = [[[x, -hy, z], [x, hy, z]] for x in xs] + [[[-hx, y, z], [hx, y, z]] for y in ys]
    color = np.clip(np.round(shape["rgba"][:3] * 255 * 0.7), 0, 255).astype(np.uint8)
    return rr.LineStrips3D(np.array(strips), colors=[color], radii=[0.01])  # 1 cm: a line, not a band


def shape_archetype(shape: dict) -> Any:
    color = np.clip(np.round(shape["rgba"] * 255), 0, 255).astype(np.uint8)
    p = shape["params"]
    solid = rr.components.FillMode.Solid
    arch = shape["archetype"]
    if arch == "Boxes3D":
        return rr.Boxes3D(
            half_sizes=np.atleast_2d(p["half_sizes"]),
            centers=np.atleast_2d(p.get("centers", np.zeros(3))),
            colors=[color],
            fill_mode=solid,
        )
    if arch == "Capsules3D":
        return rr.Capsules3D(
            lengths=[p["lengths"]],
            radii=[p["radii"]],
            translations=[p["translations"]],
            colors=[color],
            fill_mode=solid,
        )
    if arch == "Cylinders3D":
        return rr.Cylinders3D(
            lengths=[p["lengths"]], radii=[p["radii"]], colors=[color], fill_mode=solid
        )
    if arch == "Ellipsoids3D":
        return rr.Ellipsoids3D(half_sizes=[p["half_sizes"]], colors=[color], fill_mode=solid)
    if arch == "Mesh3D":
        return rr.Mesh3D(
            vertex_positions=p["vertex_positions"],
            triangle_indices=p["triangle_indices"],
            albedo_factor=color,
        )
    raise ValueError(f"no rerun shape for {shape['type']}")


def series_colors(k: int) -> np.ndarray:
    """``k`` distinct RGB colours (uint8, shape (k, 3)) for the series of one entity.

    Rerun gives every series of one entity the same default colour, so the series of a
    multi-series entity are coloured explicitly: hues spread evenly around the circle.
    """
    hues = (np.arange(k) / max(k, 1) + 0.6) % 1.0
    rgb = [colorsys.hsv_to_rgb(h, 0.65, 0.95) for h in hues]
    return np.round(np.array(rgb, dtype=float).reshape(k, 3) * 255).astype(np.uint8)


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    return np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)


def controller_paths(mean_params: np.ndarray, param_shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Gains and normalised weights of controller means (paper Fig. 4, centre/right).

    ``mean_params`` has shape ``(..., m*n)`` (row-major ``w``); returns ``gain`` of shape
    ``(..., m)`` with ``gain_i = ||w_i||`` and ``weight`` of shape ``(..., m, n)`` with
    ``weight_ij = w_ij / gain_i`` (0 where ``gain_i == 0``).
    """
    m, n = param_shape
    w = np.asarray(mean_params, dtype=float).reshape(*np.shape(mean_params)[:-1], m, n)
    gain = np.linalg.norm(w, axis=-1)
    safe = np.where(gain > 0, gain, 1.0)
    weight = np.where(gain[..., None] > 0, w / safe[..., None], 0.0)
    return gain, weight

