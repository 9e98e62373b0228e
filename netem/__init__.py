"""Network emulator: the pure core (``netem.core``, ``netem.timeline``) and the Zenoh relay."""
from netem.core import Emulator, Event, Impairment, impairment_from_toml
from netem.timeline import ScheduledEmulator, Step, Timeline

__all__ = ["Emulator", "Event", "Impairment", "impairment_from_toml", "ScheduledEmulator", "Step", "Timeline"]
