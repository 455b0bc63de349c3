"""The embedded default dataset: a seeded procedural 3-D route rendered under many conditions.

:class:`SyntheticScene` builds, from a seed, a curved two-lane road through a sequence of
zones (town, suburb, forest, field, industrial) with buildings (windows, doors, gabled
roofs), deciduous and conifer trees, street lamps, fences and distant hills. The geometry is
fixed; only appearance depends on the condition:

========  ==================================================================================
summer    high sun, blue sky with clouds, saturated green, sharp shadows
fall      low warm sun, orange/red/yellow foliage, brown grass, fallen leaves, long shadows
winter    snow cover on ground, roofs and conifers, bare deciduous trees, overcast, snowfall
spring    pale sky, fresh light green, blossoms, mud patches
rain      dark overcast, wet dark road reflecting the sky, rain streaks, blur, low contrast
fog       dense distance fog (visibility ~25 m), grey sky
night     dark sky, street-lamp light pools, headlights, lit windows, sensor noise
dusk      orange low sun near the horizon, long shadows, dim ambient light
========  ==================================================================================

Frames are rendered with a pinhole camera (OpenCV axes: x right, y down, z forward; 80 deg
horizontal field of view, 1.6 m above the road, in the right lane) at known 6-DoF
camera-to-world poses. The world frame is x east, y north, z up (metres). Each condition is a
separate traversal: with ``jitter > 0`` its lateral offset (about +/-0.4 m), along-track
offset, yaw (about +/-1.5 deg), pitch and roll vary smoothly and differently, so matching
between traversals is never pixel-exact; the poses written are the exact rendering poses.

Rendering is vectorised NumPy for the ground and sky (ray-plane intersection, a road-aligned
texture lookup, per-pixel fog and lighting) and OpenCV anti-aliased polygon fills, painter's
order, for objects.

The modules: :mod:`.looks` (the conditions), :mod:`.world` (dimensions and the camera),
:mod:`.scene` (geometry and traversals), :mod:`.raster` (one frame), :mod:`.generate`
(the route on disk).
"""

from ganloc.data.synthetic.generate import generate_synthetic_route
from ganloc.data.synthetic.looks import ALL_CONDITIONS, SYNTHETIC_CONDITIONS
from ganloc.data.synthetic.scene import SyntheticScene
from ganloc.data.synthetic.world import CAMERA_HEIGHT

__all__ = ["ALL_CONDITIONS", "CAMERA_HEIGHT", "SYNTHETIC_CONDITIONS", "SyntheticScene",
           "generate_synthetic_route"]
