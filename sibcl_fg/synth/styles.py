"""Town styles (downtown, suburb, rural), the street cross-section constants and the context
that every step of the town generator reads."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sibcl_fg.synth.world import TOWN_STYLES, TownConfig

ROAD_CLASSES: tuple[str, ...] = ("road", "marking", "crosswalk")
"""Ground classes a vehicle may drive on."""
CURB_WIDTH_M = 0.3  # m, width of the curb ring between road and sidewalk
PARKING_LANE_M = 2.0  # m, parked cars stay within this distance of the road edge
LANE_OFFSET_M = 2.0  # m, lane centre right of the centre line (traffic and drives)


@dataclass(frozen=True)
class Style:
    """What a town style looks like: street widths, cross-section, furniture and traffic."""

    name: str
    curbs: bool  # streets have curbs and sidewalks; everything off the road is raised
    sidewalk_m: float
    street_w: float  # m, ordinary street width
    main_w: float  # m, through streets and avenues
    parking: bool  # ordinary streets have parking lanes
    park_occupancy: float  # chance that a kerb-side slot holds a car
    crosswalk_p: float  # chance that an intersection has crosswalks
    light_spacing_m: float  # street-light spacing along a street side (0: none)
    sign_p: float  # chance of a sign post on each approach of an intersection
    street_tree_p: float  # chance that a street has a row of street trees
    n_moving: tuple[int, int]


STYLES: dict[str, Style] = {
    "downtown": Style(
        name="downtown", curbs=True, sidewalk_m=4.0, street_w=12.0, main_w=16.0, parking=True,
        park_occupancy=0.7, crosswalk_p=0.75, light_spacing_m=28.0, sign_p=0.75,
        street_tree_p=0.2, n_moving=(12, 20),
    ),
    "suburb": Style(
        name="suburb", curbs=True, sidewalk_m=2.0, street_w=10.5, main_w=11.0, parking=True,
        park_occupancy=0.3, crosswalk_p=0.3, light_spacing_m=40.0, sign_p=0.4,
        street_tree_p=0.85, n_moving=(8, 14),
    ),
    "rural": Style(
        name="rural", curbs=False, sidewalk_m=0.0, street_w=7.0, main_w=7.5, parking=False,
        park_occupancy=0.0, crosswalk_p=0.0, light_spacing_m=0.0, sign_p=0.5,
        street_tree_p=0.0, n_moving=(5, 8),
    ),
}  # fmt: skip


@dataclass
class TownContext:
    """What every step of the generator reads. ``rng`` is the town's one random stream: the
    steps draw from it in the order ``generate_town`` runs them, so that order is part of the
    town (same order, same town)."""

    cfg: TownConfig
    style: Style
    rng: np.random.Generator
    half: float  # m, half side of the core
    ext: float  # m, half side of the extent (core plus margin)


def town_context(cfg: TownConfig) -> TownContext:
    """The context of a town: its style, its random stream seeded from (seed, style)."""
    if cfg.style not in STYLES:
        raise ValueError(f"unknown town style {cfg.style!r}; choose one of {TOWN_STYLES}")
    st = STYLES[cfg.style]
    style_id = TOWN_STYLES.index(cfg.style)
    rng = np.random.default_rng([int(cfg.seed), style_id, 20230529])
    half = cfg.size_m / 2
    ext = half + max(0.0, float(cfg.margin_m))
    return TownContext(cfg, st, rng, half, ext)
