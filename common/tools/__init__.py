"""Tools that run whole experiments: lockstep simulator, demo, stress sweeps, bench, fuzz, plots.

May import everything in ``common`` and ``netem``; a side's pieces come through ``common.parts``.
"""
