"""Scan planning before a scan (DESIGN.md "Who uses it": technicians see coverage, time and disk use).

- :mod:`.coverage` — which surface the laser reaches, which the cameras see, and which both in the
  same view, per vertex; a colour map for heat maps;
- :mod:`.estimate` — the laser grid, frames per view, acquisition time and disk use, as a
  :class:`disco_core.rig.plan.ScanPlan` (the plan ``disco acquire`` runs) — :func:`.estimate.plan_scan`
  is the one call that does all of it;
- :mod:`.suggest` — greedy camera placement that raises the "both" coverage.
"""
