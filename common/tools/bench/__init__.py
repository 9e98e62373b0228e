"""`bilateral bench`: per-step cost, lockstep speed and real-time behaviour, in one run.

Writes ``DIR/bench.json`` (every number) and ``DIR/bench.md`` (a markdown table for the
README, with the machine it ran on). The machine is shared and noisy, so targets are
checked on ratios measured in the same run where a ratio makes sense
(``side_step_over_dart_step``, ``packet_path_latency_over_bare_zenoh``); absolute
numbers are reported for reference.

Sections (each can be skipped; skipped sections are ``null`` in bench.json):

- ``per_step_us``: median and p99 of back-to-back calls (one ``perf_counter_ns`` pair
  per call) of the DART step alone (world step plus reading q and dq), the observer
  step, the controller step (both with the arguments ``SideCore.step`` passes them,
  captured from a real step), packet encode and decode, the link (receive +
  reference), the emulator (send + poll, constant 300 ms delay, 200-byte payloads)
  and one whole ``SideCore.step``;
- ``lockstep``: simulated seconds per wall second of the paper scenario in lockstep
  (``common.tools.sim.simulate``), default controller and PD;
- ``realtime``: ``bilateral demo`` (master, slave, relay, dashboard) at 1 kHz, with and
  without SCHED_FIFO: period error p50/p99/max, missed deadlines, relay release error,
  each process's CPU; and the CPU floor of the same traffic with no work (``traffic_floor``:
  a bare relay and two bare 1 kHz sides, 4,000 messages a second), right after the demo,
  so that the demo's CPU is also reported as a ratio to what the host charges for the
  messages alone;
- ``packet_path``: one-way latency, two processes on loopback at 1 kHz, of our packet
  path (encode -> put -> subscriber -> decode -> ``Link.receive``) against a bare
  zenoh-python pair with 200-byte payloads (no emulator); clocks: ``time.monotonic_ns``;
- ``stress``: wall time of ``bilateral stress --grid quick``;
- ``executor`` (``sweep_throughput``): lockstep runs per second on the local pool and on a
  loopback Dask cluster (``dask scheduler`` + ``dask worker``) on the same cores, and the
  cluster's overhead;
- ``fuzz``: packets per second through ``common.tools.fuzz`` (if that module exists).
"""
