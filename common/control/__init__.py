"""Observer (AESO/ESO, eqs. 13-17), reaching law and DSMC (18-30), PD baseline, and one side's step.

Pure and clock-free; may import ``common.plant``, never ``wire``, ``runtime``, ``tools`` or ``netem``.
"""
