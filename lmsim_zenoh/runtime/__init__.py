"""Running a declared node: the logic contract, the Zenoh bus and its sessions, the one adapter, LocalBus,
histories, journals.
"""
