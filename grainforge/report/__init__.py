"""Report stage: pictures a person reads instead of tables.

The sample figure (a grey slice with the sample's region outlined, its labels with cut grains darker, the
grey histogram with the thresholds, the histograms of the shape descriptors), the pack and settled-pack
figures, the statistics and grain-shape plots, and the report page (`write_report`). matplotlib and
pyvista are imported here only (extra ``render``).

The package: `scan` (the scan's and the pack's figures), `settled` (the settled pack's figures), `stats`
(statistics, grains and defects against the scan), `tradeoffs` (error against run time), `page` (the report page).
"""

from __future__ import annotations

from .page import write_report
from .scan import plot_pack, plot_sample
from .settled import plot_settled, plot_wall_profile, render_settled
from .stats import STAGE_ERRORS, plot_defects, plot_grains, plot_statistics
from .tradeoffs import TRADEOFF_AXES, TRADEOFF_LABELS, plot_tradeoffs, scene_tradeoffs

__all__ = [
    "STAGE_ERRORS",
    "plot_sample",
    "plot_pack",
    "plot_wall_profile",
    "plot_settled",
    "plot_statistics",
    "plot_grains",
    "plot_defects",
    "render_settled",
    "write_report",
    "scene_tradeoffs",
    "plot_tradeoffs",
    "TRADEOFF_AXES",
    "TRADEOFF_LABELS",
]
