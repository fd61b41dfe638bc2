"""The live runtime: the sans-IO machines driven by asyncio over real UDP.

``coordinator`` and ``agent`` are the live twins of the virtual-time driver in ``extods.sim.runner``:
the same machines, codecs and result files, but ``now`` is the event loop's monotonic clock, datagrams
go through real sockets and solves run in a worker thread. ``shim`` applies an impairment model in user
space at the datagram layer (DESIGN.md section 7), ``launch`` starts and stops local agent processes,
``loop`` picks uvloop when it is installed. Nothing here is imported by the simulator.
"""
