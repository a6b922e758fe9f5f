"""The layout of the simulated world: :func:`generate_scene` and its steps.

Rolling terrain with its large-scale relief (:mod:`.terrain`), ground cover
patches, roads with markings and a zebra crossing, a gravel path, fields with
crop rows, a pond (flat, low texture), buildings with flat or gabled roofs,
annexes, rooftop units and chimneys (one flat roof left uniform, low
texture), trees (round and conical crowns), and
high-contrast checker markers on the ground and on flat roofs. Every random
draw comes from one ``numpy.random.Generator``, in a fixed order (the steps
below run in sequence), so a seed gives the same world (the large-scale
relief alone draws from a generator of its own). Lengths in metres,
coordinates in the CRS.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ..products.grid import Grid
from . import materials as M  # noqa: N812 - material constants read like enums
from .draw import (
    METAL_TINTS,
    TILE_TINTS,
    WALLS,
    Canvas,
    Occupancy,
    draw_box,
    draw_marker,
    draw_tree,
    fill,
    jitter_tint,
    left_normal,
    paving,
    poly_mask,
    poly_window,
    rect,
    rooftop_box,
    segment_rect,
    smooth_field,
    tree_tint,
)
from .objects import Building, Marker, Tree
from .params import SimParams
from .scene import Scene
from .terrain import make_terrain

Box = tuple[float, float, float, float]
#: A ground marker to paint: x, y, side (m), rotation (degrees).
GroundSpec = tuple[float, float, float, float]
#: A roof marker to paint: x, y, side (m), rotation (degrees), building id.
RoofSpec = tuple[float, float, float, float, int]


@dataclass
class _Layout:
    """What the steps share: parameters, the random generator, the rasters being drawn,
    the reserved ground, the grid's ``bounds`` and the ``inner`` box (markers' area)."""

    p: SimParams
    rng: np.random.Generator
    cv: Canvas
    occ: Occupancy
    bounds: Box
    inner: Box

    @property
    def area_ha(self) -> float:
        bx0, by0, bx1, by1 = self.bounds
        return (bx1 - bx0) * (by1 - by0) / 1e4

    @property
    def centre(self) -> tuple[float, float]:
        bx0, by0, bx1, by1 = self.bounds
        return 0.5 * (bx0 + bx1), 0.5 * (by0 + by1)

    def in_inner(self, x: float, y: float) -> bool:
        return self.inner[0] < x < self.inner[2] and self.inner[1] < y < self.inner[3]


def generate_scene(
    bounds: Box,
    cell: float,
    params: SimParams,
    rng: np.random.Generator,
    inner: Box | None = None,
    takeoff_xy: tuple[float, float] | None = None,
    crs: str | None = None,
) -> Scene:
    """Generate the world over ``bounds`` (xmin, ymin, xmax, ymax; CRS m) at ``cell`` metres.

    ``inner`` is the box where markers go (the area under the frames'
    centres; default the middle of ``bounds``); ``takeoff_xy`` a point kept
    clear of buildings and trees (the take-off pad, whose ground elevation
    becomes ``scene.takeoff[2]``).
    """
    p = params
    grid = _scene_grid(bounds, cell)
    bx0, by0, bx1, by1 = grid.bounds
    if inner is None:
        w, h = bx1 - bx0, by1 - by0
        inner = (bx0 + 0.25 * w, by0 + 0.25 * h, bx1 - 0.25 * w, by1 - 0.25 * h)
    if takeoff_xy is None:
        takeoff_xy = (inner[0], inner[1])
    seed = int(rng.integers(0, 2**31 - 1))

    # The relief draws from its own generator (seeded from the layout's first draw), so that
    # the rest of the world is the same with and without it.
    heights, terrain = make_terrain(grid, p, rng, inner, np.random.default_rng((seed, 24)))
    occ = Occupancy(grid)
    occ.add_disc(takeoff_xy[0], takeoff_xy[1], 6.0)
    cv = Canvas(grid, heights, _ground_cover(grid, seed), np.zeros(grid.shape, dtype=np.uint16),
                [np.zeros(M.OBJ_COLUMNS)])
    lay = _Layout(p, rng, cv, occ, grid.bounds, inner)

    road_angle = _roads(lay)
    _fields(lay, road_angle)
    _pond(lay)
    # Markers first (on the ground), so that buildings and trees keep clear of them.
    n_roof = p.markers // 2
    ground_specs: list[GroundSpec] = []
    for _ in range(p.markers - n_roof):
        _place_ground_marker(lay, ground_specs)
    buildings, flat_roofs, uniform_done = _buildings(lay, road_angle)
    if not uniform_done and flat_roofs:
        _uniform_roof(lay, flat_roofs)
    roof_specs, roof_spots = _roof_markers(lay, flat_roofs, n_roof)
    for _ in range(n_roof - len(roof_specs)):  # markers that found no roof go on the ground
        _place_ground_marker(lay, ground_specs)
    _rooftop_boxes(lay, buildings, roof_spots)
    trees = _trees(lay, seed)
    markers = _paint_markers(cv, ground_specs, roof_specs)

    az = math.radians(p.sun_azimuth_deg)
    el = math.radians(p.sun_elevation_deg)
    sun = np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])
    r, c = grid.cell_of(takeoff_xy[0], takeoff_xy[1])
    takeoff = (float(takeoff_xy[0]), float(takeoff_xy[1]), float(heights[r, c]))
    return Scene(
        grid=grid,
        crs=crs or p.crs,
        heights=heights,
        material=cv.material,
        obj=cv.obj,
        objtab=np.array(cv.objrows, dtype=np.float64),
        buildings=buildings,
        trees=trees,
        markers=markers,
        takeoff=takeoff,
        sun=sun,
        seed=seed,
        info={
            "road_angle_deg": road_angle,
            "uniform_roof": next((b.id for b in buildings if b.material == M.ROOF_UNIFORM), None),
        },
        far=terrain.pack(grid, seed + 1) if p.view_limit is not None else None,
        terrain=terrain,
    )


def _scene_grid(bounds: Box, cell: float) -> Grid:
    """The world's grid: west and north edges on whole metres, covering ``bounds``."""
    xmin, ymin, xmax, ymax = bounds
    x0 = math.floor(xmin)
    y1 = math.ceil(ymax)
    cols = int(math.ceil((xmax - x0) / cell))
    rows = int(math.ceil((y1 - ymin) / cell))
    return Grid(float(x0), float(y1), float(cell), rows, cols)


