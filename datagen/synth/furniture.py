"""Furniture of the ``indoor`` preset, built from parts the way real pieces are (object frame and
part tuples as in :mod:`datagen.synth.shapes`: ``u``, ``v`` the footprint, ``z`` up, base at
z = 0, the front faces +v).

- bed: a frame on legs or a divan base, a mattress, a duvet hanging over its sides, pillows, a
  headboard (0.9-1.6 m) and, on half of them, a footboard;
- dresser: a chest of drawers (0.7-1.0 m) with, on three of four, a framed mirror standing on its
  back edge (mirror glass is specular: a structured-light sensor measures nothing there);
- night stand: a small chest with one or two drawers, on legs or a plinth;
- lamp: a floor lamp (a disc base, a pole of 1-1.5 cm radius, a shade at 1.3-1.9 m) or a table
  lamp (a base, a body or stem, a shade) standing on night stands, dressers, tables and desks;
- chair: four legs, a seat and a back of posts and a panel, a third with arms; a fifth are office
  chairs (a five-star base on a column);
- table: a dining table (0.72-0.78 m) or a coffee table (0.35-0.5 m), a top on four legs;
- desk: a top on two side panels and a modesty panel;
- sofa: feet, a seat base with cushions, a back and two arms;
- monitor: a base plate, a neck and a screen (specular) on tables and desks;
- bookcase: the shelf of :mod:`datagen.synth.shapes` (sides, boards, books);
- ottoman: an upholstered block on short feet.

Clutter (never annotated): rugs, pictures on the walls, potted plants, boxes and baskets on the
floor, books and cups on tables. The GT box of a piece is the bounding box of its whole mesh
(headboard, mirror, shade and base included), as indoor datasets draw them.
"""

from __future__ import annotations

import numpy as np

from datagen.synth.shapes import (
    CARDBOARD,
    FABRICS,
    METALS,
    PAINTS,
    WOODS,
    CategorySpec,
    Part,
    Support,
    _part,
    _pick,
    _shelf,
    cone,
    cuboid,
)

Rng = np.random.Generator

DARK_WOODS = [(0.16, 0.11, 0.07), (0.22, 0.15, 0.10), (0.09, 0.08, 0.08)]
LEATHERS = [(0.07, 0.06, 0.06), (0.30, 0.18, 0.10), (0.45, 0.40, 0.36)]
SHEETS = [(0.92, 0.92, 0.90), (0.70, 0.78, 0.88), (0.85, 0.80, 0.70), (0.55, 0.60, 0.66)]
SHADES = [(0.95, 0.92, 0.82), (0.90, 0.90, 0.90), (0.85, 0.70, 0.50), (0.20, 0.20, 0.22)]
MIRROR = np.array([0.55, 0.60, 0.64])
SCREEN = np.array([0.04, 0.05, 0.08])


def _specular(geom: tuple[np.ndarray, np.ndarray], albedo: np.ndarray) -> Part:
    return geom[0], geom[1], np.asarray(albedo, dtype=np.float32), False, True


def _wood(rng: Rng, p_dark: float = 0.3) -> np.ndarray:
    return _pick(rng, DARK_WOODS if rng.random() < p_dark else WOODS + PAINTS[:1])


def _legs(parts: list[Part], su: float, sv: float, z1: float, leg: float, inset: float, col: np.ndarray,
          z0: float = 0.0) -> None:
    """Four square legs of side ``leg`` (m) under the corners of a su x sv footprint, ``inset`` in."""
    for a in (-1, 1):
        for b in (-1, 1):
            cu, cv = a * (su / 2 - inset - leg / 2), b * (sv / 2 - inset - leg / 2)
            parts.append(_part(cuboid(cu - leg / 2, cu + leg / 2, cv - leg / 2, cv + leg / 2, z0, z1), col))


