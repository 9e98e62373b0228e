"""`bilateral stress`: sweep network conditions x controllers in lockstep.

A grid (TOML, ``common/tools/stress/grids/quick.toml``, ``full.toml``, ``contact.toml`` or any
file) names a base scenario, the run length, the controllers and the network conditions:

* ``[network]``: every key is an :class:`~netem.core.Impairment` field with a
  list of values; the conditions are their cartesian product (both directions
  get the same impairment, each direction its own random stream);
* ``[[condition]]``: extra single conditions outside the product: impairment
  fields as scalars, an optional ``name``, ``directions`` (both | m2s | s2m)
  and ``[[condition.step]]`` tables -- a scripted timeline
  (:mod:`netem.timeline`: ``at_s``, ``set``, ``ramp_s``, ``outage_s``) on top
  of the condition's impairment;
* ``controllers``: variant keys of ``bilateral sim --compare`` (``common.tools.variants``: the
  general ones and each kind's, ``common.kinds``) or ``[variant.NAME]`` tables defined in the grid.

Every (controller, condition, seed) is one lockstep run (:func:`common.tools.sim.simulate`,
the one metrics definition of :mod:`common.metrics`), run in parallel over
``--jobs`` processes. Outputs in ``--out``: ``results.csv`` (one row per run),
``report.md`` (a table per controller), ``heatmap_*.png`` and ``stability.png``.
``--realtime`` also runs a few constant-delay conditions with the real
processes (``bilateral demo``) and compares them with lockstep.

The modules, in import order (each imports only those above it):

- :mod:`~common.tools.stress.grid`: grid files, their conditions and controllers;
- :mod:`~common.tools.stress.runner`: jobs, one lockstep run, the run log (``--resume``), the progress;
- :mod:`~common.tools.stress.stats`: per-cell statistics over seeds (Wilson and bootstrap intervals);
- :mod:`~common.tools.stress.report`: ``results.csv``, ``cells.csv``, ``report.md`` and the figures;
- :mod:`~common.tools.stress.realtime`: the ``--realtime`` runs (``bilateral demo``) against lockstep;
- :mod:`~common.tools.stress.cli`: the options and :func:`~common.tools.stress.cli.run`.
"""