def _ground_cover(grid: Grid, seed: int) -> np.ndarray:
    """Material raster of the open ground: grass with meadow and bare-soil patches
    (smooth boundaries)."""
    patches = smooth_field(grid, 1.0, 60.0, 4.0, 0.55, seed + 1)
    material = np.full(grid.shape, M.GRASS, dtype=np.uint8)
    material[patches > 0.22] = M.MEADOW
    material[patches < -0.38] = M.SOIL
    return material


def _roads(lay: _Layout) -> float:
    """A main road through the scene and a crossing one (edge lines, centre dashes, a zebra
    crossing) and a gravel path; returns the main road's angle (degrees from east)."""
    rng, grid, material, occ = lay.rng, lay.cv.grid, lay.cv.material, lay.occ
    bx0, by0, bx1, by1 = lay.bounds
    cx_s, cy_s = lay.centre
    road_angle = float(rng.uniform(0, 180))
    span = 2.0 * math.hypot(bx1 - bx0, by1 - by0)

    def line_through(px: float, py: float, ang: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        d = np.array([math.cos(math.radians(ang)), math.sin(math.radians(ang))])
        c = np.array([px, py])
        return c - span * d, c + span * d, d

    main_c = (cx_s + rng.uniform(-0.15, 0.15) * (bx1 - bx0), cy_s + rng.uniform(-0.15, 0.15) * (by1 - by0))
    roads = []
    a0, a1, d_main = line_through(main_c[0], main_c[1], road_angle)
    roads.append((a0, a1, 3.5, True))
    cross_angle = road_angle + 90.0 + float(rng.uniform(-12, 12))
    off = rng.uniform(0.15, 0.3) * (bx1 - bx0) * (1 if rng.random() < 0.5 else -1)
    cross_c = (main_c[0] + off * d_main[0], main_c[1] + off * d_main[1])
    b0, b1, _d_cross = line_through(cross_c[0], cross_c[1], cross_angle)
    roads.append((b0, b1, 2.75, False))
    # Gravel path from somewhere on the main road into the fields (under the roads).
    g0 = np.array(main_c) - d_main * rng.uniform(0.2, 0.35) * (bx1 - bx0)
    g_ang = road_angle + float(rng.choice([-1, 1])) * rng.uniform(50, 80)
    g1 = g0 + span * np.array([math.cos(math.radians(g_ang)), math.sin(math.radians(g_ang))])
    fill(grid, material, segment_rect(g0, g1, 1.1), M.GRAVEL)
    occ.add_poly(segment_rect(g0, g1, 2.0))

    for q0, q1, hw, centre_line in roads:
        fill(grid, material, segment_rect(q0, q1, hw), M.ASPHALT)
        occ.add_poly(segment_rect(q0, q1, hw + 2.5))
        d = (q1 - q0) / np.linalg.norm(q1 - q0)
        n = np.array([-d[1], d[0]])
        for side in (-1, 1):  # edge lines
            e0, e1 = q0 + side * (hw - 0.3) * n, q1 + side * (hw - 0.3) * n
            fill(grid, material, segment_rect(e0, e1, 0.075), M.PAINT)
        if centre_line:  # dashes 3 m long every 9 m
            length = float(np.linalg.norm(q1 - q0))
            for s in np.arange(0.0, length, 9.0):
                fill(grid, material, segment_rect(q0 + s * d, q0 + (s + 3.0) * d, 0.07), M.PAINT)
    # Zebra crossing on the main road, beside the junction.
    crossing = np.array(cross_c) + d_main * 9.0 * (1 if rng.random() < 0.5 else -1)
    for k in range(-3, 4):
        cpt = crossing + left_normal(d_main) * (k * 1.0)
        fill(grid, material, rect(cpt[0], cpt[1], road_angle + 90.0, 0.25, 1.5), M.PAINT)
    return road_angle


def _fields(lay: _Layout, road_angle: float) -> None:
    """One to three fields (crop rows) near the scene corners, away from the village centre."""
    rng, cv, occ = lay.rng, lay.cv, lay.occ
    bx0, by0, bx1, by1 = lay.bounds
    cx_s, cy_s = lay.centre
    for _ in range(int(rng.integers(1, 4))):
        for _try in range(20):
            fx = rng.uniform(bx0, bx1)
            fy = rng.uniform(by0, by1)
            if math.hypot(fx - cx_s, fy - cy_s) < 0.3 * math.hypot(bx1 - bx0, by1 - by0):
                continue
            ang = road_angle + float(rng.choice([0.0, 90.0])) + rng.uniform(-5, 5)
            hu, hv = rng.uniform(15, 35), rng.uniform(12, 25)
            poly = rect(fx, fy, ang, hu, hv)
            if not occ.free(rect(fx, fy, ang, min(hu, 8), min(hv, 8))):
                continue
            oid = cv.new_obj(M.KIND_FIELD, fx, fy, ang, hu, hv)
            cv.objrows[oid][M.OBJ_PARAM] = rng.uniform(0.6, 0.9)
            cv.objrows[oid][M.OBJ_TINT : M.OBJ_TINT + 3] = jitter_tint(rng, 0.12)
            r0, r1, c0, c1, mask = poly_mask(cv.grid, poly)
            if mask is None:
                continue
            win = mask & np.isin(cv.material[r0:r1, c0:c1], M.GROUND_MATERIALS)
            cv.material[r0:r1, c0:c1][win] = M.FIELD
            cv.obj[r0:r1, c0:c1][win] = oid
            occ.add_poly(poly)
            break


def _pond(lay: _Layout) -> None:
    """A pond: flat water at the lowest ground of its outline (low texture), a soil rim."""
    rng, cv, occ = lay.rng, lay.cv, lay.occ
    bx0, by0, bx1, by1 = lay.bounds
    for _try in range(40):
        px = rng.uniform(bx0 + 15, bx1 - 15)
        py = rng.uniform(by0 + 15, by1 - 15)
        rad = rng.uniform(6, 12)
        k = np.arange(48)
        ang = 2 * math.pi * k / 48
        wob = 1.0 + 0.18 * np.sin(3 * ang + rng.uniform(0, 6)) + 0.1 * np.sin(5 * ang + rng.uniform(0, 6))
        poly = np.column_stack([px + rad * 1.4 * wob * np.cos(ang), py + rad * wob * np.sin(ang)])
        if not occ.free(poly):
            continue
        r0, r1, c0, c1, m = poly_mask(cv.grid, poly)
        if m is None:
            continue
        if m.sum() < 10:
            continue
        if lay.p.relief_m > 0 and float(np.ptp(cv.heights[r0:r1, c0:c1][m])) > 1.5:
            continue  # no pond on a slope (it would sit in a walled pit)
        level = float(cv.heights[r0:r1, c0:c1][m].min())
        oid = cv.new_obj(M.KIND_POND, px, py)
        cv.heights[r0:r1, c0:c1][m] = level
        cv.material[r0:r1, c0:c1][m] = M.WATER
        cv.obj[r0:r1, c0:c1][m] = oid
        occ.add_poly(poly)
        ring = (ndimage.binary_dilation(m, iterations=max(1, int(0.8 / cv.grid.cell))) & ~m)
        msub = cv.material[r0:r1, c0:c1]
        msub[ring & np.isin(msub, M.GROUND_MATERIALS)] = M.SOIL
        break


def _place_ground_marker(lay: _Layout, specs: list[GroundSpec]) -> None:
    """Reserve a spot for one ground marker on open ground, under the frames' centres
    (``inner``) if it can, else anywhere the frames see; appends it to ``specs``."""
    rng, p = lay.rng, lay.p
    bx0, by0, bx1, by1 = lay.bounds
    seen = (bx0 + p.margin_m, by0 + p.margin_m, bx1 - p.margin_m, by1 - p.margin_m)
    for attempt in range(400):
        box = lay.inner if attempt < 200 else seen
        mx = rng.uniform(box[0], box[2])
        my = rng.uniform(box[1], box[3])
        size = rng.uniform(*p.marker_size_m)
        ang = rng.uniform(0, 90)
        r, c = lay.cv.grid.cell_of(mx, my)
        if lay.cv.material[r, c] not in (M.GRASS, M.MEADOW, M.SOIL, M.PAVING, M.GRAVEL):
            continue
        if not lay.occ.free(rect(mx, my, ang, size / 2 + 1.5, size / 2 + 1.5)):
            continue
        lay.occ.add_disc(mx, my, size / 2 + 1.0)
        specs.append((mx, my, size, ang))
        return


def _buildings(lay: _Layout, road_angle: float) -> tuple[list[Building], list[Building], bool]:
    """Buildings (mostly along the roads), some with an annex; returns all the boxes drawn,
    the flat-roofed main buildings and whether one flat roof was made uniform."""
    rng, p, cv, occ = lay.rng, lay.p, lay.cv, lay.occ
    bx0, by0, bx1, by1 = lay.bounds
    buildings: list[Building] = []
    n_build = int(round(p.buildings_per_ha * lay.area_ha))
    hmin, hmax = p.building_heights
    uniform_done = False
    flat_roofs: list[Building] = []
    for _ in range(n_build):
        for _try in range(60):
            bx = rng.uniform(bx0, bx1)
            by = rng.uniform(by0, by1)
            if rng.random() < 0.8:
                ang = road_angle + float(rng.choice([0.0, 90.0])) + rng.normal(0, 3)
            else:
                ang = rng.uniform(0, 180)
            tall = rng.random() < 0.2
            hu = rng.uniform(5.0, 12.0) if not tall else rng.uniform(8.0, 14.0)
            hv = rng.uniform(3.5, min(7.0, hu))
            poly = rect(bx, by, ang, hu + 1.5, hv + 1.5)
            if not occ.free(poly):
                continue
            if tall:
                H = rng.uniform(max(hmin, 0.55 * hmax), hmax)
            else:
                H = hmin + (min(hmax, 12.0) - hmin) * rng.random() ** 1.3
            H = float(np.clip(H, hmin, hmax))
            gabled = H < 14.0 and rng.random() < 0.6 and hmin + 1.0 <= H
            r0, r1, c0, c1 = poly_window(cv.grid, rect(bx, by, ang, hu, hv))
            if r1 <= r0 or c1 <= c0:
                continue
            base = float(cv.heights[r0:r1, c0:c1].min())
            wall = tuple(float(v) for v in rng.choice(WALLS) * rng.uniform(0.92, 1.05))
            if gabled:
                pitch = math.radians(rng.uniform(25, 40))
                rise = min(math.tan(pitch) * hv, H - max(2.5, hmin - 1.0))
                rise = max(rise, 0.5)
                eave = H - rise
                mat_roof = M.ROOF_TILE if rng.random() < 0.75 else M.ROOF_METAL
                tint = rng.choice(TILE_TINTS) if mat_roof == M.ROOF_TILE else rng.choice(METAL_TINTS)
                tint = tuple(float(v) for v in tint * rng.uniform(0.9, 1.1))
                roof = "gabled"
            else:
                eave = H
                if not uniform_done and lay.in_inner(bx, by) and hu > 6 and hv > 4.5:
                    mat_roof = M.ROOF_UNIFORM
                    uniform_done = True
                else:
                    mat_roof = M.ROOF_FLAT
                tint = tuple(float(v) for v in jitter_tint(rng, 0.04) * rng.uniform(0.85, 1.15))
                roof = "flat"
            oid = cv.new_obj(M.KIND_BUILDING, bx, by, ang, hu, hv)
            b = Building(oid, "building", bx, by, ang, hu, hv, base, eave, H, roof, mat_roof,
                         tint, wall)
            annex = _annex(lay, b, wall)
            for bb in (annex, b):
                if bb is None:
                    continue
                occ.add_poly(bb.corners(1.5))
                paving(cv, bb)
                draw_box(cv, bb)
                buildings.append(bb)
            if roof == "flat":
                flat_roofs.append(b)
            break
    return buildings, flat_roofs, uniform_done


def _annex(lay: _Layout, b: Building, wall: tuple[float, ...]) -> Building | None:
    """Sometimes a lower flat box against one long side of ``b`` (None if not, or no room)."""
    rng = lay.rng
    if not (rng.random() < 0.3 and b.eave > 4.5):
        return None
    side = float(rng.choice([-1.0, 1.0]))
    ahu = b.half_u * rng.uniform(0.35, 0.6)
    ahv = rng.uniform(1.5, 3.0)
    u_ax, v_ax = b.axes
    off_u = rng.uniform(-(b.half_u - ahu), b.half_u - ahu)
    acx, acy = np.array([b.cx, b.cy]) + off_u * u_ax + side * (b.half_v + ahv - 0.05) * v_ax
    if not lay.occ.free(rect(acx, acy, b.angle_deg, ahu + 1.5, ahv + 1.5)):
        return None
    ah = float(min(b.eave - 1.5, rng.uniform(2.8, 4.0)))
    aid = lay.cv.new_obj(M.KIND_BUILDING, float(acx), float(acy), b.angle_deg, ahu, ahv)
    return Building(aid, "annex", float(acx), float(acy), b.angle_deg, ahu, ahv, b.base_z,
                    ah, ah, "flat", M.ROOF_FLAT, tuple(float(v) for v in jitter_tint(rng, 0.04)), wall, b.id)


def _uniform_roof(lay: _Layout, flat_roofs: list[Building]) -> None:
    """One flat roof is left uniform (low texture): when no building qualified while
    placing, the largest flat roof, preferably under the flight, becomes it."""
    cv = lay.cv

    def score(b: Building) -> tuple[bool, float]:
        return (lay.in_inner(b.cx, b.cy), b.half_u * b.half_v)

    b = max(flat_roofs, key=score)
    r0, r1, c0, c1 = poly_window(cv.grid, b.corners())
    sel = (cv.obj[r0:r1, c0:c1] == b.id) & (cv.material[r0:r1, c0:c1] == M.ROOF_FLAT)
    cv.material[r0:r1, c0:c1][sel] = M.ROOF_UNIFORM
    b.material = M.ROOF_UNIFORM


def _roof_markers(
    lay: _Layout, flat_roofs: list[Building], n_roof: int
) -> tuple[list[RoofSpec], dict[int, list[tuple[float, float, float]]]]:
    """Spots for up to ``n_roof`` markers on flat roofs (those inside the flight area first);
    returns them and, per building id, the spots taken (x, y, size)."""
    rng, p = lay.rng, lay.p
    spots_of: dict[int, list[tuple[float, float, float]]] = {}
    candidates = [b for b in flat_roofs if lay.in_inner(b.cx, b.cy)]
    candidates += [b for b in flat_roofs if b not in candidates]
    roof_specs: list[RoofSpec] = []
    for i in range(n_roof):
        if not candidates:
            break
        b = candidates[i % len(candidates)]
        size = float(min(rng.uniform(*p.marker_size_m), b.half_v))
        for _try in range(50):
            lu = rng.uniform(-(b.half_u - size - 0.8), b.half_u - size - 0.8)
            lv = rng.uniform(-(b.half_v - size - 0.8), b.half_v - size - 0.8)
            u_ax, v_ax = b.axes
            mx, my = np.array([b.cx, b.cy]) + lu * u_ax + lv * v_ax
            spots = spots_of.setdefault(b.id, [])
            if any(math.hypot(mx - sx, my - sy) < size + ss + 1.0 for sx, sy, ss in spots):
                continue
            spots.append((float(mx), float(my), size))
            roof_specs.append((float(mx), float(my), size, b.angle_deg + rng.uniform(0, 90), b.id))
            break
    return roof_specs, spots_of


def _rooftop_boxes(lay: _Layout, buildings: list[Building],
                   spots_of: dict[int, list[tuple[float, float, float]]]) -> None:
    """Rooftop units on textured flat roofs and chimneys on gabled ones, clear of the markers."""
    rng = lay.rng
    for b in list(buildings):
        if b.kind != "building":
            continue
        spots = spots_of.get(b.id, [])
        if b.roof == "flat" and b.material == M.ROOF_FLAT:
            for _ in range(int(rng.integers(0, 4))):
                rooftop_box(lay.cv, buildings, b, rng, spots, "unit")
        elif b.roof == "gabled" and rng.random() < 0.6:
            rooftop_box(lay.cv, buildings, b, rng, spots, "chimney")


def _trees(lay: _Layout, seed: int) -> list[Tree]:
    """Trees in groves and scattered ones, on open ground away from everything reserved."""
    rng, p, cv, occ = lay.rng, lay.p, lay.cv, lay.occ
    bx0, by0, bx1, by1 = lay.bounds
    trees: list[Tree] = []
    dist = occ.distance()
    n_trees = int(round(p.trees_per_ha * lay.area_ha))
    groves = [(rng.uniform(bx0, bx1), rng.uniform(by0, by1)) for _ in range(max(1, n_trees // 25))]
    for t in range(n_trees):
        for _try in range(30):
            if rng.random() < 0.6:
                gx, gy = groves[int(rng.integers(len(groves)))]
                tx, ty = gx + rng.normal(0, 9), gy + rng.normal(0, 9)
            else:
                tx, ty = rng.uniform(bx0, bx1), rng.uniform(by0, by1)
            if not (bx0 + 1 < tx < bx1 - 1 and by0 + 1 < ty < by1 - 1):
                continue
            radius = rng.uniform(1.5, 4.2)
            orr, occ_c = occ.index(tx, ty)
            if dist[orr, occ_c] < radius * 0.8 + 0.5:
                continue
            r, c = cv.grid.cell_of(tx, ty)
            if cv.material[r, c] not in M.GROUND_MATERIALS:
                continue
            ground = float(cv.heights[r, c])
            conical = rng.random() < 0.3
            top = ground + (rng.uniform(6.0, 16.0) if conical else rng.uniform(4.5, 13.0))
            oid = cv.new_obj(M.KIND_TREE, tx, ty, 0.0, radius, radius)
            cv.objrows[oid][M.OBJ_TINT : M.OBJ_TINT + 3] = tree_tint(rng)
            tree = Tree(oid, tx, ty, radius, ground, top, conical)
            draw_tree(cv, tree, seed + 7 * t)
            trees.append(tree)
            occ.add_disc(tx, ty, radius * 0.7)
            dr = int(math.ceil(radius * 1.2 / occ.res)) + 1
            sl = (slice(max(0, orr - dr), orr + dr + 1), slice(max(0, occ_c - dr), occ_c + dr + 1))
            dist[sl] = np.minimum(
                dist[sl],
                np.hypot(
                    (np.arange(sl[0].start, min(occ.rows, sl[0].stop))[:, None] - orr) * occ.res,
                    (np.arange(sl[1].start, min(occ.cols, sl[1].stop))[None, :] - occ_c) * occ.res,
                ) - radius * 0.7,
            )
            break
    return trees


def _paint_markers(cv: Canvas, ground: list[GroundSpec], roof: list[RoofSpec]) -> list[Marker]:
    """Paint the markers (ground ones first, ids GCP01...) and read their elevations."""
    markers: list[Marker] = []
    idx = 1
    for mx, my, size, ang in ground:
        z = draw_marker(cv, mx, my, size, ang)
        markers.append(Marker(f"GCP{idx:02d}", float(mx), float(my), z, float(size), float(ang), "ground"))
        idx += 1
    for mx, my, size, ang, bid in roof:
        z = draw_marker(cv, mx, my, size, ang)
        markers.append(Marker(f"GCP{idx:02d}", mx, my, z, size, float(ang), "roof", bid))
        idx += 1
    return markers
