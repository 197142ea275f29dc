"""One thin module per process: each wires core objects from lmsim_zenoh to the bus.

Every module has ``add_arguments(parser)`` and ``run(args) -> int``; ``lmsim <name>``
dispatches to it (see lmsim_zenoh/cli.py).
"""
