"""Localization against a map: build once, then ask "where am I?" for images or a stream.

The structure-based pipeline of the best localization systems (retrieval, local features,
PnP with geometric verification), on top of ganloc's appearance-invariant retrieval::

    from ganloc.data import load_folder
    from ganloc.localization import FusedFeatures, Localizer, Map

    route = load_folder("route")                       # e.g. a `ganloc synth` folder
    feats = FusedFeatures.bundled()                    # the generator that ships with ganloc
    m = Map.build(route, "summer", feats, out="summer.map")
    loc = Localizer(Map.load("summer.map"))
    results = loc.localize(route.load_images("rain"))  # one Localization per image
    stream = loc.stream()                              # causal sequence mode
    r = stream.update(route.load_image("rain", 0))

:class:`Map` (a folder of memory-mapped arrays with a versioned, digest-checked manifest),
:class:`Localizer` / :class:`LocalizationStream`, :class:`FusedFeatures` (generator + read-out,
named by digest), :mod:`~ganloc.localization.pnp` (local features, lifting, PnP) and
:mod:`~ganloc.localization.io` (the ``poses.csv`` of ``ganloc localize``).
"""

from ganloc.localization.features import BUNDLED_READOUT, FusedFeatures, MapError, Readout
from ganloc.localization.io import CSV_HEADER, read_localizations, write_localizations
from ganloc.localization.localizer import METHODS, Localization, Localizer, average_poses
from ganloc.localization.map import MAP_VERSION, Map
from ganloc.localization.pnp import LocalFeatures, lift_keypoints, match_features, solve_pnp
from ganloc.localization.refine import DenseRefiner
from ganloc.localization.stream import LocalizationStream

__all__ = [
    "DenseRefiner",
    "BUNDLED_READOUT",
    "CSV_HEADER",
    "MAP_VERSION",
    "METHODS",
    "FusedFeatures",
    "LocalFeatures",
    "Localization",
    "LocalizationStream",
    "Localizer",
    "Map",
    "MapError",
    "Readout",
    "average_poses",
    "lift_keypoints",
    "match_features",
    "read_localizations",
    "solve_pnp",
    "write_localizations",
]
