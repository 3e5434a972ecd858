"""A PyBullet tabletop for push-and-grasp policies (VPG's simulation setup, docs/design.md §2).

What it models: a table whose top is the plane z = 0, the VPG workspace
(``edgeq.runtime.spec.DEFAULT_WORKSPACE``) on it, up to a few dozen rigid blocks of seven convex shapes
(:data:`SHAPES`), and a floating parallel-jaw gripper with two box fingers that is moved by a
fixed constraint (dt 1/240 s, 20 solver iterations, finger force 10 N). The robot frame is the
world frame. Heightmaps are exact orthographic renders of the known object poses (224 x 224 at
2 mm, rows are y, columns are x), the same state a real camera pipeline produces.

Typical use (a trainer or an evaluation loop)::

    from edgeq.sim import SimEnv, should_reset

    with SimEnv(seed=0, num_objects=10) as env:
        env.reset()                                # drop 10 random blocks in the centre
        color, depth = env.heightmap()             # uint8 (224,224,3) RGB, float32 (224,224) m
        r = env.grasp((-0.5, 0.0, 0.02), angle_rad=0.0)
        r.success                                  # fingers still hold a block after lifting
        r = env.push((-0.55, 0.0, 0.0), angle_rad=0.0)
        r.changed                                  # VPG's change test on the depth heightmap
        env.objects_outside_workspace()            # names of blocks that left the workspace
        env.load_scenario("tight-row")             # one of the 10 shipped test scenarios

``env.execute(action)`` runs an :class:`edgeq.Runtime` action (``primitive``, ``position``,
``angle_deg``). Every call is deterministic: the same seed and the same calls give bit-identical
heightmaps. See docs/sim.md for what the simulator leaves out and its timings.

Public API:

- :class:`SimEnv` -- the world: ``reset``, ``load_scenario``, ``heightmap``, ``push``, ``grasp``,
  ``execute``, ``num_objects_in_workspace``, ``objects_outside_workspace``, ``camera_image``,
  ``close``; a context manager. For hand-built scenes: ``clear``, ``add_object``, ``pose``,
  ``remove_object``, ``settle``; ``objects`` lists the blocks (:class:`SimObject`).
- :class:`PushResult`, :class:`GraspResult` -- what a primitive did (both have ``success``).
- :class:`SimObject` -- one block in the world (name, shape, colour, body id).
- :class:`Scenario`, :class:`ObjectSpec`, :func:`parse_scenario`, :func:`list_scenarios`,
  :func:`resolve_scenario`, :func:`format_scenario` -- VPG-format test-case files
  (``shape r g b x y z rx ry rz`` per line, colour 0..1, metres, XYZ Euler radians).
- :func:`depth_changed` -- VPG's push-change test (> 300 pixels with 0.01 < |dh| <= 0.3 m).
- :func:`should_reset`, :func:`spawn_scale_at` -- VPG's reset rule and shrinking spawn area,
  for the trainer that drives the loop.
- :data:`SHAPES` -- the block shapes by name.
- ``edgeq.sim.show`` (PNG views, Q maps) and ``python -m edgeq.sim.profile`` (cost per call).
"""

from __future__ import annotations

from .raster import depth_changed, rasterize_heightmap
from .results import GraspResult, PushResult, SimObject, should_reset, spawn_scale_at
from .scenarios import (
    ObjectSpec,
    Scenario,
    format_scenario,
    list_scenarios,
    parse_scenario,
    resolve_scenario,
    scenario_dir,
)
from .shapes import SHAPES, Shape
from .world import Grid, SimEnv

__all__ = [
    "SHAPES",
    "GraspResult",
    "Grid",
    "ObjectSpec",
    "PushResult",
    "Scenario",
    "Shape",
    "SimEnv",
    "SimObject",
    "depth_changed",
    "format_scenario",
    "list_scenarios",
    "parse_scenario",
    "rasterize_heightmap",
    "resolve_scenario",
    "scenario_dir",
    "should_reset",
    "spawn_scale_at",
]
