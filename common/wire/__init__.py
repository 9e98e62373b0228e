"""The state packet (``packet``), its sender (``sender``) and the receiving link layer (``link``).

Pure and clock-free (times are passed in); imports only the base modules of ``common``.
"""
