"""The conditions the synthetic route is rendered under, each a :class:`Look` of named fields.

Colours are linear RGB in [0, 1]; ``sun_dir`` points towards the sun in the world frame
(x east, y north, z up), unnormalised; ``fog_dist`` is the e-folding distance of the fog in
metres; ``shadows`` scales how dark sun shadows are, ``noise`` is the sensor noise sigma and
``contrast`` a final contrast factor; ``leaves`` picks the foliage (``summer``, ``fall``,
``winter``: bare deciduous trees and snow, ``spring``: blossoms).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ALL_CONDITIONS", "LOOKS", "SYNTHETIC_CONDITIONS", "Look"]

#: The default conditions written by :func:`ganloc.data.generate_synthetic_route`.
SYNTHETIC_CONDITIONS: tuple[str, ...] = ("summer", "fall", "winter", "spring", "rain", "fog",
                                         "night")
#: Every condition the renderer knows.
ALL_CONDITIONS: tuple[str, ...] = SYNTHETIC_CONDITIONS + ("dusk",)


@dataclass(frozen=True)
class Look:
    """The appearance of one condition: sky, sun, fog, ground colours, effects."""

    sky_top: tuple[float, float, float]
    sky_horizon: tuple[float, float, float]
    sun_dir: tuple[float, float, float]       # towards the sun (world), unnormalised
    sun: float                                # direct light intensity
    ambient: float
    tint: tuple[float, float, float]
    fog_color: tuple[float, float, float]
    fog_dist: float                           # e-folding distance (m)
    clouds: float                             # cloud opacity 0..1
    cloud_color: tuple[float, float, float]
    grass: tuple[float, float, float]
    grass2: tuple[float, float, float]        # second grass tone (patches)
    road: tuple[float, float, float]
    marking: tuple[float, float, float]
    sidewalk: tuple[float, float, float]
    gravel: tuple[float, float, float]
    hills: tuple[float, float, float]
    roof_snow: bool
    leaves: str                               # summer|fall|winter|spring
    shadows: float
    noise: float                              # sensor noise sigma (0..1 scale)
    contrast: float
    night: bool = False
    rain: bool = False
    snowfall: bool = False
    wet: float = 0.0


#: Condition name -> its look.
LOOKS: dict[str, Look] = {
    "summer": Look(
        sky_top=(0.25, 0.45, 0.85), sky_horizon=(0.7, 0.82, 0.95), sun_dir=(0.4, -0.5, 0.75),
        sun=0.75, ambient=0.45, tint=(1.0, 0.98, 0.93), fog_color=(0.75, 0.85, 0.95),
        fog_dist=900.0, clouds=0.35, cloud_color=(1.0, 1.0, 1.0), grass=(0.22, 0.45, 0.12),
        grass2=(0.3, 0.52, 0.15), road=(0.3, 0.3, 0.32), marking=(0.92, 0.92, 0.88),
        sidewalk=(0.62, 0.6, 0.58), gravel=(0.5, 0.45, 0.38), hills=(0.3, 0.45, 0.3),
        roof_snow=False, leaves="summer", shadows=0.55, noise=0.008, contrast=1.0,
    ),
    "fall": Look(
        sky_top=(0.35, 0.45, 0.7), sky_horizon=(0.9, 0.75, 0.6), sun_dir=(-0.6, -0.4, 0.35),
        sun=0.65, ambient=0.4, tint=(1.08, 0.92, 0.75), fog_color=(0.85, 0.75, 0.65),
        fog_dist=500.0, clouds=0.5, cloud_color=(0.95, 0.85, 0.78), grass=(0.45, 0.38, 0.15),
        grass2=(0.55, 0.3, 0.1), road=(0.33, 0.31, 0.3), marking=(0.85, 0.82, 0.72),
        sidewalk=(0.58, 0.55, 0.5), gravel=(0.48, 0.4, 0.3), hills=(0.5, 0.4, 0.25),
        roof_snow=False, leaves="fall", shadows=0.5, noise=0.01, contrast=1.0,
    ),
    "winter": Look(
        sky_top=(0.62, 0.66, 0.72), sky_horizon=(0.85, 0.87, 0.9), sun_dir=(0.2, 0.8, 0.3),
        sun=0.25, ambient=0.8, tint=(0.92, 0.96, 1.06), fog_color=(0.85, 0.87, 0.9),
        fog_dist=300.0, clouds=0.9, cloud_color=(0.82, 0.84, 0.88), grass=(0.93, 0.94, 0.97),
        grass2=(0.86, 0.88, 0.93), road=(0.42, 0.42, 0.44), marking=(0.8, 0.8, 0.82),
        sidewalk=(0.9, 0.91, 0.94), gravel=(0.88, 0.89, 0.92), hills=(0.88, 0.9, 0.94),
        roof_snow=True, leaves="winter", shadows=0.1, noise=0.012, contrast=0.9, snowfall=True,
    ),
    "spring": Look(
        sky_top=(0.45, 0.6, 0.85), sky_horizon=(0.82, 0.88, 0.92), sun_dir=(0.7, 0.3, 0.6),
        sun=0.6, ambient=0.55, tint=(1.0, 1.0, 0.98), fog_color=(0.8, 0.86, 0.9), fog_dist=600.0,
        clouds=0.55, cloud_color=(1.0, 1.0, 1.0), grass=(0.4, 0.65, 0.22),
        grass2=(0.45, 0.38, 0.25), road=(0.36, 0.36, 0.37), marking=(0.9, 0.9, 0.86),
        sidewalk=(0.66, 0.64, 0.62), gravel=(0.52, 0.47, 0.4), hills=(0.42, 0.58, 0.38),
        roof_snow=False, leaves="spring", shadows=0.35, noise=0.01, contrast=1.0, wet=0.2,
    ),
    "rain": Look(
        sky_top=(0.3, 0.32, 0.36), sky_horizon=(0.5, 0.52, 0.55), sun_dir=(0.0, 0.0, 1.0),
        sun=0.05, ambient=0.6, tint=(0.88, 0.92, 1.0), fog_color=(0.48, 0.5, 0.53), fog_dist=160.0,
        clouds=1.0, cloud_color=(0.36, 0.37, 0.4), grass=(0.14, 0.28, 0.1),
        grass2=(0.18, 0.3, 0.12), road=(0.16, 0.16, 0.18), marking=(0.6, 0.6, 0.58),
        sidewalk=(0.38, 0.38, 0.38), gravel=(0.3, 0.27, 0.24), hills=(0.25, 0.3, 0.27),
        roof_snow=False, leaves="summer", shadows=0.0, noise=0.015, contrast=0.75, rain=True,
        wet=0.9,
    ),
    "fog": Look(
        sky_top=(0.74, 0.75, 0.76), sky_horizon=(0.8, 0.8, 0.8), sun_dir=(0.0, 0.0, 1.0), sun=0.05,
        ambient=0.85, tint=(1.0, 1.0, 1.0), fog_color=(0.8, 0.8, 0.8), fog_dist=28.0, clouds=0.0,
        cloud_color=(0.8, 0.8, 0.8), grass=(0.25, 0.38, 0.18), grass2=(0.3, 0.4, 0.2),
        road=(0.35, 0.35, 0.36), marking=(0.85, 0.85, 0.83), sidewalk=(0.6, 0.6, 0.58),
        gravel=(0.48, 0.45, 0.4), hills=(0.7, 0.72, 0.72), roof_snow=False, leaves="summer",
        shadows=0.0, noise=0.01, contrast=0.85, wet=0.3,
    ),
    "night": Look(
        sky_top=(0.01, 0.015, 0.04), sky_horizon=(0.04, 0.05, 0.09), sun_dir=(0.0, 0.0, 1.0),
        sun=0.0, ambient=0.06, tint=(0.85, 0.9, 1.1), fog_color=(0.05, 0.05, 0.08), fog_dist=400.0,
        clouds=0.2, cloud_color=(0.06, 0.06, 0.09), grass=(0.2, 0.4, 0.12),
        grass2=(0.26, 0.46, 0.14), road=(0.3, 0.3, 0.32), marking=(0.92, 0.92, 0.88),
        sidewalk=(0.6, 0.58, 0.56), gravel=(0.5, 0.45, 0.38), hills=(0.03, 0.04, 0.06),
        roof_snow=False, leaves="summer", shadows=0.0, noise=0.03, contrast=1.0, night=True,
    ),
    "dusk": Look(
        sky_top=(0.2, 0.22, 0.45), sky_horizon=(0.98, 0.55, 0.3), sun_dir=(0.9, 0.3, 0.08),
        sun=0.5, ambient=0.22, tint=(1.15, 0.8, 0.62), fog_color=(0.8, 0.5, 0.4), fog_dist=500.0,
        clouds=0.45, cloud_color=(0.9, 0.55, 0.45), grass=(0.22, 0.4, 0.12),
        grass2=(0.28, 0.45, 0.14), road=(0.3, 0.3, 0.32), marking=(0.92, 0.92, 0.88),
        sidewalk=(0.62, 0.6, 0.58), gravel=(0.5, 0.45, 0.38), hills=(0.25, 0.2, 0.25),
        roof_snow=False, leaves="summer", shadows=0.6, noise=0.015, contrast=1.0,
    ),
}
