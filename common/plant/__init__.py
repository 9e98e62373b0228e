"""The arm: the DART model (``arm``) and the analytic planar 3R dynamics (``dynamics``).

Imports only the base modules of ``common`` (errors, jit): no control, wire, runtime or tools.
"""