def _drawers(parts: list[Part], u0: float, u1: float, z0: float, z1: float, v_face: float, rows: int, cols: int,
             col: np.ndarray, rng: Rng) -> None:
    """Drawer fronts 1.5 cm proud of the face at v = v_face, with knobs."""
    knob = np.array(_pick(rng, METALS))
    us = np.linspace(u0, u1, cols + 1)
    zs = np.linspace(z0, z1, rows + 1)
    for i in range(cols):
        for j in range(rows):
            a, b, c, d = us[i] + 0.006, us[i + 1] - 0.006, zs[j] + 0.006, zs[j + 1] - 0.006
            parts.append(_part(cuboid(a, b, v_face, v_face + 0.015, c, d), col * 1.04))
            ku, kz = 0.5 * (a + b), 0.5 * (c + d)
            parts.append(_part(cuboid(ku - 0.012, ku + 0.012, v_face + 0.015, v_face + 0.035, kz - 0.012, kz + 0.012),
                               knob))


def _bed(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    frame = _wood(rng)
    sheet = _pick(rng, SHEETS)
    duvet = _pick(rng, SHEETS + FABRICS)
    head_t = float(rng.uniform(0.04, 0.09))
    mattress_top = float(min(rng.uniform(0.45, 0.65), sz - 0.25))
    base_top = mattress_top - float(rng.uniform(0.18, 0.26))
    v0 = -sv / 2 + head_t
    parts: list[Part] = []
    if rng.random() < 0.5:  # a frame on legs: the floor is seen under it
        leg_h = min(0.15, 0.5 * base_top)
        parts.append(_part(cuboid(-su / 2, su / 2, v0, sv / 2, leg_h, base_top), frame))
        _legs(parts, su, sv - head_t, leg_h, 0.06, 0.02, frame * 0.8)
    else:  # a divan base down to the floor
        parts.append(_part(cuboid(-su / 2 + 0.01, su / 2 - 0.01, v0, sv / 2 - 0.01, 0.0, base_top), duvet * 0.85))
    parts.append(_part(cuboid(-su / 2 + 0.02, su / 2 - 0.02, v0 + 0.01, sv / 2 - 0.03, base_top, mattress_top), sheet))
    # The duvet covers the foot two thirds and hangs over the sides.
    hang = float(rng.uniform(0.08, 0.2))
    dv0 = v0 + float(rng.uniform(0.3, 0.55)) * (sv - head_t)
    parts.append(_part(cuboid(-su / 2, su / 2, dv0, sv / 2 - 0.01, mattress_top, mattress_top + 0.04), duvet))
    for side in (-1, 1):
        u = side * su / 2
        parts.append(_part(cuboid(min(u, u + side * 0.015), max(u, u + side * 0.015), dv0, sv / 2 - 0.01,
                                  mattress_top - hang, mattress_top + 0.04), duvet * 0.95))
    n_pillows = 2 if su > 1.25 else 1
    edges = np.linspace(-su / 2 + 0.06, su / 2 - 0.06, n_pillows + 1)
    for k in range(n_pillows):
        parts.append(_part(cuboid(edges[k] + 0.03, edges[k + 1] - 0.03, v0 + 0.04, v0 + 0.04 + min(0.45, 0.22 * sv),
                                  mattress_top, mattress_top + float(rng.uniform(0.1, 0.16))), sheet * 1.03))
    # Headboard: a panel, sometimes with posts.
    parts.append(_part(cuboid(-su / 2, su / 2, -sv / 2, v0, 0.0, sz), frame * 0.92))
    if rng.random() < 0.5:
        foot_h = mattress_top + float(rng.uniform(-0.05, 0.25))
        parts.append(_part(cuboid(-su / 2, su / 2, sv / 2 - 0.05, sv / 2, 0.0, foot_h), frame * 0.92))
    return parts, []


def _dresser(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    col = _wood(rng, 0.35)
    body_h = float(rng.uniform(0.72, 1.0))
    plinth = float(rng.uniform(0.04, 0.1))
    face = sv / 2 - 0.015
    parts = [
        _part(cuboid(-su / 2, su / 2, -sv / 2, face, plinth, body_h - 0.025), col),
        _part(cuboid(-su / 2 - 0.01, su / 2 + 0.01, -sv / 2, sv / 2 + 0.01, body_h - 0.025, body_h), col * 0.95),
        _part(cuboid(-su / 2 + 0.03, su / 2 - 0.03, -sv / 2 + 0.02, face - 0.02, 0.0, plinth), col * 0.6),
    ]
    cols = 2 if su > 1.0 and rng.random() < 0.7 else 1
    _drawers(parts, -su / 2 + 0.02, su / 2 - 0.02, plinth + 0.02, body_h - 0.04, face, int(rng.integers(3, 6)),
             cols, col, rng)
    top_v0 = -sv / 2 + 0.02
    if rng.random() < 0.75 and sz > body_h + 0.4:
        # A framed mirror standing on the back edge of the top.
        mw = float(rng.uniform(0.55, 0.95)) * su
        mt = 0.04
        parts.append(_part(cuboid(-mw / 2, mw / 2, -sv / 2, -sv / 2 + mt, body_h, sz), col * 0.9))
        parts.append(_specular(cuboid(-mw / 2 + 0.05, mw / 2 - 0.05, -sv / 2 + mt, -sv / 2 + mt + 0.004,
                                      body_h + 0.06, sz - 0.06), MIRROR))
        top_v0 = -sv / 2 + mt + 0.02
    return parts, [Support(body_h, (-su / 2 + 0.03, su / 2 - 0.03, top_v0, sv / 2 - 0.03), np.inf)]


def _night_stand(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    col = _wood(rng, 0.35)
    top_t = 0.025
    parts = [_part(cuboid(-su / 2, su / 2, -sv / 2, sv / 2, sz - top_t, sz), col * 0.95)]
    face = sv / 2 - 0.015
    if rng.random() < 0.4:  # on legs
        body_z0 = float(rng.uniform(0.12, 0.22)) * sz
        _legs(parts, su, sv, body_z0, 0.035, 0.015, col * 0.8)
    else:
        body_z0 = 0.0
    parts.append(_part(cuboid(-su / 2 + 0.005, su / 2 - 0.005, -sv / 2, face, body_z0, sz - top_t), col))
    n = int(rng.integers(1, 3))
    if rng.random() < 0.3:  # an open shelf under the drawer
        mid = body_z0 + 0.5 * (sz - top_t - body_z0)
        _drawers(parts, -su / 2 + 0.02, su / 2 - 0.02, mid, sz - top_t - 0.02, face, 1, 1, col, rng)
    else:
        _drawers(parts, -su / 2 + 0.02, su / 2 - 0.02, body_z0 + 0.02, sz - top_t - 0.02, face, n, 1, col, rng)
    return parts, [Support(sz, (-su / 2 + 0.02, su / 2 - 0.02, -sv / 2 + 0.02, sv / 2 - 0.02), np.inf)]


def _floor_lamp(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    metal = _pick(rng, METALS)
    shade = _pick(rng, SHADES)
    r = min(su, sv) / 2
    pole_r = float(rng.uniform(0.01, 0.015))
    base_r = float(rng.uniform(0.5, 0.8)) * r
    shade_h = float(rng.uniform(0.22, 0.4))
    parts = [
        _part(cone(0, 0, base_r, 0.9 * base_r, 0, 0.03), metal),
        _part(cone(0, 0, pole_r, pole_r, 0.03, sz - 0.5 * shade_h), metal),
        _part(cone(0, 0, r, float(rng.uniform(0.55, 0.9)) * r, sz - shade_h, sz), shade),
    ]
    return parts, []


def _table_lamp(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    body = _pick(rng, METALS + PAINTS + [(0.9, 0.88, 0.82)])
    shade = _pick(rng, SHADES)
    r = min(su, sv) / 2
    shade_h = float(rng.uniform(0.35, 0.5)) * sz
    parts = [_part(cone(0, 0, 0.55 * r, 0.5 * r, 0, 0.02), body)]
    if rng.random() < 0.5:  # a ceramic body
        parts.append(_part(cone(0, 0, 0.3 * r, 0.4 * r, 0.02, sz - shade_h + 0.02), body))
    else:  # a thin stem
        parts.append(_part(cone(0, 0, 0.008, 0.008, 0.02, sz - 0.3 * shade_h), METALS[0]))
    parts.append(_part(cone(0, 0, r, float(rng.uniform(0.6, 0.9)) * r, sz - shade_h, sz), shade))
    return parts, []


def _chair(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    if rng.random() < 0.2:
        return _office_chair(su, sv, sz, rng)
    col = _wood(rng, 0.4) if rng.random() < 0.8 else _pick(rng, METALS[1:2])
    cushion = _pick(rng, FABRICS + LEATHERS)
    seat_z = float(rng.uniform(0.42, 0.5))
    seat_t = 0.05
    leg = float(rng.uniform(0.03, 0.045))
    back_t = 0.04
    parts = [_part(cuboid(-su / 2, su / 2, -sv / 2, sv / 2, seat_z - seat_t, seat_z), cushion)]
    _legs(parts, su, sv, seat_z - seat_t, leg, 0.01, col)
    for a in (-1, 1):
        cu = a * (su / 2 - leg / 2 - 0.01)
        parts.append(_part(cuboid(cu - leg / 2, cu + leg / 2, -sv / 2, -sv / 2 + back_t, seat_z, sz), col))
    panel_z0 = seat_z + float(rng.uniform(0.15, 0.5)) * (sz - seat_z)
    parts.append(_part(cuboid(-su / 2 + 0.01, su / 2 - 0.01, -sv / 2, -sv / 2 + back_t, panel_z0, sz), cushion * 0.95))
    if rng.random() < 0.3:  # arms
        arm_z = seat_z + float(rng.uniform(0.18, 0.25))
        for a in (-1, 1):
            u = a * (su / 2 - 0.025)
            parts.append(_part(cuboid(u - 0.025, u + 0.025, -sv / 2 + back_t, sv / 2, arm_z - 0.03, arm_z), col))
            parts.append(_part(cuboid(u - 0.015, u + 0.015, sv / 2 - 0.06, sv / 2 - 0.03, seat_z, arm_z - 0.03), col))
    return parts, []


def _office_chair(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    dark = _pick(rng, [(0.08, 0.08, 0.09), (0.2, 0.2, 0.22), (0.45, 0.45, 0.48)])
    cushion = _pick(rng, FABRICS + LEATHERS)
    seat_z = float(rng.uniform(0.45, 0.55))
    reach = 0.5 * min(su, sv)
    parts: list[Part] = []
    for k in range(5):  # the star base: five spokes with a caster each
        a = 2 * np.pi * k / 5 + 0.3
        cu, cv = 0.5 * reach * np.cos(a), 0.5 * reach * np.sin(a)
        parts.append(_part(cone(cu, cv, 0.03, 0.03, 0.0, 0.05, 8), dark))
        parts.append(_part(cone(0.9 * reach * np.cos(a), 0.9 * reach * np.sin(a), 0.025, 0.025, 0.0, 0.06, 8), dark))
    parts.append(_part(cone(0, 0, 0.03, 0.03, 0.05, seat_z - 0.06, 12), METALS[0]))
    parts.append(_part(cuboid(-su / 2 + 0.03, su / 2 - 0.03, -sv / 2 + 0.06, sv / 2 - 0.02, seat_z - 0.07, seat_z),
                       cushion))
    parts.append(_part(cuboid(-0.02, 0.02, -sv / 2 + 0.02, -sv / 2 + 0.05, seat_z - 0.05, seat_z + 0.15), dark))
    parts.append(_part(cuboid(-su / 2 + 0.05, su / 2 - 0.05, -sv / 2, -sv / 2 + 0.06, seat_z + 0.12, sz),
                       cushion * 0.9))
    return parts, []


def _dining_table(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    col = _wood(rng, 0.3)
    top_t = float(rng.uniform(0.025, 0.045))
    leg = float(rng.uniform(0.04, 0.07))
    parts = [_part(cuboid(-su / 2, su / 2, -sv / 2, sv / 2, sz - top_t, sz), col)]
    _legs(parts, su, sv, sz - top_t, leg, float(rng.uniform(0.03, 0.08)), col * 0.85)
    if rng.random() < 0.5:  # an apron under the top
        inset = 0.06
        parts.append(_part(cuboid(-su / 2 + inset, su / 2 - inset, -sv / 2 + inset, sv / 2 - inset, sz - top_t - 0.08,
                                  sz - top_t), col * 0.9))
    return parts, [Support(sz, (-su / 2 + 0.03, su / 2 - 0.03, -sv / 2 + 0.03, sv / 2 - 0.03), np.inf)]


def _desk(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    col = _pick(rng, WOODS + PAINTS[:2] + DARK_WOODS[:1])
    top_t = 0.03
    side_t = 0.03
    parts = [
        _part(cuboid(-su / 2, su / 2, -sv / 2, sv / 2, sz - top_t, sz), col),
        _part(cuboid(-su / 2 + 0.01, -su / 2 + 0.01 + side_t, -sv / 2 + 0.02, sv / 2 - 0.03, 0, sz - top_t), col * 0.9),
        _part(cuboid(su / 2 - 0.01 - side_t, su / 2 - 0.01, -sv / 2 + 0.02, sv / 2 - 0.03, 0, sz - top_t), col * 0.9),
        _part(cuboid(-su / 2 + 0.04, su / 2 - 0.04, -sv / 2 + 0.04, -sv / 2 + 0.06, 0.3 * sz, sz - top_t), col * 0.85),
    ]
    return parts, [Support(sz, (-su / 2 + 0.03, su / 2 - 0.03, -sv / 2 + 0.03, sv / 2 - 0.03), np.inf)]


def _sofa(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    fabric = _pick(rng, FABRICS + LEATHERS)
    arm_w = float(rng.uniform(0.12, 0.22))
    back_t = float(rng.uniform(0.15, 0.25))
    feet_z = float(rng.uniform(0.04, 0.12))
    seat_z = float(rng.uniform(0.4, 0.48))
    arm_z = min(sz - 0.05, seat_z + float(rng.uniform(0.15, 0.25)))
    parts = [
        _part(cuboid(-su / 2 + arm_w, su / 2 - arm_w, -sv / 2 + back_t, sv / 2, feet_z, seat_z - 0.12), fabric * 0.9),
        _part(cuboid(-su / 2, su / 2, -sv / 2, -sv / 2 + back_t, feet_z, sz), fabric * 0.92),
        _part(cuboid(-su / 2, -su / 2 + arm_w, -sv / 2 + back_t, sv / 2, feet_z, arm_z), fabric * 0.95),
        _part(cuboid(su / 2 - arm_w, su / 2, -sv / 2 + back_t, sv / 2, feet_z, arm_z), fabric * 0.95),
    ]
    n_cush = 3 if su - 2 * arm_w > 1.5 else 2
    edges = np.linspace(-su / 2 + arm_w, su / 2 - arm_w, n_cush + 1)
    for k in range(n_cush):
        parts.append(_part(cuboid(edges[k] + 0.005, edges[k + 1] - 0.005, -sv / 2 + back_t, sv / 2 - 0.01,
                                  seat_z - 0.12, seat_z), fabric))
        parts.append(_part(cuboid(edges[k] + 0.01, edges[k + 1] - 0.01, -sv / 2 + back_t, -sv / 2 + back_t + 0.12,
                                  seat_z, sz - 0.06), fabric * 1.04))
    for a in (-1, 1):
        for b in (-1, 1):
            cu, cv = a * (su / 2 - 0.06), b * (sv / 2 - 0.06)
            parts.append(_part(cuboid(cu - 0.025, cu + 0.025, cv - 0.025, cv + 0.025, 0, feet_z), np.array(WOODS[2])))
    return parts, []


def _monitor(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    body = _pick(rng, [(0.1, 0.1, 0.11), (0.15, 0.15, 0.16), (0.6, 0.6, 0.62)])
    screen_t = 0.025
    screen_z0 = float(rng.uniform(0.2, 0.35)) * sz
    stand_w = min(0.25, 0.45 * su)
    parts = [
        _part(cuboid(-stand_w / 2, stand_w / 2, -sv / 2, sv / 2, 0, 0.015), body),
        _part(cuboid(-0.025, 0.025, -sv / 2 + 0.01, -sv / 2 + 0.035, 0.015, screen_z0 + 0.06), body),
        _part(cuboid(-su / 2, su / 2, -sv / 2 + 0.035, -sv / 2 + 0.035 + screen_t, screen_z0, sz), body),
        _specular(cuboid(-su / 2 + 0.01, su / 2 - 0.01, -sv / 2 + 0.035 + screen_t, -sv / 2 + 0.036 + screen_t,
                         screen_z0 + 0.01, sz - 0.01), SCREEN),
    ]
    return parts, []


def _bookcase(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    return _shelf(su, sv, sz, rng)


def _ottoman(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    fabric = _pick(rng, FABRICS + LEATHERS)
    feet = float(rng.uniform(0.0, 0.08))
    parts: list[Part] = []
    if rng.random() < 0.3:  # a round pouf standing on its base
        r = min(su, sv) / 2
        parts.append(_part(cone(0, 0, r, r, 0.0, sz), fabric))
        return parts, []
    parts.append(_part(cuboid(-su / 2, su / 2, -sv / 2, sv / 2, feet, sz - 0.04), fabric))
    parts.append(_part(cuboid(-su / 2 + 0.01, su / 2 - 0.01, -sv / 2 + 0.01, sv / 2 - 0.01, sz - 0.04, sz),
                       fabric * 1.05))
    if feet > 0.01:
        _legs(parts, su, sv, feet, 0.04, 0.04, np.array(WOODS[2]))
    return parts, []


# ------------------------------------------------------------------------------------------ clutter


def _rug(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    return [_part(cuboid(-su / 2, su / 2, -sv / 2, sv / 2, 0.0, sz), _pick(rng, FABRICS + SHEETS))], []


def _picture(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    frame = _pick(rng, WOODS + METALS[1:2])
    art = _pick(rng, PAINTS + FABRICS, 0.15)
    return [
        _part(cuboid(-su / 2, su / 2, -sv / 2, sv / 2 - 0.005, 0.0, sz), frame),
        _part(cuboid(-su / 2 + 0.03, su / 2 - 0.03, sv / 2 - 0.005, sv / 2, 0.03, sz - 0.03), art),
    ], []


def _plant(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    pot = _pick(rng, PAINTS + CARDBOARD)
    leaf = _pick(rng, [(0.15, 0.35, 0.12), (0.25, 0.42, 0.18), (0.1, 0.25, 0.1)])
    r = min(su, sv) / 2
    pot_h = float(rng.uniform(0.25, 0.4)) * sz
    parts = [_part(cone(0, 0, 0.35 * r, 0.45 * r, 0, pot_h, 16), pot)]
    for _ in range(int(rng.integers(5, 10))):  # leaves: tilted-ish blobs as small boxes
        cu, cv = rng.uniform(-0.6, 0.6, 2) * r
        w = float(rng.uniform(0.15, 0.35)) * r
        z0 = pot_h + float(rng.uniform(0.0, 0.5)) * (sz - pot_h)
        parts.append(_part(cuboid(cu - w, cu + w, cv - w, cv + w, z0, min(sz, z0 + float(rng.uniform(0.1, 0.4)) * sz)),
                           leaf * float(rng.uniform(0.85, 1.15))))
    return parts, []


def _floor_box(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    col = _pick(rng, CARDBOARD + FABRICS)
    return [_part(cuboid(-su / 2, su / 2, -sv / 2, sv / 2, 0, sz), col)], []


def _books(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    parts: list[Part] = []
    z = 0.0
    for _ in range(int(rng.integers(1, 4))):
        t = float(rng.uniform(0.02, 0.05))
        parts.append(_part(cuboid(-su / 2, su / 2, -sv / 2, sv / 2, z, z + t), _pick(rng, PAINTS + FABRICS, 0.12)))
        z += t
    return parts, []


def _mug(su: float, sv: float, sz: float, rng: Rng) -> tuple[list[Part], list[Support]]:
    col = _pick(rng, PAINTS + [(0.95, 0.95, 0.95)])
    r = min(su, sv) / 2
    return [_part(cone(0, 0, 0.9 * r, r, 0, sz, 16), col)], []


HOSTS = ("night stand", "dresser", "dining table", "coffee table", "desk")

INDOOR_CATEGORIES: tuple[CategorySpec, ...] = (
    CategorySpec("bed", "furniture", (0.9, 2.0), (1.95, 2.3), (0.9, 1.6), _bed, wall=True),
    CategorySpec("dresser", "furniture", (0.8, 1.6), (0.42, 0.6), (1.55, 2.1), _dresser, wall=True),
    CategorySpec("night stand", "furniture", (0.38, 0.6), (0.35, 0.5), (0.45, 0.7), _night_stand, wall=True),
    CategorySpec("floor lamp", "furniture", (0.25, 0.5), (0.25, 0.5), (1.3, 1.9), _floor_lamp, round=True,
                 label="lamp"),
    CategorySpec("table lamp", "furniture", (0.2, 0.4), (0.2, 0.4), (0.35, 0.7), _table_lamp, round=True,
                 on_floor=False, stackable=True, on=HOSTS, label="lamp"),
    CategorySpec("chair", "furniture", (0.42, 0.6), (0.45, 0.6), (0.8, 1.05), _chair),
    CategorySpec("dining table", "furniture", (0.8, 1.8), (0.7, 1.0), (0.72, 0.78), _dining_table, label="table"),
    CategorySpec("coffee table", "furniture", (0.8, 1.3), (0.45, 0.7), (0.35, 0.5), _dining_table, label="table"),
    CategorySpec("desk", "furniture", (1.0, 1.6), (0.5, 0.8), (0.72, 0.77), _desk, wall=True),
    CategorySpec("sofa", "furniture", (1.4, 2.4), (0.8, 1.0), (0.75, 0.95), _sofa, wall=True),
    CategorySpec("monitor", "electronics", (0.45, 0.75), (0.15, 0.25), (0.35, 0.55), _monitor, on_floor=False,
                 stackable=True, on=("desk", "dining table")),
    CategorySpec("bookcase", "furniture", (0.6, 1.2), (0.25, 0.4), (0.9, 2.0), _bookcase, wall=True),
    CategorySpec("ottoman", "furniture", (0.4, 0.9), (0.4, 0.7), (0.35, 0.5), _ottoman),
)
INDOOR_CATEGORY_BY_NAME: dict[str, CategorySpec] = {c.name: c for c in INDOOR_CATEGORIES}

# Never annotated: they are what real rooms hold beside the annotated furniture.
CLUTTER: tuple[CategorySpec, ...] = (
    CategorySpec("rug", "clutter", (1.2, 3.0), (0.8, 2.0), (0.008, 0.015), _rug),
    CategorySpec("picture", "clutter", (0.3, 1.0), (0.02, 0.03), (0.3, 0.8), _picture, on_floor=False),
    CategorySpec("plant", "clutter", (0.3, 0.6), (0.3, 0.6), (0.5, 1.3), _plant),
    CategorySpec("floor box", "clutter", (0.25, 0.6), (0.2, 0.45), (0.15, 0.5), _floor_box),
    CategorySpec("books", "clutter", (0.15, 0.3), (0.12, 0.22), (0.02, 0.15), _books, on_floor=False, stackable=True,
                 on=HOSTS),
    CategorySpec("mug", "clutter", (0.07, 0.1), (0.07, 0.1), (0.08, 0.12), _mug, round=True, on_floor=False,
                 stackable=True, on=HOSTS),
)
CLUTTER_BY_NAME: dict[str, CategorySpec] = {c.name: c for c in CLUTTER}
