"""What both sides and the tools share: plant, control, wire, runtime, dashboard, tools.

Must not import ``master`` or ``slave``: a side's own pieces (operator, environment) are
injected into the one side loop both run (``common.parts``). ``tests/test_layout.py``
holds the import rules.
"""
