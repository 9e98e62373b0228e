"""The real-time shells: pacing loop, Zenoh transport, side loop, process shell, recording, router.

The only layer (with the dashboard and netem's relay) that touches clocks and Zenoh; imports
``plant``, ``control``, ``wire`` and the scenario, never ``tools``, a side or ``netem``'s relay.
"""
