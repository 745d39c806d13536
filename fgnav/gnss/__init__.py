"""Real GNSS data: RINEX 3 readers, broadcast ephemeris maths, propagation corrections and
single point positioning (no gtsam here: the factor graphs live in :mod:`fgnav.graph.gnss`).

Modules: :mod:`.rinex` (files -> arrays, through georinex), :mod:`.ephemeris` (IS-GPS-200 /
Galileo OS SIS ICD orbits and clocks), :mod:`.corrections` (troposphere, Klobuchar,
elevation weights), :mod:`.spp` (weighted least squares with FDE), :mod:`.config` (the
validated ``gnss.*`` keys). Models and measured results: ``docs/gnss.md``.
"""
